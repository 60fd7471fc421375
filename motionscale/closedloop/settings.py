"""The closed-loop settings ``sim run``, ``sim calibrate`` and ``study closedloop`` share.

:class:`SimSettings` holds what every closed-loop simulation is run with: the other agents, the
ego model's sampling and replanning, the simulated length, the seed, the failure rule and the
threads. Its defaults are the report's setting (R = 128 rollouts, a replan every 0.1 s, 30 s, reactive
agents where the scenes' simulator is at hand: SUMO for `data synth` scenes, log playback elsewhere);
its fields make the flags of each command (:func:`motionscale.cliargs.add_settings_arguments`).
"""

from __future__ import annotations

from dataclasses import dataclass

from motionscale.closedloop.outcomes import COLLISION_RULES, STEP_SECONDS, FailureRule
from motionscale.errors import ConfigError
from motionscale.settings import setting

SECTION = "simulation"
SECTIONS = {SECTION: "how every scene is simulated and judged (docs/closedloop.md)"}
"""The flag group of :class:`SimSettings` in ``--help``."""


@dataclass(frozen=True)
class SimSettings:
    """How scenes are simulated: agents, ego sampling and replanning, length, seed, failure rule."""

    agents: str = setting("auto", "the other agents: auto (the default: sumo for the scenes of one `data synth` "
                                  "folder, log elsewhere), log (playback), sumo (reactive SUMO traffic: the scenes "
                                  "must be a `data synth` folder; synthesise it with --segment-seconds 35 or more "
                                  "and --shard-size 4, docs/closedloop.md), model:RUN (learned sim agents from a "
                                  "multi-agent run, replanning at 2 Hz; the agents it does not model play their log)",
                          SECTION)
    rollouts: int = setting(128, "ego rollouts R sampled per replan", SECTION)
    replan_every: int = setting(1, "simulated 0.1 s steps between ego replans (1: every step, as the report)",
                                SECTION)
    seconds: float = setting(30.0, "simulated seconds after the history window (shorter where the log ends: WOMD "
                                   "gives 8 s)", SECTION)
    seed: int = setting(0, "sampling seed (same seed, same results; a study's fine-tunes use it too)", SECTION)
    relative: float = setting(0.2, "a progress differs significantly when it is off the logged driver's by more "
                                   "than this share ...", SECTION)
    margin: float = setting(5.0, "... plus this many metres", SECTION)
    collisions: str = setting("at-fault", "which collisions fail a scenario: at-fault (those the ego causes, by "
                                          "nuPlan's collision types: not when the ego is stopped or hit on its "
                                          "rear) or any (every contact, as Waymax)", SECTION, choices=COLLISION_RULES)
    threads: int = setting(1, "torch CPU threads (below 1: 1)", SECTION)

    def __post_init__(self) -> None:
        if not self.seconds > 0:
            raise ConfigError(f"--seconds must be > 0, got {self.seconds}")
        for name in ("rollouts", "replan_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        self.rule  # refuses a collision rule, share or margin out of range

    @property
    def steps(self) -> int:
        """Simulated steps asked for."""
        return int(round(self.seconds / STEP_SECONDS))

    @property
    def rule(self) -> FailureRule:
        """When a scenario fails (:class:`~motionscale.closedloop.outcomes.FailureRule`)."""
        return FailureRule(relative=self.relative, margin=self.margin, collisions=self.collisions)

    def recorded(self) -> dict:
        """The settings the results depend on (all but ``threads``), for a folder's settings.json."""
        return {"agents": self.agents, "rollouts": self.rollouts, "replan_every": self.replan_every,
                "seconds": self.seconds, "seed": self.seed, "relative": self.relative, "margin": self.margin,
                "collisions": self.collisions}
