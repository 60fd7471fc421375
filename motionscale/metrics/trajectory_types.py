"""WOMD trajectory-type buckets (the classes mAP is averaged over), vectorised.

The rule is the one of the official ``ClassifyTrack`` (waymo-open-dataset 1.6.x,
``motion_metrics_utils.cc``; SPEC §5): a track is compared between its state at the current step
(the *start*) and its last valid future state (the *end*), with the displacement expressed in the
start heading frame (x forward, y left):

1. **stationary** if ``max(start_speed, end_speed) < 2 m/s`` and the displacement is ``< 3 m``;
2. else, if ``|wrap(end_heading - start_heading)| < pi/6``: **straight** if ``|dy| < 2.5 m``,
   otherwise **straight-right** (``dy < 0``) or **straight-left**;
3. else, if the heading change is ``< -pi/6`` and ``dy < 0``: **right** (the official rule folds
   right U-turns into right turns, so code ``RIGHT_U_TURN`` never occurs);
4. else **left U-turn** if ``dx < 0``, otherwise **left**.

The lateral threshold is confirmed by the golden outputs of the official op
(tests/data/womd_metrics_golden: a vehicle with ``dy = -4.7 m`` must be straight-right for the
mAP to match). Codes are the official ``TrajectoryType`` enum values, so they index the official
per-bucket arrays directly; :data:`TRAJECTORY_TYPE_NAMES` names them.
"""

from __future__ import annotations

import numpy as np

TRAJECTORY_TYPE_NAMES: tuple[str, ...] = (
    "stationary",
    "straight",
    "straight_left",
    "straight_right",
    "left_u_turn",
    "left_turn",
    "right_u_turn",
    "right_turn",
)
"""Bucket names; ``TRAJECTORY_TYPE_NAMES[code]`` names the code :func:`classify_trajectories` returns
(``right_u_turn`` is kept for the official enum's numbering but never returned)."""

STATIONARY, STRAIGHT, STRAIGHT_LEFT, STRAIGHT_RIGHT, LEFT_U_TURN, LEFT_TURN, RIGHT_U_TURN, RIGHT_TURN = range(8)
NUM_TRAJECTORY_TYPES = len(TRAJECTORY_TYPE_NAMES)

# The official classifier's constants (motion_metrics_utils.cc).
MAX_SPEED_FOR_STATIONARY = 2.0  # m/s
MAX_DISPLACEMENT_FOR_STATIONARY = 3.0  # m
MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT = 2.5  # m
MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN = 0.0  # m
MAX_ABS_HEADING_DIFF_FOR_STRAIGHT = np.pi / 6.0  # rad


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped into ``[-pi, pi)``."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def classify_trajectories(
    start_xy: np.ndarray,
    start_heading: np.ndarray,
    start_speed: np.ndarray,
    end_xy: np.ndarray,
    end_heading: np.ndarray,
    end_speed: np.ndarray,
) -> np.ndarray:
    """Classify trajectories into the WOMD buckets; returns int8 codes (see :data:`TRAJECTORY_TYPE_NAMES`).

    All arguments broadcast against each other over any leading shape ``S``:

    - ``start_xy``, ``end_xy``: ``[*S, 2]`` world-frame positions (m) at the start (the current
      step) and at the end (the last valid future step) of the trajectory;
    - ``start_heading``, ``end_heading``: ``[*S]`` headings (rad, any range: the difference is
      wrapped);
    - ``start_speed``, ``end_speed``: ``[*S]`` speed magnitudes (m/s, ``hypot(vx, vy)``).

    The result has shape ``S``. Inputs must be finite where the caller wants a meaningful code;
    validity masking is the caller's business (see :func:`classify_tracks`).
    """
    start_xy = np.asarray(start_xy, dtype=np.float64)
    end_xy = np.asarray(end_xy, dtype=np.float64)
    start_heading = np.asarray(start_heading, dtype=np.float64)
    delta = end_xy - start_xy
    cos, sin = np.cos(start_heading), np.sin(start_heading)
    dx = cos * delta[..., 0] + sin * delta[..., 1]
    dy = -sin * delta[..., 0] + cos * delta[..., 1]
    displacement = np.hypot(delta[..., 0], delta[..., 1])
    heading_diff = wrap_angle(np.asarray(end_heading, dtype=np.float64) - start_heading)
    max_speed = np.maximum(np.asarray(start_speed, dtype=np.float64), np.asarray(end_speed, dtype=np.float64))

    stationary = (max_speed < MAX_SPEED_FOR_STATIONARY) & (displacement < MAX_DISPLACEMENT_FOR_STATIONARY)
    straightish = np.abs(heading_diff) < MAX_ABS_HEADING_DIFF_FOR_STRAIGHT
    rightish = (heading_diff < -MAX_ABS_HEADING_DIFF_FOR_STRAIGHT) & (dy < 0)
    u_turn = dx < MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN
    straight_code = np.where(
        np.abs(dy) < MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT,
        STRAIGHT,
        np.where(dy < 0, STRAIGHT_RIGHT, STRAIGHT_LEFT),
    )
    turn_code = np.where(rightish, RIGHT_TURN, np.where(u_turn, LEFT_U_TURN, LEFT_TURN))
    codes = np.where(stationary, STATIONARY, np.where(straightish, straight_code, turn_code))
    return codes.astype(np.int8)


def last_valid_index(valid: np.ndarray, start: int) -> np.ndarray:
    """Index of the last ``True`` of ``valid [..., T]`` at or after step ``start``; -1 where none."""
    valid = np.asarray(valid, dtype=bool)
    future = valid[..., start:]
    if future.shape[-1] == 0:
        return np.full(valid.shape[:-1], -1, dtype=np.int64)
    last = start + future.shape[-1] - 1 - np.argmax(future[..., ::-1], axis=-1)
    return np.where(future.any(axis=-1), last, -1)


def classify_tracks(
    xy: np.ndarray, heading: np.ndarray, velocity: np.ndarray, valid: np.ndarray, current_index: int
) -> tuple[np.ndarray, np.ndarray]:
    """Classify whole tracks as the official metrics do: current step vs the last valid step after it.

    ``xy [..., T, 2]``, ``heading [..., T]``, ``velocity [..., T, 2]``, ``valid [..., T]``.
    Returns ``(codes [...] int8, classifiable [...] bool)``; a track is classifiable when it is
    valid at ``current_index`` and at some later step (codes of the others are meaningless).
    """
    valid = np.asarray(valid, dtype=bool)
    xy = np.asarray(xy, dtype=np.float64)
    velocity = np.asarray(velocity, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    end = last_valid_index(valid, current_index + 1)
    end = np.where(end >= 0, end, current_index)[..., None]
    end_xy = np.take_along_axis(xy, end[..., None], axis=-2)[..., 0, :]
    end_heading = np.take_along_axis(heading, end, axis=-1)[..., 0]
    end_velocity = np.take_along_axis(velocity, end[..., None], axis=-2)[..., 0, :]
    start_velocity = velocity[..., current_index, :]
    codes = classify_trajectories(
        xy[..., current_index, :],
        heading[..., current_index],
        np.hypot(start_velocity[..., 0], start_velocity[..., 1]),
        end_xy,
        end_heading,
        np.hypot(end_velocity[..., 0], end_velocity[..., 1]),
    )
    classifiable = valid[..., current_index] & valid[..., current_index + 1:].any(axis=-1)
    return codes, classifiable
