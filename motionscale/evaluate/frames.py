"""From model tokens and example frames to world-frame trajectories, and the scene's ground truth
in the layout the WOMD metrics expect.

Examples live in the AV frame at their current step (``frame_pose`` = the AV's world x, y, z,
heading); the tokenizer decodes each modeled agent's tokens from its own current pose in that
frame. :func:`decode_rollouts` chains both, so sampled rollouts come out as world positions at the
action rate (2 Hz), comparable with the scene's tracks and with the kinematic baselines.
"""

from __future__ import annotations

import numpy as np

from motionscale.data.scene import Scene
from motionscale.tokens.tokenizer import VerletTokenizer

WOMD_HISTORY_STEPS = 10
"""Track steps before the current one in the WOMD ground-truth layout (current step at index 10)."""
WOMD_FUTURE_STEPS = 80
"""Track steps after the current one (8 s at 10 Hz)."""


def frame_to_world(xy: np.ndarray, frame_pose: np.ndarray) -> np.ndarray:
    """Positions ``xy [B, ..., 2]`` in example frames -> world, with ``frame_pose [B, 4]``
    (x, y, z, heading of each example's frame origin). float64."""
    xy = np.asarray(xy, np.float64)
    pose = np.asarray(frame_pose, np.float64)
    shape = (pose.shape[0],) + (1,) * (xy.ndim - 2)
    cos, sin = np.cos(pose[:, 3]).reshape(shape), np.sin(pose[:, 3]).reshape(shape)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([cos * x - sin * y + pose[:, 0].reshape(shape), sin * x + cos * y + pose[:, 1].reshape(shape)], -1)


def decode_rollouts(tokens, arrays: dict, tokenizer: VerletTokenizer) -> np.ndarray:
    """World positions ``[B, R, M, T, 2]`` (float64) of rollout tokens ``[B, R, M, T]``.

    ``tokens`` is a numpy array or a torch tensor (decoded on its device); ``arrays`` holds the
    batch's ``modeled/current_xy [B, M, 2]``, ``modeled/current_heading [B, M]``,
    ``modeled/initial_index [B, M, 2]`` and ``frame_pose [B, 4]`` as numpy arrays.
    """
    current_xy = np.asarray(arrays["modeled/current_xy"], np.float64)[:, None]
    heading = np.asarray(arrays["modeled/current_heading"], np.float64)[:, None]
    initial = np.asarray(arrays["modeled/initial_index"], np.int64)[:, None]
    if isinstance(tokens, np.ndarray):
        local = tokenizer.decode(tokens, current_xy, heading, initial)
    else:
        import torch

        device = tokens.device
        local = tokenizer.decode_torch(
            tokens, torch.from_numpy(current_xy).to(device), torch.from_numpy(heading).to(device),
            torch.from_numpy(initial).to(device),
        ).cpu().numpy()
    return frame_to_world(local, arrays["frame_pose"])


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
