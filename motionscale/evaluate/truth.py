"""The scene's ground truth seen from an example's current step: future positions at the action
rate for the displacement metrics, and the track window in the layout the WOMD metrics expect."""

from __future__ import annotations

import numpy as np

from motionscale.data.scene import Scene

WOMD_HISTORY_STEPS = 10
"""Track steps before the current one in the WOMD ground-truth layout (current step at index 10)."""
WOMD_FUTURE_STEPS = 80
"""Track steps after the current one (8 s at 10 Hz)."""


def future_truth(scene: Scene, current_index: int, tracks: np.ndarray, steps: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth of ``tracks`` (scene track indices, -1 for none) at the ``steps`` action steps
    after ``current_index``, ``stride`` scene steps apart: world ``xy [N, steps, 2]`` and ``valid
    [N, steps]`` (False past the end of the scene and for index -1)."""
    tracks = np.asarray(tracks, np.int64)
    at = current_index + stride * np.arange(1, steps + 1)
    inside = at < scene.num_steps
    rows = np.clip(tracks, 0, None)
    cols = np.minimum(at, scene.num_steps - 1)
    xy = scene.tracks.xy[rows[:, None], cols[None, :]]
    valid = scene.tracks.valid[rows[:, None], cols[None, :]] & inside[None, :] & (tracks >= 0)[:, None]
    return np.where(valid[..., None], xy, 0.0), valid


def womd_ground_truth(scene: Scene, current_index: int) -> dict[str, np.ndarray]:
    """The WOMD metrics' ground-truth arrays for ``scene`` seen from ``current_index``: the track
    window ``[current - 10, current + 80]`` (91 steps, current step at index 10; steps outside the
    scene are invalid), ``ground_truth_trajectory [A, 91, 7]`` (x, y, length, width, heading, vx,
    vy), ``ground_truth_is_valid [A, 91]``, ``object_type [A]``. No batch axis."""
    window = current_index + np.arange(-WOMD_HISTORY_STEPS, WOMD_FUTURE_STEPS + 1)
    inside = (window >= 0) & (window < scene.num_steps)
    cols = np.clip(window, 0, scene.num_steps - 1)
    state = scene.tracks.state[:, cols]
    columns = [state[..., i] for i in (0, 1, 3, 4, 6, 7, 8)]  # STATE_FIELDS: x y z l w h heading vx vy
    valid = scene.tracks.valid[:, cols] & inside[None, :]
    trajectory = np.where(valid[..., None], np.stack(columns, axis=-1), 0.0)
    return {
        "ground_truth_trajectory": trajectory.astype(np.float32),
        "ground_truth_is_valid": valid,
        "object_type": scene.tracks.object_type.astype(np.int64),
    }
