"""Open-loop measures of the AV's plan at a scenario's start step, beside constant velocity
(docs/closedloop.md#outcomes-and-eta).

The planner's first replan (``World.first_plan``: its rollouts ``[R, T, 2]`` at 2 Hz and the one
chosen) against the logged AV at the start step + 5 i (i = 1 .. 16, the 8 s of a WOMD
prediction), over the logged steps that are valid: the chosen plan's ADE, the minimum ADE over
the R rollouts, and WOMD's miss at 8 s (:func:`motionscale.metrics.womd.misses` with the
challenge's 8 s thresholds, scaled by the AV's start speed); and the same ADE and miss for the
start velocity extrapolated straight (:func:`motionscale.predict.baselines.constant_velocity`).
NaN where there is no plan (a baseline planner) or nothing to compare with (no valid logged step;
for the miss, the step at 8 s).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from motionscale.data.scene import Scene, State
from motionscale.metrics.displacement import average_displacement
from motionscale.metrics.womd import MotionMetricsConfig, misses, speed_scale

METRICS = MotionMetricsConfig()
POINTS = METRICS.num_prediction_steps
"""2 Hz points compared: the 8 s of a WOMD prediction."""
STEP_RATIO = METRICS.step_ratio
"""10 Hz log steps per 2 Hz plan point."""
MISS_STEP = next(s for s in METRICS.step_configurations if s.measurement_step == POINTS - 1)
"""The WOMD miss thresholds at 8 s (the last prediction step)."""


@dataclass(frozen=True)
class OpenLoop:
    """One scenario's open-loop measures (module doc); NaN where undefined, a miss is 1.0 or 0.0."""

    open_loop_ade: float = math.nan
    open_loop_min_ade: float = math.nan
    open_loop_miss: float = math.nan
    cv_ade: float = math.nan
    cv_miss: float = math.nan


FIELDS = tuple(f.name for f in dataclasses.fields(OpenLoop))


class Plan(Protocol):
    """A replan as the simulator records it (:class:`~motionscale.closedloop.simulator.PlanRecord`)."""

    rollouts: np.ndarray
    """``[R, T, 2]`` world positions at 2 Hz after the plan's step."""
    chosen: int
    """The index of the rollout executed."""

def _truth(log: Scene, points: int) -> tuple[np.ndarray, np.ndarray]:
    """The logged AV's positions ``[points, 2]`` at the current step + 5 (i + 1) and their validity."""
    steps = log.current_index + STEP_RATIO * (np.arange(points) + 1)
    inside = steps < log.num_steps
    steps = np.minimum(steps, log.num_steps - 1)
    return log.tracks.state[log.sdc_index, steps][:, State.XY], log.tracks.valid[log.sdc_index, steps] & inside


def _miss(plan: np.ndarray, log: Scene, truth: np.ndarray, valid: np.ndarray) -> float:
    """WOMD's 8 s miss of one plan ``[T, 2]`` (NaN when the plan or the log stops short of 8 s)."""
    at = MISS_STEP.measurement_step
    if plan.shape[0] <= at or not valid[at]:
        return math.nan
    av = log.tracks.state[log.sdc_index]
    heading = av[log.current_index + STEP_RATIO * (at + 1), State.HEADING]
    scale = speed_scale(np.hypot(*av[log.current_index, State.VELOCITY]), METRICS)
    return float(misses(plan[at] - truth[at], heading, scale, MISS_STEP))


def open_loop_measures(log: Scene, plan: Plan | None) -> OpenLoop:
    """The :class:`OpenLoop` measures of the planner's first replan ``plan`` (None for a planner
    without plans) against the logged scene ``log`` from its current step (module doc)."""
    # predict pulls in the example builder: imported here so the outcomes (and settings) load without it.
    from motionscale.predict.baselines import constant_velocity

    truth, valid = _truth(log, POINTS)
    if not valid.any():
        return OpenLoop()
    cv = constant_velocity(log, np.array([log.sdc_index]), POINTS, float(METRICS.prediction_steps_per_second))[0]
    measures = {"cv_ade": float(average_displacement(cv, truth, valid)[0]), "cv_miss": _miss(cv[0], log, truth, valid)}
    if plan is not None:
        points = min(plan.rollouts.shape[1], POINTS)
        rollouts = plan.rollouts[:, :points]
        ade = average_displacement(rollouts, truth[:points], valid[:points])
        if np.isfinite(ade).any():
            measures.update(open_loop_ade=float(ade[plan.chosen]), open_loop_min_ade=float(np.nanmin(ade)),
                            open_loop_miss=_miss(rollouts[plan.chosen], log, truth, valid))
    return OpenLoop(**measures)
