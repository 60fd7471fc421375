"""The WOMD trajectory-type buckets."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from motionscale.metrics.trajectory_types import (
    MAX_ABS_HEADING_DIFF_FOR_STRAIGHT,
    MAX_DISPLACEMENT_FOR_STATIONARY,
    MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT,
    MAX_SPEED_FOR_STATIONARY,
    TRAJECTORY_TYPE_NAMES,
    classify_tracks,
    classify_trajectories,
    last_valid_index,
    wrap_angle,
)

# (end x, end y in the start frame, heading change, start speed, end speed) -> bucket.
CASES = [
    ((1.0, 0.5), 0.1, 1.0, 1.5, "stationary"),
    ((2.9, 0.0), 0.0, 1.9, 0.0, "stationary"),
    ((3.1, 0.0), 0.0, 1.9, 0.0, "straight"),  # moved 3.1 m: not stationary
    ((1.0, 0.0), 0.0, 2.5, 0.0, "straight"),  # too fast to be stationary
    ((40.0, 2.4), 0.3, 10.0, 10.0, "straight"),
    ((40.0, 2.6), 0.3, 10.0, 10.0, "straight_left"),
    ((40.0, -4.7), 0.4, 10.0, 10.0, "straight_right"),
    ((15.0, 15.0), 1.5, 8.0, 8.0, "left_turn"),
    ((0.5, 20.0), 2.0, 8.0, 8.0, "left_turn"),
    ((-3.0, 12.0), 3.1, 6.0, 6.0, "left_u_turn"),
    ((-3.0, 12.0), -3.1, 6.0, 6.0, "left_u_turn"),  # heading wraps to about +pi: still left
    ((15.0, -15.0), -1.5, 8.0, 8.0, "right_turn"),
    ((-3.0, -12.0), -2.9, 6.0, 6.0, "right_turn"),  # right U-turns are folded into right
    ((15.0, 3.0), -1.5, 8.0, 8.0, "left_turn"),  # turned right but ended left of the start line
    # Issue 19, the track that decided a 0.07 vehicle-mAP gap (object 8 of scenario 888 of the
    # shared generator's seed-7 batch of 2000): the heading turns left by 2.05 rad while the track
    # ends 3.67 m right of and 1 cm behind its start. The side comes from the lateral displacement
    # alone, so it is a right U-turn, folded into right turns.
    ((-0.01, -3.67), 2.05, 8.0, 8.0, "right_turn"),
    ((-0.01, 3.67), -2.05, 8.0, 8.0, "left_u_turn"),  # its mirror image
    ((20.0, -6.0), 0.9, 8.0, 8.0, "right_turn"),  # turned left, ended right: right
]


@pytest.mark.parametrize(("end", "heading_change", "v0", "v1", "expected"), CASES)
def test_hand_made_trajectories(end, heading_change, v0, v1, expected):
    code = classify_trajectories(np.zeros(2), 0.0, v0, np.array(end), heading_change, v1)
    assert TRAJECTORY_TYPE_NAMES[int(code)] == expected


def test_vectorised_over_any_shape_and_in_the_start_frame():
    ends = np.array([c[0] for c in CASES])
    dh = np.array([c[1] for c in CASES])
    v0, v1 = np.array([c[2] for c in CASES]), np.array([c[3] for c in CASES])
    heading, origin = 2.0, np.array([100.0, -50.0])
    rot = np.array([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])
    world_ends = origin + ends @ rot.T
    codes = classify_trajectories(
        np.broadcast_to(origin, ends.shape), np.full(len(CASES), heading), v0, world_ends, heading + dh, v1
    )
    assert codes.dtype == np.int8 and codes.shape == (len(CASES),)
    assert [TRAJECTORY_TYPE_NAMES[c] for c in codes] == [c[4] for c in CASES]
    grid = classify_trajectories(np.zeros((2, 3, 2)), 0.0, 5.0, np.ones((2, 3, 2)) * [30.0, 0.0], 0.0, 5.0)
    assert grid.shape == (2, 3) and np.all(grid == TRAJECTORY_TYPE_NAMES.index("straight"))


def test_classify_tracks_uses_the_last_valid_future_step():
    steps = 91
    t = (np.arange(steps) - 10) * 0.1
    xy = np.stack([10.0 * t, np.where(t > 5, 3.0 * (t - 5), 0.0)], axis=-1)  # drifts left after 5 s
    heading = np.zeros(steps)
    velocity = np.tile([10.0, 0.0], (steps, 1))
    valid = np.ones(steps, bool)
    codes, ok = classify_tracks(xy, heading, velocity, valid, 10)
    assert ok and TRAJECTORY_TYPE_NAMES[codes] == "straight_left"
    valid[60:] = False  # the drift is never observed
    codes, ok = classify_tracks(xy, heading, velocity, valid, 10)
    assert ok and TRAJECTORY_TYPE_NAMES[codes] == "straight"
    valid[10] = False
    assert not classify_tracks(xy, heading, velocity, valid, 10)[1]


def test_last_valid_index():
    valid = np.array([[1, 1, 0, 1, 0], [1, 0, 0, 0, 0]], bool)
    np.testing.assert_array_equal(last_valid_index(valid, 1), [3, -1])
    np.testing.assert_array_equal(last_valid_index(valid, 5), [-1, -1])


def test_a_track_without_future_is_not_classifiable():
    xy, heading = np.zeros((2, 11, 2)), np.zeros((2, 11))
    codes, ok = classify_tracks(xy, heading, np.zeros((2, 11, 2)), np.ones((2, 11), bool), 10)
    assert codes.shape == (2,) and not ok.any()


def _far_from_thresholds(dx, dy, dh, v0, v1, margin=1e-3):
    return (
        abs(abs(wrap_angle(dh)) - MAX_ABS_HEADING_DIFF_FOR_STRAIGHT) > margin
        and abs(abs(dy) - MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT) > margin
        and abs(dx) > margin and abs(dy) > margin
        and abs(np.hypot(dx, dy) - MAX_DISPLACEMENT_FOR_STATIONARY) > margin
        and abs(max(v0, v1) - MAX_SPEED_FOR_STATIONARY) > margin
    )


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-60, 60), st.floats(-60, 60), st.floats(-6, 6), st.floats(0, 20), st.floats(0, 20),
    st.floats(-np.pi, np.pi), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3),
)
def test_invariant_to_the_world_frame(dx, dy, dh, v0, v1, rotation, ox, oy):
    assume(_far_from_thresholds(dx, dy, dh, v0, v1))
    local = classify_trajectories(np.zeros(2), 0.0, v0, np.array([dx, dy]), dh, v1)
    c, s = np.cos(rotation), np.sin(rotation)
    end = np.array([ox + c * dx - s * dy, oy + s * dx + c * dy])
    world = classify_trajectories(np.array([ox, oy]), rotation, v0, end, rotation + dh + 2 * np.pi, v1)
    assert local == world
    # Mirroring left and right swaps the left and right buckets exactly (U-turns unfolded): after
    # the straight test only the sign of the lateral offset decides the side.
    local = classify_trajectories(np.zeros(2), 0.0, v0, np.array([dx, dy]), dh, v1, fold_right_u_turns=False)
    mirrored = classify_trajectories(np.zeros(2), 0.0, v0, np.array([dx, -dy]), -dh, v1, fold_right_u_turns=False)
    pairs = [("straight_left", "straight_right"), ("left_turn", "right_turn"), ("left_u_turn", "right_u_turn")]
    swap = {a: b for pair in pairs for a, b in (pair, pair[::-1])}
    name = TRAJECTORY_TYPE_NAMES[int(local)]
    assert TRAJECTORY_TYPE_NAMES[int(mirrored)] == swap.get(name, name)


def test_right_u_turns_are_kept_apart_on_request():
    """The op ranks a joint prediction's objects with right U-turn highest and only then folds it
    into right turns, so the unfolded code is needed too."""
    args = (np.zeros(2), 0.0, 8.0, np.array([-0.01, -3.67]), 2.05, 8.0)
    assert TRAJECTORY_TYPE_NAMES[int(classify_trajectories(*args, fold_right_u_turns=False))] == "right_u_turn"
    assert TRAJECTORY_TYPE_NAMES[int(classify_trajectories(*args))] == "right_turn"
