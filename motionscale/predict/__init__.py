"""Prediction: from a trained model or a kinematic rule to weighted modes in the world frame.

- :mod:`~motionscale.predict.sampling`: R joint rollouts of motion tokens through the KV cache;
- :mod:`~motionscale.predict.frames`: tokens -> world positions;
- :mod:`~motionscale.predict.aggregate`: rollouts -> K modes per agent (marginal) or joint;
- :mod:`~motionscale.predict.baselines`: constant velocity and constant turn rate and velocity;
- :mod:`~motionscale.predict.predictors`: the :class:`Predictor` protocol, the model and the
  baselines behind it.

Evaluation and the closed-loop planner consume predictors; nothing here imports them.
"""

from motionscale.predict.aggregate import AGGREGATIONS, AgentModes, AggregatedModes, AggregationConfig
from motionscale.predict.predictors import BASELINES, BaselinePredictor, ModelPredictor, Predictor

# ``aggregate`` (the function) is not re-exported: it would shadow the submodule of that name.
__all__ = ["AGGREGATIONS", "BASELINES", "AgentModes", "AggregatedModes", "AggregationConfig", "BaselinePredictor",
           "ModelPredictor", "Predictor"]
