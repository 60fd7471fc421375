"""Learned sim agents: the other agents driven by a multi-agent model (``--agents model:RUN``).

Every ``replan_every`` steps (5: 2 Hz) the model samples one joint rollout for the modeled
agents of the simulated scene's example at the current step (the AV's slot is ignored: the
planner drives the ego); each modeled agent then executes its rollout along the C1 spline of
:func:`~motionscale.closedloop.simulator.spline_states` until its next replan. An agent, once
model-driven, stays so: when a later example does not model it (its slot went to a nearer agent)
it goes on along its last rollout (8 s long, then at that rollout's final velocity). Agents never
modeled follow their log.
"""

from __future__ import annotations

import numpy as np

from motionscale.closedloop.simulator import World, scenario_seed, spline_states, state_from, STEP_SECONDS
from motionscale.data.scene import State
from motionscale.errors import ConfigError


class ModelAgents:
    """The other agents driven by a multi-agent model (see the module doc)."""

    def __init__(self, model, config, *, replan_every: int = 5, name: str = "model") -> None:
        from motionscale.predict import ModelPredictor

        if config.num_modeled_agents < 2:
            raise ConfigError("--agents model:RUN needs a multi-agent model (its examples model one agent)")
        # Seeded per scenario by prepare.
        self.predictor = ModelPredictor(model, config, rollouts=1)
        self.config = config
        self.replan_every = replan_every
        self.name = name
        self._plans: dict[int, tuple[int, np.ndarray, np.ndarray, np.ndarray]] = {}

    def prepare(self, world: World, seed: int) -> None:
        """Forget the previous scenario's plans; seed sampling from ``seed`` and the scenario (apart
        from the planner's: ``seed + 1``)."""
        self._plans = {}
        self.predictor.seed = scenario_seed(seed + 1, world.log.scenario_id)
        self.predictor.examples_drawn = 0

    def advance(self, world: World, ego_next: np.ndarray | None) -> None:
        """Replan when due, then move every model-driven agent 0.1 s along its rollout."""
        from motionscale.examples import stack_arrays
        from motionscale.examples import SceneExample, Skipped, build_example

        if ego_next is None:
            raise ConfigError("the sumo planner needs --agents sumo (SUMO drives that ego)")
        k = world.step
        if (k - world.start) % self.replan_every == 0:
            example = build_example(world.scene, k, self.config, cache=world.cache)
            if not isinstance(example, Skipped):
                arrays = stack_arrays([SceneExample(world.scene, example)])
                rollout = self.predictor.rollouts_world(arrays, 1)[0, 0]
                modeled = example.modeled
                for slot in np.flatnonzero(modeled.valid & ~modeled.is_av):
                    row = int(modeled.track_index[slot])
                    if row not in self._plans:
                        world.take_over(np.array([row]))
                    here = world.state[row, k]
                    self._plans[row] = (k, here[State.XY].copy(), here[State.VELOCITY].copy(), rollout[slot])
        for row, (plan_step, origin, velocity, points) in self._plans.items():
            xy, v = spline_states(origin, velocity, points, np.array([(k + 1 - plan_step) * STEP_SECONDS]))
            world.write(row, k + 1, state_from(world.state[row, k], xy[0], v[0]))

    def close(self) -> None:
        """Nothing to release."""
