"""The closed-loop simulator: 10 Hz steps of an ego policy among other agents (docs/closedloop.md).

A simulated scene state is a :class:`~motionscale.data.scene.Scene` (:class:`World.scene`): a
copy of the logged scene, padded with invalid steps after the log so the example builder can
build an example at every simulated step, whose ego row (and the rows of reactive agents) is
invalid after the start step and overwritten as the simulation executes them. The planner's
inputs are the ordinary example builder's output for that scene at the current step, so the
planner sees exactly what training examples hold.

The ego policy (:class:`Planner`) and the other agents (:class:`Agents`) are protocols of three
calls: ``prepare(world, seed)`` before a scenario's first step (a policy that samples seeds itself
from the run's seed and the scenario, :func:`scenario_seed`), one call per step, and ``close()``
when no more scenarios come. Each step ``k -> k + 1``: the planner gives the ego's state at
``k + 1`` (:meth:`Planner.act`; ``None`` when the agents' simulator drives the ego itself), then
the other agents advance (:meth:`Agents.advance`: log playback, SUMO in the loop, or a learned
model). Plans are 2 Hz trajectories; a state 0.1 s into one comes from the C1 cubic Hermite
spline through the plan's origin state and its points (:func:`spline_states`).
"""

from __future__ import annotations

import abc
import dataclasses
import hashlib
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from motionscale.closedloop.openloop import open_loop_measures
from motionscale.closedloop.outcomes import FailureRule, ScenarioOutcome, overlaps, resolve_contacts, scenario_outcome
from motionscale.closedloop.route import point_at, scene_route
from motionscale.closedloop.selection import select_plan
from motionscale.closedloop.settings import SimSettings
from motionscale.closedloop.taxonomy import scenario_kind
from motionscale.data.route import arc_length
from motionscale.data.scene import Scene, State, Tracks
from motionscale.errors import ConfigError, DataError
from motionscale.metrics.trajectory_types import wrap_angle

STEP_SECONDS = 0.1
PLAN_SECONDS = 0.5
"""Seconds between the points of a plan (the tokenizer's 2 Hz action rate)."""
EXCUSE_STEPS = 10
"""Steps (1 s) around a logged overlap within which an overlap with the same agent is excused."""
MAX_CURVATURE = 0.5
"""1/m: an executed heading turns toward the velocity's direction by at most this much per metre
travelled. A 2 m turning radius is tighter than any car's (about 5 m), so it holds back no turn a
car can make; it keeps a slow box from rotating with its velocity's direction, which the
tokenizer's grid (0.28 m per 0.5 s: velocity steps of 0.56 m/s) makes jump at walking pace."""


