"""WOMD trajectory-type buckets (the classes mAP is averaged over), vectorised.

The rule is the one of the official ``ClassifyTrack`` (waymo-open-dataset 1.6.7,
``metrics/motion_metrics_utils.cc``; docs/metrics.md): a track is compared between its state at the
current step (the *start*) and its last valid future state (the *end*), with the displacement
``(dx, dy)`` expressed in the start heading frame (x forward, y left):

1. **stationary** if ``max(start_speed, end_speed) < 2 m/s`` and the displacement is ``< 3 m``;
2. else, if ``|wrap(end_heading - start_heading)| < pi/6``: **straight** if ``|dy| < 2.5 m``,
   otherwise **straight-right** (``dy < 0``) or **straight-left**;
3. else the sign of the lateral displacement alone decides the side, whatever the sign of the
   heading change: ``dy < 0`` is **right U-turn** if ``dx < 0`` and **right turn** otherwise;
   ``dy >= 0`` is **left U-turn** if ``dx < 0`` and **left turn** otherwise. So a track whose
   heading turns left by 2 rad while it ends 3.7 m to the right of (and just behind) its start
   is a right U-turn, not a left one.

The official metrics fold right U-turns into right turns for mAP, *after* a joint prediction's
objects have been ranked (right U-turn ranks highest); ``fold_right_u_turns`` does that fold.
As in the op, the speeds and the heading change are compared in float32 (the proto's type).
The lateral threshold is also confirmed by the golden outputs of the official op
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
(``right_u_turn`` only with ``fold_right_u_turns=False``: mAP has no such bucket)."""

STATIONARY, STRAIGHT, STRAIGHT_LEFT, STRAIGHT_RIGHT, LEFT_U_TURN, LEFT_TURN, RIGHT_U_TURN, RIGHT_TURN = range(8)
NUM_TRAJECTORY_TYPES = len(TRAJECTORY_TYPE_NAMES)

# The official classifier's constants (motion_metrics_utils.cc).
MAX_SPEED_FOR_STATIONARY = 2.0  # m/s
MAX_DISPLACEMENT_FOR_STATIONARY = 3.0  # m
MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT = 2.5  # m
MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN = 0.0  # m
MAX_ABS_HEADING_DIFF_FOR_STRAIGHT = np.pi / 6.0  # rad

# How the official metrics rank the types of a joint prediction's objects (the highest wins),
# indexed by code: stationary < straight < straight-right < straight-left < right < left
# < left U-turn < right U-turn.
TYPE_PRIORITY = np.array([0, 1, 3, 2, 6, 5, 7, 4], dtype=np.int8)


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
    fold_right_u_turns: bool = True,
) -> np.ndarray:
    """Classify trajectories into the WOMD buckets; returns int8 codes (see :data:`TRAJECTORY_TYPE_NAMES`).

    All arguments broadcast against each other over any leading shape ``S``:

    - ``start_xy``, ``end_xy``: ``[*S, 2]`` world-frame positions (m) at the start (the current
      step) and at the end (the last valid future step) of the trajectory;
    - ``start_heading``, ``end_heading``: ``[*S]`` headings (rad, any range: the difference is
      wrapped);
    - ``start_speed``, ``end_speed``: ``[*S]`` speed magnitudes (m/s, ``hypot(vx, vy)``).

    With ``fold_right_u_turns`` (the default) right U-turns come back as right turns, the buckets
    mAP uses. The result has shape ``S``. Inputs must be finite where the caller wants a
    meaningful code; validity masking is the caller's business (see :func:`classify_tracks`).
    """
    start_xy = np.asarray(start_xy, dtype=np.float64)
    end_xy = np.asarray(end_xy, dtype=np.float64)
    start_heading = np.asarray(start_heading, dtype=np.float32)
    delta = end_xy - start_xy
    cos, sin = np.cos(start_heading.astype(np.float64)), np.sin(start_heading.astype(np.float64))
    dx = cos * delta[..., 0] + sin * delta[..., 1]
    dy = -sin * delta[..., 0] + cos * delta[..., 1]
    displacement = np.hypot(delta[..., 0], delta[..., 1])
    heading_diff = _wrap_angle_float32(np.asarray(end_heading, dtype=np.float32) - start_heading)
    max_speed = np.maximum(np.asarray(start_speed, dtype=np.float32), np.asarray(end_speed, dtype=np.float32))

    stationary = (max_speed < np.float32(MAX_SPEED_FOR_STATIONARY)) & (displacement < MAX_DISPLACEMENT_FOR_STATIONARY)
    straightish = np.abs(heading_diff) < np.float32(MAX_ABS_HEADING_DIFF_FOR_STRAIGHT)
    u_turn = dx < MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN
    straight_code = np.where(
        np.abs(dy) < MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT,
        STRAIGHT,
        np.where(dy < 0, STRAIGHT_RIGHT, STRAIGHT_LEFT),
    )
    right_u_turn = RIGHT_TURN if fold_right_u_turns else RIGHT_U_TURN
    turn_code = np.where(dy < 0, np.where(u_turn, right_u_turn, RIGHT_TURN), np.where(u_turn, LEFT_U_TURN, LEFT_TURN))
    codes = np.where(stationary, STATIONARY, np.where(straightish, straight_code, turn_code))
    return codes.astype(np.int8)


def _wrap_angle_float32(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped into ``[-pi, pi)`` in float32 arithmetic, as the op's ``NormalizeAngle<float>``."""
    angle = np.asarray(angle, dtype=np.float32)
    low, span = np.float32(-np.pi), np.float32(2.0 * np.pi)
    return np.mod(angle - low, span) + low


def last_valid_index(valid: np.ndarray, start: int) -> np.ndarray:
    """Index of the last ``True`` of ``valid [..., T]`` at or after step ``start``; -1 where none."""
    valid = np.asarray(valid, dtype=bool)
    future = valid[..., start:]
    if future.shape[-1] == 0:
        return np.full(valid.shape[:-1], -1, dtype=np.int64)
    last = start + future.shape[-1] - 1 - np.argmax(future[..., ::-1], axis=-1)
    return np.where(future.any(axis=-1), last, -1)


def classify_tracks(
    xy: np.ndarray,
    heading: np.ndarray,
    velocity: np.ndarray,
    valid: np.ndarray,
    current_index: int,
    fold_right_u_turns: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Classify whole tracks as the official metrics do: current step vs the last valid step after it.

    ``xy [..., T, 2]``, ``heading [..., T]``, ``velocity [..., T, 2]``, ``valid [..., T]``.
    Returns ``(codes [...] int8, classifiable [...] bool)``; a track is classifiable when it is
    valid at ``current_index`` and at some later step (codes of the others are meaningless).
    ``fold_right_u_turns`` as in :func:`classify_trajectories`.
    """
    valid = np.asarray(valid, dtype=bool)
    xy = np.asarray(xy, dtype=np.float64)
    # Speeds are float32 in the op (hypot of the proto's float velocities).
    velocity = np.asarray(velocity, dtype=np.float32)
    heading = np.asarray(heading, dtype=np.float32)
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
        fold_right_u_turns,
    )
    classifiable = valid[..., current_index] & valid[..., current_index + 1:].any(axis=-1)
    return codes, classifiable
