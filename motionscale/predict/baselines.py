"""Kinematic baseline predictors: the floor every metrics table is compared against.

Both extrapolate each track from its last valid state at or before the scene's current step
(normally the current step itself), in the world frame, at the WOMD prediction rate (2 Hz: step
``i`` is ``(i + 1) / rate`` seconds after the current time):

- :func:`constant_velocity`: ``p(t) = p0 + v0 t`` with the state's velocity ``(vx, vy)``;
- :func:`constant_turn_rate_velocity` (CTRV): the speed ``|v0|`` is kept and the direction of
  motion turns at a constant yaw rate, estimated from the heading change over the last
  ``yaw_rate_window`` history steps (clipped to ``max_yaw_rate``); with zero yaw rate it is the
  constant-velocity prediction.

Both return ``[len(track_indices), 1, num_steps, 2]`` (one mode), NaN for a track without any
valid history step.
"""

from __future__ import annotations

import numpy as np

from motionscale.data.scene import Scene, State
from motionscale.errors import ConfigError, SchemaError
from motionscale.metrics.trajectory_types import wrap_angle

WOMD_PREDICTION_STEPS = 16
WOMD_PREDICTION_RATE = 2.0


def _last_history_state(scene: Scene, track_indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(state [N, 9] at the last valid history step, that step [N], whether there is one [N])."""
    history = scene.tracks.valid[track_indices, : scene.current_index + 1]
    has = history.any(axis=1)
    last = scene.current_index - np.argmax(history[:, ::-1], axis=1)
    state = scene.tracks.state[track_indices, last]
    return state, last, has


def _check(scene: Scene, track_indices, num_steps: int, rate: float) -> np.ndarray:
    indices = np.asarray(scene.tracks_to_predict if track_indices is None else track_indices, dtype=np.int64)
    if indices.ndim != 1:
        raise SchemaError(f"expected a 1-D list of track indices, got shape {indices.shape}", field="track_indices")
    if indices.size and (indices.min() < 0 or indices.max() >= scene.num_tracks):
        raise SchemaError(f"indices must be in 0..{scene.num_tracks - 1}", field="track_indices")
    if num_steps < 1 or not rate > 0:
        raise ConfigError(f"num_steps must be >= 1 and rate > 0, got {num_steps} and {rate}")
    return indices


def _horizons(scene: Scene, last: np.ndarray, num_steps: int, rate: float) -> np.ndarray:
    """Seconds from each track's last valid state to every prediction step, ``[N, num_steps]``."""
    gap = scene.timestamps[scene.current_index] - scene.timestamps[last]
    return gap[:, None] + (np.arange(num_steps) + 1) / rate


def constant_velocity(
    scene: Scene,
    track_indices: np.ndarray | None = None,
    num_steps: int = WOMD_PREDICTION_STEPS,
    rate: float = WOMD_PREDICTION_RATE,
) -> np.ndarray:
    """Constant-velocity prediction ``[N, 1, num_steps, 2]`` of ``track_indices`` (default: the
    scene's tracks to predict), ``rate`` steps per second."""
    indices = _check(scene, track_indices, num_steps, rate)
    state, last, has = _last_history_state(scene, indices)
    t = _horizons(scene, last, num_steps, rate)
    xy = state[:, None, State.XY] + state[:, None, State.VELOCITY] * t[..., None]
    xy[~has] = np.nan
    return xy[:, None]


def constant_turn_rate_velocity(
    scene: Scene,
    track_indices: np.ndarray | None = None,
    num_steps: int = WOMD_PREDICTION_STEPS,
    rate: float = WOMD_PREDICTION_RATE,
    yaw_rate_window: int = 5,
    max_yaw_rate: float = 1.0,
) -> np.ndarray:
    """CTRV prediction ``[N, 1, num_steps, 2]`` (see the module doc).

    The yaw rate is ``wrap(heading_now - heading_then) / (t_now - t_then)`` with "then" the
    earliest valid step among the ``yaw_rate_window`` steps before the last valid one (0 when
    there is none), clipped to ``[-max_yaw_rate, max_yaw_rate]`` rad/s so that a jittery heading
    of a slow object cannot send it round in circles.
    """
    if yaw_rate_window < 1 or not max_yaw_rate >= 0:
        raise ConfigError(f"yaw_rate_window must be >= 1 and max_yaw_rate >= 0, got {yaw_rate_window}, {max_yaw_rate}")
    indices = _check(scene, track_indices, num_steps, rate)
    state, last, has = _last_history_state(scene, indices)
    heading = scene.tracks.field("heading")[indices]
    valid = scene.tracks.valid[indices]
    # Earliest valid step in [last - window, last - 1] for every track.
    offsets = np.arange(yaw_rate_window, 0, -1)  # window, ..., 1 steps back
    steps = last[:, None] - offsets[None, :]
    usable = (steps >= 0) & valid[np.arange(indices.size)[:, None], np.clip(steps, 0, None)]
    has_then = usable.any(axis=1)
    then = np.where(has_then, steps[np.arange(indices.size), np.argmax(usable, axis=1)], last)
    dt = scene.timestamps[last] - scene.timestamps[then]
    with np.errstate(invalid="ignore", divide="ignore"):
        yaw_rate = np.where(
            has_then & (dt > 0),
            wrap_angle(heading[np.arange(indices.size), last] - heading[np.arange(indices.size), then]) / dt,
            0.0,
        )
    yaw_rate = np.clip(yaw_rate, -max_yaw_rate, max_yaw_rate)[:, None]

    t = _horizons(scene, last, num_steps, rate)
    vx, vy = state[:, State.VELOCITY].T
    speed = np.hypot(vx, vy)[:, None]
    direction = np.arctan2(vy, vx)[:, None]
    turned = direction + yaw_rate * t
    # Exact arc where the yaw rate is not negligible, the straight-line limit elsewhere.
    straight = np.abs(yaw_rate) < 1e-6
    safe_rate = np.where(straight, 1.0, yaw_rate)
    dx = np.where(straight, speed * np.cos(direction) * t, speed / safe_rate * (np.sin(turned) - np.sin(direction)))
    dy = np.where(straight, speed * np.sin(direction) * t, speed / safe_rate * (np.cos(direction) - np.cos(turned)))
    xy = state[:, None, State.XY] + np.stack([dx, dy], axis=-1)
    xy[~has] = np.nan
    return xy[:, None]