def spline_states(origin_xy: np.ndarray, origin_v: np.ndarray, points: np.ndarray, times: np.ndarray,
                  spacing: float = PLAN_SECONDS) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities ``[n, 2]`` at ``times [n]`` (seconds after the origin, in
    ``(0, len(points) * spacing]``; later times hold the last point's velocity) on the C1 cubic
    Hermite spline through the origin (position ``origin_xy``, velocity ``origin_v``) and
    ``points [T, 2]`` at ``spacing`` seconds; a point's tangent is the central difference of its
    neighbours (the backward difference at the last one)."""
    knots = np.concatenate([np.asarray(origin_xy, np.float64)[None], np.asarray(points, np.float64)])
    tangents = np.empty_like(knots)
    tangents[0] = origin_v
    tangents[1:-1] = (knots[2:] - knots[:-2]) / (2 * spacing)
    tangents[-1] = (knots[-1] - knots[-2]) / spacing
    times = np.asarray(times, np.float64)
    last = len(knots) - 1
    beyond = times > last * spacing
    u_all = np.clip(times / spacing, 0.0, last)
    index = np.clip(np.floor(u_all).astype(int), 0, last - 1)
    u = (u_all - index)[:, None]
    p0, p1, m0, m1 = knots[index], knots[index + 1], tangents[index] * spacing, tangents[index + 1] * spacing
    h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
    xy = h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1
    dh = (6 * u**2 - 6 * u) * p0 + (3 * u**2 - 4 * u + 1) * m0 + (-6 * u**2 + 6 * u) * p1 + (3 * u**2 - 2 * u) * m1
    velocity = dh / spacing
    xy[beyond] += (times[beyond] - last * spacing)[:, None] * tangents[-1]
    velocity[beyond] = tangents[-1]
    return xy, velocity


def state_from(previous: np.ndarray, xy: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """A state ``[9]`` at ``xy`` moving at ``velocity``, with the box (and z) of ``previous``; its
    heading turns from the previous one toward the velocity's direction (the opposite one when the
    velocity points backwards: reversing) by at most :data:`MAX_CURVATURE` times the distance
    travelled."""
    state = previous.copy()
    state[State.XY] = xy
    state[State.VELOCITY] = velocity
    heading = float(previous[State.HEADING])
    turn = float(wrap_angle(np.arctan2(velocity[1], velocity[0]) - heading))
    if abs(turn) > np.pi / 2:
        turn = float(wrap_angle(turn + np.pi))
    limit = MAX_CURVATURE * float(np.hypot(*(np.asarray(xy) - previous[State.XY])))
    state[State.HEADING] = heading + float(np.clip(turn, -limit, limit))
    return state


@dataclass(frozen=True, eq=False)
class PlanRecord:
    """One replan of the ego, for pictures: the step, the rollouts ``[R, T, 2]`` and the index
    of the chosen one."""

    step: int
    rollouts: np.ndarray
    chosen: int


class World:
    """The simulated scene (see the module doc): ``scene`` the working copy, ``log`` the logged
    scene, ``start`` / ``step`` / ``end`` scene steps, ``route`` the ego's route."""

    def __init__(self, log: Scene, steps: int, pad: int) -> None:
        from motionscale.data.route import with_route

        # The route is the log's: attached before the AV's track is simulated, so the planner's
        # route input and the progress measure keep the logged route.
        log = with_route(log)
        av = log.sdc_index
        start = log.current_index
        if av < 0 or not log.tracks.valid[av, start]:
            raise DataError("the AV is not valid at the scene's current step; nothing to simulate",
                            path=log.scenario_id, field="scene.sdc_index")
        available = log.num_steps - 1 - start
        if available < 1:
            raise DataError("the log has no step after the current one", path=log.scenario_id, field="tracks")
        self.log = log
        self.ego = av
        self.start = start
        self.step = start
        self.end = start + min(steps, available)
        length = self.end + pad + 1
        state = np.zeros((log.num_tracks, length, log.tracks.state.shape[2]))
        valid = np.zeros((log.num_tracks, length), bool)
        kept = min(length, log.num_steps)
        state[:, :kept] = log.tracks.state[:, :kept]
        valid[:, :kept] = log.tracks.valid[:, :kept]
        valid[av, start + 1:] = False
        rate = 1.0 / STEP_SECONDS
        timestamps = log.timestamps[0] + np.arange(length) / rate
        tracks = Tracks(state, valid, log.tracks.ids, log.tracks.object_type)
        self.scene = dataclasses.replace(log, timestamps=timestamps, tracks=tracks, current_index=start,
                                         traffic_lights=log.traffic_lights.slice_time(0, length))
        self.route = scene_route(log)
        self.others = np.flatnonzero(np.arange(log.num_tracks) != av)
        window = slice(start, self.end + 1)
        logged = overlaps(log.tracks.state[av, window], log.tracks.state[self.others, window],
                          log.tracks.valid[self.others, window] & log.tracks.valid[av, window])
        # An overlap the logged AV had with an agent within EXCUSE_STEPS of a step excuses that
        # step: a policy close to the log meets the same (SUMO junction) overlap a little earlier
        # or later.
        counts = np.concatenate([np.zeros((logged.shape[0], 1), np.int64), np.cumsum(logged, axis=1)], axis=1)
        steps = np.arange(logged.shape[1])
        lo, hi = np.maximum(steps - EXCUSE_STEPS, 0), np.minimum(steps + EXCUSE_STEPS + 1, logged.shape[1])
        self.excused = (counts[:, hi] - counts[:, lo]) > 0
        """``[A - 1, N + 1]``: (agent, step) pairs whose overlap is excused, from the start step."""
        self.contacts = np.zeros_like(self.excused)
        """Like :attr:`excused`: agents left out after touching the ego without its fault
        (:func:`~motionscale.closedloop.outcomes.resolve_contacts`), from that step on."""
        self.cache: dict = {}
        self.plans: list[PlanRecord] = []
        self.record_plans = False
        self.first_plan: PlanRecord | None = None
        """The ego's first replan, at the start step (token planners), for open-loop measures."""

    @property
    def state(self) -> np.ndarray:
        """The working ``[A, T, 9]`` states (writable)."""
        return self.scene.tracks.state

    @property
    def valid(self) -> np.ndarray:
        """The working ``[A, T]`` validity (writable)."""
        return self.scene.tracks.valid

    def take_over(self, rows: np.ndarray) -> None:
        """Make ``rows`` simulated from the current step on: their logged future is dropped."""
        self.valid[rows, self.step + 1:] = False

    def write(self, row: int, step: int, state: np.ndarray) -> None:
        """Set track ``row``'s state at ``step`` (valid)."""
        self.state[row, step] = state
        self.valid[row, step] = True


