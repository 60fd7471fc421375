"""The settings of one evaluation: a frozen dataclass whose fields give ``motionscale evaluate``
its flags (:func:`motionscale.cliargs.add_settings_arguments`) and :func:`~motionscale.evaluate.run.evaluate`
its input. A value the evaluation cannot use is refused here, by field name, before anything is
loaded.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from motionscale.errors import ConfigError
from motionscale.evaluate.evaluator import AGENT_SETS
from motionscale.metrics import MotionMetricsConfig
from motionscale.predict.aggregate import AGGREGATIONS, MODE_SCORES, AggregationConfig, check_aggregation_memory
from motionscale.predict.predictors import BASELINES
from motionscale.settings import setting

SECTIONS = {
    "predictor": "exactly one of --checkpoint and --baseline",
    "sampling": "the model's joint rollouts",
    "aggregation": "rollouts -> K modes: greedy NMS over endpoints, k-means rounds, mode probabilities",
    "metrics": "what is scored",
    "output": "where the report and the pictures go",
    "runtime": "where and how it runs",
}
"""The sections of :class:`EvaluationSettings` (flag groups of ``motionscale evaluate --help``)."""

_AGGREGATION = AggregationConfig()


@dataclass(frozen=True)
class EvaluationSettings:
    """One evaluation of a trained run (``checkpoint``) or a kinematic baseline (``baseline``) on
    ``data``: a shard directory (its validation split) or scenario files. ``rollouts`` holds the
    rollout counts R, sorted and distinct; several evaluate every R from one sample of the
    largest. The aggregation fields are those of
    :class:`~motionscale.predict.aggregate.AggregationConfig` (:meth:`aggregation_config`) and
    share its defaults."""

    checkpoint: str | None = setting(None, "run directory of `motionscale train` (its last checkpoint and example "
                                           "config)", "predictor")
    baseline: str | None = setting(None, "evaluate a kinematic baseline instead of a model (one mode, probability 1)",
                                   "predictor", choices=BASELINES)
    preset: str | None = setting(None, "example preset for a baseline on scenario files (default womd; a model uses "
                                       "its run's config)", "predictor", choices=("womd", "paper"))
    data: tuple[str, ...] = setting((), "a prepared shard directory (its validation split, scenes re-read from the "
                                        "manifest's sources) or scenario files / folders of any source (every scene)")

    rollouts: tuple[int, ...] = setting((64,), "joint rollouts R sampled per example; a list (8,16,...,1024) "
                                               "evaluates every R on the same examples from one sample of the largest "
                                               "(its first R rollouts), with per-R results in the JSON", "sampling")
    top_p: float = setting(0.95, "nucleus sampling mass", "sampling")
    temperature: float = setting(1.0, "sampling temperature", "sampling")
    seed: int = setting(0, "seed of the sampling generator (same seed, batch and memory budget: same numbers)",
                        "sampling")
    memory_mb: float = setting(1024.0, "memory budget of one sampling call and of the aggregation's distances; "
                                       "rollouts are sampled, and their NMS distances computed, in chunks that fit",
                               "sampling")

    threshold: float = setting(_AGGREGATION.threshold, "NMS coverage radius of the endpoints (m)", "aggregation")
    iterations: int = setting(_AGGREGATION.iterations, "k-means refinement rounds after NMS", "aggregation")
    aggregation: str = setting(_AGGREGATION.kind, "modes per agent (marginal, the report's metrics) or per joint "
                                                  "future of all modeled agents", "aggregation", choices=AGGREGATIONS)
    mode_scores: str = setting(_AGGREGATION.mode_scores, "a mode's probability: the share of rollouts in it, or their "
                                                         "summed likelihood under the model (docs/diagnostics.md)",
                               "aggregation", choices=MODE_SCORES)
    score_temperature: float = setting(_AGGREGATION.score_temperature,
                                       "mode probabilities become mass^(1/T), renormalised (1: the plain shares, the "
                                       "report's; T < 1 sharpens them, which moves mAP and wADE, docs/diagnostics.md)",
                                       "aggregation")

    modes: int = setting(12, "modes K for minADE / minFDE / wADE", "metrics")
    womd_modes: int = setting(6, "modes K for the WOMD metrics (at most 6: the official config scores 6 predictions)",
                              "metrics")
    agents: str = setting("modeled", "evaluated agents: every modeled agent, or only those in the scene's "
                                     "tracks_to_predict", "metrics", choices=AGENT_SETS)
    max_examples: int | None = setting(None, "stop after this many examples", "metrics")

    out: str | None = setting(None, "also write the JSON result to this file (atomically)", "output")
    plots: str | None = setting(None, "write bird's-eye views with the predicted modes and the ground truth to this "
                                      "folder", "output")
    plot_examples: int = setting(4, "how many examples (the first ones) --plots draws", "output")

    batch: int = setting(8, "examples per batch", "runtime")
    device: str = setting("auto", "auto, cpu or cuda", "runtime", choices=("auto", "cpu", "cuda"))
    threads: int = setting(0, "torch CPU threads (0: torch's default)", "runtime")

    def __post_init__(self) -> None:
        if (self.checkpoint is None) == (self.baseline is None):
            raise ConfigError("evaluate.checkpoint, evaluate.baseline: give exactly one of --checkpoint RUN and "
                              "--baseline NAME")
        if self.checkpoint is not None and self.preset is not None:
            raise ConfigError("evaluate.preset is for baselines; a model is evaluated with its run's example config")
        for f in dataclasses.fields(self):
            value, choices = getattr(self, f.name), f.metadata["choices"]
            if choices and value is not None and value not in choices:
                raise ConfigError(f"evaluate.{f.name} must be one of {', '.join(choices)}, got {value!r}")
        # Paths given as Path objects or lists (a caller's, a job file's) are stored as the CLI gives them.
        object.__setattr__(self, "data", tuple(str(p) for p in self.data))
        for name in ("checkpoint", "out", "plots"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, str(getattr(self, name)))
        if not self.data:
            raise ConfigError("evaluate.data: give a shard directory or scenario files")
        least = {"modes": 1, "womd_modes": 1, "batch": 1, "seed": 0, "plot_examples": 0, "threads": 0,
                 "max_examples": 1}
        for name, bound in least.items():
            value = getattr(self, name)
            if name == "max_examples" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < bound:
                raise ConfigError(f"evaluate.{name} must be an integer >= {bound}, got {value!r}")
        if not self.rollouts or any(isinstance(r, bool) or not isinstance(r, int) or r < 1 for r in self.rollouts):
            raise ConfigError(f"evaluate.rollouts must be counts >= 1, got {list(self.rollouts)}")
        object.__setattr__(self, "rollouts", tuple(sorted(set(self.rollouts))))
        for name in ("top_p", "temperature", "memory_mb"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
                raise ConfigError(f"evaluate.{name} must be a finite number > 0, got {value!r}")
        if self.top_p > 1:
            raise ConfigError(f"evaluate.top_p must be in (0, 1], got {self.top_p}")
        self.aggregation_config()  # refuses a bad threshold, iterations or score temperature by name
        # Before anything is sampled: the largest R must have a bounded way to be aggregated.
        check_aggregation_memory(self.rollouts[-1], self.memory_mb * 2**20)
        limit = MotionMetricsConfig().max_predictions
        if self.womd_modes > limit:
            # The official config scores at most max_predictions trajectories per agent and drops
            # the rest, so K = 8 would be reported while 6 were scored.
            raise ConfigError(f"evaluate.womd_modes (--womd-modes {self.womd_modes}): the WOMD motion metrics score at "
                              f"most {limit} modes per agent (the official config's max_predictions); use --modes for "
                              f"K = {self.womd_modes} in minADE / minFDE / wADE")

    def aggregation_config(self) -> AggregationConfig:
        """How the model's rollouts become modes, within the evaluation's memory budget."""
        return AggregationConfig(threshold=self.threshold, iterations=self.iterations, kind=self.aggregation,
                                 mode_scores=self.mode_scores, score_temperature=self.score_temperature,
                                 memory_mb=self.memory_mb)
