"""Motion-forecasting metrics as pure numpy functions.

- :mod:`~motionscale.metrics.trajectory_types`: the WOMD mAP trajectory-type buckets;
- :mod:`~motionscale.metrics.displacement`: ADE/FDE per mode, minADE, minFDE, wADE (report §5.1);
- :mod:`~motionscale.metrics.womd`: the official WOMD motion metrics (miss rate, overlap rate,
  mAP, soft mAP, ...), batch by batch through :class:`MotionMetricsAccumulator` or in one call
  through :func:`womd_motion_metrics`;
- :mod:`~motionscale.metrics.boxes`: the oriented-box intersection test behind the overlap rate.
"""

from motionscale.metrics.displacement import (
    average_displacement,
    final_displacement,
    min_ade,
    min_fde,
    weighted_ade,
)
from motionscale.metrics.trajectory_types import TRAJECTORY_TYPE_NAMES, classify_trajectories
from motionscale.metrics.womd import (
    MotionMetricsAccumulator,
    MotionMetricsConfig,
    StepConfig,
    womd_motion_metrics,
)

__all__ = [
    "TRAJECTORY_TYPE_NAMES", "MotionMetricsAccumulator", "MotionMetricsConfig", "StepConfig",
    "average_displacement", "classify_trajectories", "final_displacement", "min_ade", "min_fde",
    "weighted_ade", "womd_motion_metrics",
]