class Planner(Protocol):
    """The ego policy."""

    name: str

    def prepare(self, world: World, seed: int) -> None:
        """Start the scenario of ``world`` (before its first step) in a run seeded ``seed``."""

    def act(self, world: World) -> np.ndarray | None:
        """The ego's state ``[9]`` at ``world.step + 1``, or None when the agents' simulator drives
        the ego (the ``sumo`` expert)."""

    def close(self) -> None:
        """Release what the planner holds (after the last scenario)."""


class Agents(Protocol):
    """The other agents."""

    name: str

    def prepare(self, world: World, seed: int) -> None:
        """Start the scenario of ``world`` (before its first step) in a run seeded ``seed``."""

    def advance(self, world: World, ego_next: np.ndarray | None) -> None:
        """Write the agents' states at ``world.step + 1`` (the ego's too when ``ego_next`` is None);
        ``ego_next`` is the ego's state there, for agents that react to it."""

    def close(self) -> None:
        """Release what the agents hold (after the last scenario)."""


class EndOfScenario(Exception):
    """A scenario ends before its planned length (the ego left the simulation, the log ended)."""


class Timer:
    """Wall seconds per named part, summed over calls."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def part(self, name: str):
        """A context manager adding the time spent inside to ``name``."""
        timer = self

        class _Part:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.seconds[name] += time.perf_counter() - self.t0

        return _Part()


class Stateless:
    """``prepare`` and ``close`` of a policy that keeps nothing from one scenario to the next."""

    def prepare(self, world: World, seed: int) -> None:
        """Nothing to set up."""

    def close(self) -> None:
        """Nothing to release."""


class LogPlanner(Stateless):
    """The logged driver (expert replay): the ego follows its log exactly."""

    name = "log"

    def act(self, world: World) -> np.ndarray:
        """The logged state at the next step."""
        nxt = world.step + 1
        if not world.log.tracks.valid[world.ego, nxt]:
            raise EndOfScenario("log_ended")
        return world.log.tracks.state[world.ego, nxt].copy()


class ConstantVelocityPlanner(Stateless):
    """Constant speed (the AV's speed at the start) along the route, heading along the route."""

    name = "constant-velocity"

    def act(self, world: World) -> np.ndarray:
        """The state ``speed * elapsed`` metres along the route from the start pose."""
        start = world.state[world.ego, world.start]
        speed = float(np.hypot(*start[State.VELOCITY]))
        s = float(arc_length(world.route, start[State.XY])) + speed * (world.step + 1 - world.start) * STEP_SECONDS
        xy, heading = point_at(world.route, np.array(s))
        state = start.copy()
        state[State.XY] = xy
        state[State.HEADING] = float(heading)
        state[State.VELOCITY] = speed * np.array([np.cos(heading), np.sin(heading)])
        return state


class SumoPlanner(Stateless):
    """SUMO's own driver model as the ego (the reactive expert); only with SUMO agents."""

    name = "sumo"

    def act(self, world: World) -> None:
        """None: the SUMO agents move the ego."""
        return None


class TokenPlanner(abc.ABC):
    """The execution path of every token planner: every ``replan_every`` steps it featurises the
    simulated scene at the current step, gets ``[1, R, M, T]`` motion tokens for it
    (:meth:`tokens`), decodes the AV's slot to world plans
    (:func:`~motionscale.predict.frames.decode_rollouts`), picks one by
    :func:`~motionscale.closedloop.selection.select_plan` and executes it along its spline.
    The first replan of a scenario is kept in ``world.first_plan`` (open-loop measures)."""

    def __init__(self, config, tokenizer, *, alpha: float, replan_every: int, name: str,
                 timer: Timer | None = None) -> None:
        self.config = config
        self.tokenizer = tokenizer
        self.alpha = alpha
        self.replan_every = replan_every
        self.name = name
        self.timer = timer or Timer()
        self._plan: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None

    def prepare(self, world: World, seed: int) -> None:
        """Forget the previous scenario's plan."""
        self._plan = None

    def close(self) -> None:
        """Nothing to release."""

    def input_scene(self, world: World) -> Scene:
        """The scene the planner's example is built from: the simulated one."""
        return world.scene

    @abc.abstractmethod
    def tokens(self, arrays: dict, example) -> np.ndarray:
        """Motion tokens ``[1, R, M, T]`` for the example ``arrays`` (of ``example``)."""

    def act(self, world: World) -> np.ndarray:
        """Replan when due, then the state 0.1 s further along the current plan."""
        from motionscale.examples import SceneExample, Skipped, build_example, stack_arrays
        from motionscale.predict.frames import decode_rollouts

        k = world.step
        if self._plan is None or (k - self._plan[0]) >= self.replan_every:
            with self.timer.part("featurise"):
                example = build_example(self.input_scene(world), k, self.config, cache=world.cache)
                if isinstance(example, Skipped):
                    raise DataError(f"no planner input at step {k}: {example.detail}", path=world.log.scenario_id)
                arrays = stack_arrays([SceneExample(world.scene, example)])
            with self.timer.part("sample"):
                tokens = self.tokens(arrays, example)
            with self.timer.part("decode"):
                slot = int(np.flatnonzero(example.modeled.is_av)[0])
                rollouts = decode_rollouts(tokens, arrays, self.tokenizer)[0, :, slot]
            with self.timer.part("select"):
                here = world.state[world.ego, k]
                choice = select_plan(rollouts, world.route, self.alpha, start=here[State.XY])
            self._plan = (k, here[State.XY].copy(), here[State.VELOCITY].copy(), rollouts[choice.index])
            record = PlanRecord(k, rollouts.astype(np.float32), choice.index)
            if k == world.start:
                world.first_plan = record
            if world.record_plans:
                world.plans.append(record)
        plan_step, origin, velocity, points = self._plan
        xy, v = spline_states(origin, velocity, points, np.array([(k + 1 - plan_step) * STEP_SECONDS]))
        return state_from(world.state[world.ego, k], xy[0], v[0])


class ModelPlanner(TokenPlanner):
    """A trained model as the ego policy: it samples ``rollouts`` token plans for the AV's slot per
    replan (:meth:`~motionscale.predict.ModelPredictor.sample_tokens`, seeded per scenario)."""

    def __init__(self, model, config, *, rollouts: int, alpha: float, replan_every: int, name: str = "model",
                 timer: Timer | None = None) -> None:
        from motionscale.predict import ModelPredictor

        # Seeded per scenario by prepare.
        self.predictor = ModelPredictor(model, config, rollouts=rollouts)
        super().__init__(config, self.predictor.tokenizer, alpha=alpha, replan_every=replan_every, name=name,
                         timer=timer)

    def prepare(self, world: World, seed: int) -> None:
        """Forget the previous scenario's plan; seed sampling from ``seed`` and the scenario (so
        scenarios do not depend on their order)."""
        super().prepare(world, seed)
        self.predictor.seed = scenario_seed(seed, world.log.scenario_id)
        self.predictor.examples_drawn = 0

    def tokens(self, arrays: dict, example) -> np.ndarray:
        """``rollouts`` sampled token plans."""
        return self.predictor.sample_tokens(arrays)


class LogTokensPlanner(TokenPlanner):
    """The execution-path oracle (``--planner log-tokens``): the logged AV future, tokenized from the
    simulated ego's current state with the planner's tokenizer, executed through the learned
    planner's path (:class:`TokenPlanner`). Where it fails and log replay does not, the fault is
    the plumbing (tokens, frames, replanning, execution), not a model."""

    def __init__(self, config, *, replan_every: int, name: str = "log-tokens", timer: Timer | None = None) -> None:
        from motionscale.tokens.tokenizer import VerletTokenizer

        super().__init__(config, VerletTokenizer(config.tokens), alpha=0.0, replan_every=replan_every, name=name,
                         timer=timer)

    def input_scene(self, world: World) -> Scene:
        """The simulated scene with the ego's logged future after the current step (the targets)."""
        k, ego = world.step, world.ego
        state, valid = world.state.copy(), world.valid.copy()
        logged = slice(k + 1, min(world.log.num_steps, state.shape[1]))
        state[ego, logged] = world.log.tracks.state[ego, logged]
        valid[ego, logged] = world.log.tracks.valid[ego, logged]
        tracks = dataclasses.replace(world.scene.tracks, state=state, valid=valid)
        return dataclasses.replace(world.scene, tracks=tracks)

    def tokens(self, arrays: dict, example) -> np.ndarray:
        """The example's target tokens: the log's future as the one plan."""
        return example.modeled.tokens[None, None].astype(np.int64)


class LogAgents(Stateless):
    """Log playback: every other agent follows its log (non-reactive; the working scene holds it)."""

    name = "log"

    def advance(self, world: World, ego_next: np.ndarray | None) -> None:
        """Nothing to do: the logged states are in place."""
        if ego_next is None:
            raise ConfigError("the sumo planner needs --agents sumo (SUMO drives that ego)")


def run_scenario(log: Scene, planner: Planner, agents: Agents, settings: SimSettings, *, alpha: float = 0.0,
                 pad: int = 1, record_plans: bool = False, timer: Timer | None = None) -> tuple[ScenarioOutcome, World]:
    """Simulate one scenario; returns its outcome (recording ``alpha``, the planner's progress
    bonus) and the final world (for pictures). The caller closes ``planner`` and ``agents`` when
    its last scenario is done."""
    timer = timer or Timer()
    world = World(log, settings.steps, pad)
    world.record_plans = record_plans
    rule = settings.rule
    planner.prepare(world, settings.seed)
    agents.prepare(world, settings.seed)
    others = world.others
    end = "completed"
    while world.step < world.end:
        try:
            with timer.part("plan"):
                ego_next = planner.act(world)
            with timer.part("agents"):
                agents.advance(world, ego_next)
        except EndOfScenario as stop:
            end = str(stop)
            break
        nxt = world.step + 1
        if ego_next is not None:
            world.write(world.ego, nxt, ego_next)
        world.step = nxt
        with timer.part("check"):
            pair, columns = [world.start, nxt], [0, nxt - world.start]
            hit, _, _, contacts = resolve_contacts(
                world.state[world.ego, pair], world.state[others][:, pair], world.valid[others][:, pair],
                world.excused[:, columns] | world.contacts[:, columns], rule)
            for _, row, _ in contacts:
                world.contacts[row, nxt - world.start:] = True
        if hit >= 0:
            end = "collision"
            break
    steps = slice(world.start, world.step + 1)
    logged = world.log.tracks.state[world.ego, world.start:world.step + 1]
    outcome = scenario_outcome(
        scenario_id=log.scenario_id, planner=planner.name, agents=agents.name, alpha=alpha,
        ego=world.state[world.ego, steps], others=world.state[others, steps], others_valid=world.valid[others, steps],
        others_ids=log.tracks.ids[others], logged_ego=logged, excused=world.excused[:, :world.step - world.start + 1],
        route=world.route, features=log.map_features, rule=rule, end=end,
        kind=scenario_kind(world.log, world.route, world.end - world.start),
        open_loop=open_loop_measures(world.log, world.first_plan))
    return outcome, world


def scenario_seed(seed: int, scenario_id: str) -> int:
    """The sampling seed of one scenario of a run seeded ``seed``: a function of the two only, so
    a scenario's result does not depend on which others run before it (resumable, reorderable)."""
    digest = hashlib.blake2b(f"{seed}:{scenario_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") % (2**63)
