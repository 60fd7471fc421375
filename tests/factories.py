"""Synthetic tracks shared by the tests (one factory each, instead of a copy per test file)."""

from __future__ import annotations

import numpy as np

from motionscale.data.scene import State


def straight_state(steps: int, current: int, at: tuple[float, float], heading: float, speed: float,
                   z: float = 0.0, size: tuple[float, float, float] = (4.5, 2.0, 1.6)) -> np.ndarray:
    """``[steps, 9]`` states at 10 Hz moving at ``speed`` along ``heading``, at ``at`` at step ``current``."""
    t = (np.arange(steps) - current) * 0.1
    direction = np.array([np.cos(heading), np.sin(heading)])
    state = np.zeros((steps, 9))
    state[:, State.XY] = np.asarray(at) + speed * t[:, None] * direction
    state[:, 2] = z
    state[:, State.BOX] = size
    state[:, State.HEADING] = heading
    state[:, State.VELOCITY] = speed * direction
    return state
