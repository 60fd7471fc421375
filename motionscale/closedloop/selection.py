"""Consensus plan selection (the report §5.2, eq. 4).

Of R sampled ego rollouts ``y_1..y_R`` the planner executes

    y* = argmin_i  (1/R) sum_j ADE(y_i, y_j)  -  alpha (Progress(y_i) - (1/R) sum_j Progress(y_j))

the rollout closest on average to all the others (the consensus, a medoid) with a bonus for
progressing farther along the route than the average rollout; ``alpha`` (metres of consensus
distance per metre of progress) calibrates the policy's assertiveness.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from motionscale.data.route import arc_length
from motionscale.errors import ConfigError


@dataclass(frozen=True, eq=False)
class Selection:
    """The chosen rollout ``index`` and, per rollout, ``consensus [R]`` (mean ADE to all
    rollouts), ``progress [R]`` (metres along the route) and the ``score [R]`` minimised."""

    index: int
    consensus: np.ndarray
    progress: np.ndarray
    score: np.ndarray


def select_plan(rollouts: np.ndarray, route: np.ndarray, alpha: float, start: np.ndarray | None = None) -> Selection:
    """Pick a plan from ``rollouts [R, T, 2]`` (world positions) by the rule of the module doc.

    Progress is the arc length along ``route [P, 2]`` of a rollout's last point minus that of
    ``start [2]`` (default: the route's first point; the offset is the same for every rollout and
    cancels in the score). Ties go to the lowest index. Pure: same inputs, same choice.
    """
    rollouts = np.asarray(rollouts, np.float64)
    if rollouts.ndim != 3 or rollouts.shape[-1] != 2 or rollouts.shape[0] < 1:
        raise ConfigError(f"rollouts must be [R >= 1, T, 2], got shape {rollouts.shape}")
    if not np.isfinite(alpha):
        raise ConfigError(f"alpha must be finite, got {alpha}")
    # Pairwise distances per time step, [T, R, R]: torch's exact (no matmul expansion) kernel,
    # 7x faster than numpy broadcasting at R = 128 and as precise.
    per_step = torch.from_numpy(np.ascontiguousarray(rollouts.transpose(1, 0, 2)))
    distance = torch.cdist(per_step, per_step, compute_mode="donot_use_mm_for_euclid_dist")
    consensus = distance.mean(dim=0).mean(dim=1).numpy()
    progress = arc_length(route, rollouts[:, -1])
    if start is not None:
        progress = progress - float(arc_length(route, np.asarray(start, np.float64)))
    score = consensus - alpha * (progress - progress.mean())
    return Selection(index=int(np.argmin(score)), consensus=consensus, progress=progress, score=score)
