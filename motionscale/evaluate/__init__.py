"""Evaluation of trained models and baselines: sampling, decoding to the world frame, rollout
aggregation and the metrics, tied together (``motionscale evaluate``, docs/evaluate.md).

- :mod:`~motionscale.evaluate.sources`: (scene, example) pairs from a shard directory's
  validation split or from raw scenario files;
- :mod:`~motionscale.evaluate.truth`: ground truth in the metrics' layout;
- predictions come from :mod:`motionscale.predict` (a trained model's R rollouts -> K modes, or a
  kinematic baseline);
- :mod:`~motionscale.evaluate.evaluator`: the loop and the accumulators (minADE / minFDE / wADE
  per agent group, the WOMD motion metrics);
- :mod:`~motionscale.evaluate.report`: the terminal table;
- :mod:`~motionscale.evaluate.settings` and :mod:`~motionscale.evaluate.run`: one evaluation's
  :class:`EvaluationSettings` and :func:`evaluate`, which ties the above together into an
  :class:`~motionscale.evaluate.results.EvaluationReport`;
- :mod:`~motionscale.evaluate.loss`: a checkpoint's cross-entropy on any shards, with ablations
  (:func:`~motionscale.evaluate.loss.evaluate_loss`).
"""

from motionscale.evaluate.evaluator import GROUPS, DisplacementAccumulator, run_evaluation, summarize
from motionscale.evaluate.truth import future_truth, womd_ground_truth
from motionscale.evaluate.results import EvaluationReport
from motionscale.evaluate.run import evaluate
from motionscale.evaluate.settings import EvaluationSettings
from motionscale.evaluate.sources import EvalData, open_eval_data

__all__ = ["GROUPS", "DisplacementAccumulator", "EvalData", "EvaluationReport", "EvaluationSettings", "evaluate",
           "future_truth", "open_eval_data", "run_evaluation", "summarize", "womd_ground_truth"]
