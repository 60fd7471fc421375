"""From model tokens and example frames to world-frame trajectories.

Examples live in the AV frame at their current step (``frame_pose`` = the AV's world x, y, z,
heading); the tokenizer decodes each modeled agent's tokens from its own current pose in that
frame. :func:`decode_rollouts` chains both, so sampled rollouts come out as world positions at the
action rate (2 Hz), comparable with the scene's tracks and with the kinematic baselines.
"""

from __future__ import annotations

import numpy as np

from motionscale.tokens.tokenizer import VerletTokenizer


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
