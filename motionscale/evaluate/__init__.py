"""Evaluation of trained models and baselines: sampling, decoding to the world frame, rollout
aggregation and the metrics, tied together (``motionscale evaluate``, docs/evaluate.md).

- :mod:`~motionscale.evaluate.sources`: (scene, example) pairs from a shard directory's
  validation split or from raw scenario files;
- :mod:`~motionscale.evaluate.frames`: tokens -> world positions, ground truth in the metrics' layout;
- :mod:`~motionscale.evaluate.predictors`: a trained model (R rollouts -> K modes) and the
  kinematic baselines behind one interface;
- :mod:`~motionscale.evaluate.evaluator`: the loop and the accumulators (minADE / minFDE / wADE
  per agent group, the WOMD motion metrics);
- :mod:`~motionscale.evaluate.report`: the terminal table.
"""

from motionscale.evaluate.evaluator import GROUPS, DisplacementAccumulator, run_evaluation, summarize
from motionscale.evaluate.frames import decode_rollouts, frame_to_world, future_truth, womd_ground_truth
from motionscale.evaluate.predictors import BASELINES, BaselinePredictor, ModelPredictor
from motionscale.evaluate.sources import EvalData, EvalItem, open_eval_data

__all__ = [
    "BASELINES", "GROUPS", "BaselinePredictor", "DisplacementAccumulator", "EvalData", "EvalItem", "ModelPredictor",
    "decode_rollouts", "frame_to_world", "future_truth", "open_eval_data", "run_evaluation", "summarize",
    "womd_ground_truth",
]
