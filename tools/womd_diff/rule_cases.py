"""Golden cases pinning the official op's rules one by one (dev only).

    .venv/bin/python tools/womd_diff/rule_cases.py tests/data/womd_metrics_rules \\
        [--op-python /work/womd_venv/bin/python]

Each case is a one-scenario batch built by hand so that exactly one rule of the op
(waymo-open-dataset 1.6.7, ``metrics/motion_metrics.cc`` and ``motion_metrics_utils.cc``)
decides one output: mostly the overlap rate (``ComputeOverlapRate`` / ``PredictionToPolygon``:
whether the vehicle's top trajectory overlaps an obstacle, and at which step), plus the joint
minADE, the mAP bucket of a joint prediction, an index to an object without valid states and the
speed scale of an invalid current state. The script writes the cases as npz files, runs the
official op on them (``run_op.py`` in the op's venv), checks that the op's vehicle values of the
case's output (3, 5, 8 s) equal the values worked out by hand (``by_hand``, reasoning in
``rule``), and writes both into ``DIR/expected.json``; ``tests/test_metrics_womd_rules.py`` then
checks ours against them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

STEPS, CURRENT = 91, 10
FUTURE_INDEX = np.arange(CURRENT + 5, STEPS, 5)  # track steps of the 16 prediction steps
RUN_OP = Path(__file__).resolve().parent / "run_op.py"


def static_track(x: float, y: float, heading: float = 0.0, length: float = 4.0, width: float = 2.0) -> np.ndarray:
    """A [91, 7] track standing still at (x, y)."""
    track = np.zeros((STEPS, 7), np.float32)
    track[:] = [x, y, length, width, heading, 0.0, 0.0]
    return track


def moving_track(start, velocity, length: float = 4.0, width: float = 2.0) -> np.ndarray:
    """A [91, 7] track moving at constant ``velocity`` (m/s), at ``start`` at the current step."""
    t = (np.arange(STEPS) - CURRENT) * 0.1
    track = np.zeros((STEPS, 7), np.float32)
    track[:, 0] = start[0] + velocity[0] * t
    track[:, 1] = start[1] + velocity[1] * t
    track[:, 2:4] = length, width
    track[:, 4] = np.arctan2(velocity[1], velocity[0])
    track[:, 5:7] = velocity
    return track


def line(start, step, count: int = 16) -> np.ndarray:
    """``count`` points from ``start`` in steps of ``step`` (m per prediction step): ``[count, 2]``."""
    return np.asarray(start, np.float32) + np.arange(count)[:, None] * np.asarray(step, np.float32)


def scene(tracks, trajectories, scores=None, valid=None, joint=(0,), types=None, mask=None) -> dict[str, np.ndarray]:
    """One scenario in the op's layout: ``trajectories [K, N, 16, 2]`` of objects ``joint [N]``
    (or ``[M, K, N, 16, 2]`` of ``joint [M, N]`` with ``scores [M, K]``; ``mask`` as ``joint``)."""
    gt = np.stack(tracks)[None].astype(np.float32)
    num_a = gt.shape[1]
    trajectories = np.asarray(trajectories, np.float32)
    if trajectories.ndim == 2:
        trajectories = trajectories[None, None]
    if trajectories.ndim == 4:
        trajectories = trajectories[None]
    num_m, num_k, num_n = trajectories.shape[:3]
    scores = np.ones((num_m, num_k)) if scores is None else np.asarray(scores).reshape(num_m, num_k)
    return {
        "prediction_trajectory": trajectories[None],
        "prediction_score": scores.astype(np.float32)[None],
        "ground_truth_trajectory": gt,
        "ground_truth_is_valid": np.ones((1, num_a, STEPS), bool) if valid is None else np.asarray(valid)[None],
        "prediction_ground_truth_indices": np.asarray(joint, np.int64).reshape(1, num_m, num_n),
        "prediction_ground_truth_indices_mask": (
            np.ones((1, num_m, num_n), bool) if mask is None else np.asarray(mask, bool).reshape(1, num_m, num_n)
        ),
        "object_type": np.ones((1, num_a), np.int64) if types is None else np.asarray(types, np.int64)[None],
        "object_id": np.arange(num_a, dtype=np.int64)[None] + 100,
        "scenario_id": np.array(["overlap_case"]),
    }


def _all_valid(count: int) -> np.ndarray:
    return np.ones((count, STEPS), bool)


def turning_track(start, heading: float, speed: float, yaw_rate: float) -> np.ndarray:
    """A [91, 7] vehicle track at constant speed and yaw rate, at ``start`` at the current step."""
    t = (np.arange(STEPS) - CURRENT) * 0.1
    h = heading + yaw_rate * t
    x = start[0] + speed / yaw_rate * (np.sin(h) - np.sin(heading))
    y = start[1] + speed / yaw_rate * (np.cos(heading) - np.cos(h))
    return np.stack([x, y, np.full(STEPS, 4.0), np.full(STEPS, 2.0), h, speed * np.cos(h), speed * np.sin(h)],
                    axis=-1).astype(np.float32)


def future(track: np.ndarray) -> np.ndarray:
    """The 16 predicted-step positions of a track's ground truth, ``[16, 2]``."""
    return track[FUTURE_INDEX, :2].astype(np.float32)


def other_cases() -> dict[str, tuple[dict[str, np.ndarray], str, list[float], str]]:
    """name -> (arrays, output, its vehicle values at 3/5/8 s worked out by hand, the rule and why)."""
    out = {}
    first, second = moving_track((0.0, 0.0), (10.0, 0.0)), moving_track((0.0, 50.0), (10.0, 0.0))
    late_valid = _all_valid(2)
    late_valid[1, : FUTURE_INDEX[6] + 1] = False  # object 1 first valid at prediction step 7
    pair = np.stack([future(first) + [0.0, 1.0], future(second) + [0.0, 3.0]])[None]  # [K=1, N=2, 16, 2]
    out["joint_min_ade_needs_every_object"] = (
        scene([first, second], pair, joint=(0, 1), valid=late_valid),
        "min_ade",
        [0.0, 2.0, 2.0],
        "A joint minADE needs every object to have a valid step up to s: at 3 s (steps 0-5) object 1 "
        "has none, so the joint prediction is left out and the empty breakdown reports 0; at 5 s and "
        "8 s it is the mean of object 0's 1 m and object 1's 3 m errors, 2 m.",
    )
    ghost_valid = _all_valid(2)
    ghost_valid[1] = False  # object 1 is never valid: the op has no track for it
    out["object_without_valid_states_is_the_first_track"] = (
        scene([first, static_track(30.0, 30.0)], future(first) + [0.0, 1.0], joint=(1,), valid=ghost_valid),
        "min_ade",
        [1.0, 1.0, 1.0],
        "The op only makes tracks of objects valid at some step, and an index to any other object maps "
        "to track 0 (a default map entry): the prediction for the never-valid object 1 is measured "
        "against object 0, 1 m off its ground truth at every step.",
    )
    stale = moving_track((0.0, 0.0), (10.0, 0.0))
    stale_valid = _all_valid(1)
    stale_valid[0, CURRENT] = False
    stale[CURRENT] = -1.0  # the current state as a tf.Example scene stores an invalid one
    off = future(stale)
    off[5, 1] += 0.5004
    out["speed_scale_of_an_invalid_current_state"] = (
        scene([stale], off, valid=stale_valid),
        "miss_rate",
        [0.0, 0.0, 0.0],
        "The speed scale comes from the current state as stored, valid or not: velocity (-1, -1), "
        "1.414 m/s, just above the 1.4 m/s bound, scales the 1 m lateral threshold at 3 s by "
        "0.50074: a 0.5004 m lateral error is not a miss (with the 0.5 of a 0 m/s state it would be).",
    )
    straight_a, left_a = moving_track((0.0, 0.0), (10.0, 0.0)), turning_track((0.0, 100.0), 0.0, 8.0, 0.3)
    straight_b, left_c = moving_track((0.0, 200.0), (10.0, 0.0)), turning_track((0.0, 300.0), 0.0, 8.0, 0.3)
    tracks = [straight_a, left_a, straight_b, left_c]
    hit_a = np.stack([future(straight_a), future(left_a)])
    miss_b = np.stack([future(straight_b) + [0.0, 10.0], future(straight_b)])
    hit_c = np.stack([future(left_c), future(left_c)])
    groups = np.stack([hit_a, miss_b, hit_c])[:, None]  # [M=3, K=1, N=2, 16, 2]
    out["joint_map_bucket_is_the_highest_ranked_type"] = (
        scene(tracks, groups, scores=[[0.9], [0.8], [0.7]], joint=[[0, 1], [2, 0], [3, 0]],
              mask=[[True, True], [True, False], [True, False]]),
        "mean_average_precision",
        [0.5, 0.5, 0.5],
        "Joint prediction A (a straight and a left-turning vehicle, score 0.9) hits, B (straight, 0.8) "
        "misses, C (left turn, 0.7) hits. A's bucket is the higher-ranked type of its objects, left "
        "turn: left-turn AP 1 (A, C), straight AP 0 (B), mAP 0.5. With A in the straight bucket (its "
        "first object's) it would be straight AP 0.5, left AP 1, mAP 0.75.",
    )
    return out


def cases() -> dict[str, tuple[dict[str, np.ndarray], str, list[float], str]]:
    """Every golden case: the overlap-rate ones of :func:`overlap_cases` and :func:`other_cases`."""
    return {**{name: (arrays, "overlap_rate", by_hand, rule) for name, (arrays, by_hand, rule)
               in overlap_cases().items()}, **other_cases()}


def overlap_cases() -> dict[str, tuple[dict[str, np.ndarray], list[float], str]]:
    """name -> (arrays, expected vehicle overlap rate at 3/5/8 s worked out by hand, the rule and why).

    Boxes are length x width with the length along the heading; the obstacles are axis-aligned.
    """
    out = {}
    north = np.pi / 2
    still = line((0.0, 0.0), (0.0, 0.0))
    creep_north = line((0.0, 0.0), (0.0, 1e-3))  # heading +y, position (almost) fixed

    out["heading_of_a_standing_prediction_is_world_x"] = (
        scene([static_track(0.0, 0.0, heading=north), static_track(2.0, 0.0, 0.0, 0.6, 0.6)], still),
        [1.0, 1.0, 1.0],
        "A prediction that does not move has zero-length segments, whose angle is atan2(0, 0) = 0, "
        "so its 4 x 2 box lies along world x (x in [-2, 2]) and overlaps the obstacle spanning x in "
        "[1.7, 2.3]. Along the object's own heading (+y) it would span x in [-1, 1] and miss.",
    )
    jump = np.concatenate([[[0.0, 20.0]], line((10.0, 20.0), (10.0, 0.0), 15)])
    out["first_step_heading_from_the_first_two_predicted_points"] = (
        scene([moving_track((0.0, 0.0), (10.0, 0.0)), static_track(1.8, 20.0, 0.0, 0.6, 0.6)], jump),
        [1.0, 1.0, 1.0],
        "Step 0's heading is the direction from predicted point 0 (0, 20) to point 1 (10, 20): east, "
        "so the box spans x in [-2, 2] and overlaps the obstacle from x = 1.5. The direction from the "
        "current position (0, 0) to point 0 (north) would give x in [-1, 1]: no overlap.",
    )
    corner = np.concatenate([line((-40.0, 0.0), (10.0, 0.0), 5), line((0.0, 10.0), (0.0, 10.0), 11)])
    out["interior_heading_is_the_mean_of_both_segments"] = (
        scene([moving_track((-45.0, 0.0), (10.0, 0.0)), static_track(1.25, 1.25, 0.0, 0.2, 0.2)], corner),
        [1.0, 1.0, 1.0],
        "At step 4, the corner (0, 0) of an east-then-north L, the heading is the mean of the incoming "
        "(0) and outgoing (90 deg) segment angles, 45 deg: that box reaches 2 m along the diagonal and "
        "covers the obstacle's near corner (1.15, 1.15) at 1.63 m. A box along either segment alone "
        "ends at y = 1 or x = 1, short of 1.15. (1.6.7 takes the circular mean atan2(sin a + sin b, "
        "cos a + cos b), earlier versions (a + b) / 2: they differ by pi at most, which a box does not see.)",
    )
    long_future = static_track(0.0, 0.0, heading=north)
    long_future[CURRENT + 1:, 2] = 10.0
    out["box_takes_the_length_and_width_of_the_step_state"] = (
        scene([long_future, static_track(0.0, 4.5, 0.0, 0.6, 0.6)], creep_north),
        [1.0, 1.0, 1.0],
        "The predicted box takes the object's ground-truth length and width at the prediction step's "
        "own track step (10 m long there), not at the current step (4 m): heading +y, the 10 m box "
        "reaches y = 5 and overlaps the obstacle from y = 4.2; a 4 m box would end at y = 2.",
    )
    future_invalid = _all_valid(2)
    future_invalid[0, CURRENT + 1:] = False
    minus1 = static_track(0.0, 0.0, heading=north)
    minus1[CURRENT + 1:] = -1.0
    out["invalid_step_stored_as_minus1_is_a_1m_box"] = (
        scene([minus1, static_track(0.0, 0.7, 0.0, 0.6, 0.6)], creep_north, valid=future_invalid),
        [1.0, 1.0, 1.0],
        "Every prediction step is tested, also where the object's own ground truth is invalid; the box "
        "then takes the stored length and width, -1 and -1 in a tf.Example scene, which the op's corner "
        "construction turns into a 1 m x 1 m box: it reaches y = 0.5 and overlaps the obstacle from y = 0.4.",
    )
    zero = minus1.copy()
    zero[CURRENT + 1:] = 0.0
    out["invalid_step_stored_as_zero_has_no_box"] = (
        scene([zero, static_track(0.0, 0.7, 0.0, 0.6, 0.6)], creep_north, valid=future_invalid),
        [0.0, 0.0, 0.0],
        "The same scene with zeros stored at the invalid steps: a 0 x 0 box has no area and overlaps nothing.",
    )
    negative_length = static_track(0.0, 0.0)
    negative_length[CURRENT + 1:, 2] = -1.0
    out["negative_length_positive_width"] = (
        scene([negative_length, static_track(0.0, 1.2, 0.0, 0.6, 0.6)], still, valid=future_invalid),
        [float("nan")] * 3,
        "Length -1 with width 2 (no dataset stores this): the op's box corners then run clockwise; "
        "recorded as the op computes it, not worked out by hand.",
    )
    out["touching_boxes_do_not_overlap"] = (
        scene([static_track(0.0, 0.0), static_track(3.0, 0.0, 0.0, 2.0, 2.0)], still),
        [0.0, 0.0, 0.0],
        "The box along x spans x in [-2, 2], the obstacle [2, 4]: they share the edge x = 2. The op "
        "requires a positive intersection area, so boxes that only touch do not overlap.",
    )
    out["a_positive_area_overlaps"] = (
        scene([static_track(0.0, 0.0), static_track(2.99, 0.0, 0.0, 2.0, 2.0)], still),
        [1.0, 1.0, 1.0],
        "The same obstacle 1 cm closer: an intersection of 1 cm x 2 m, a positive area.",
    )
    late = _all_valid(2)
    late[1, : FUTURE_INDEX[7]] = False
    out["obstacle_invalid_at_the_current_step_is_ignored"] = (
        scene([static_track(0.0, 0.0), static_track(0.0, 0.0)], still, valid=late),
        [0.0, 0.0, 0.0],
        "Only objects valid at the current step are obstacles: the one under the prediction from "
        "prediction step 7 on was not valid at track step 10.",
    )
    gap = _all_valid(2)
    gap[1, FUTURE_INDEX[:7]] = False
    out["obstacle_tested_only_at_its_valid_steps"] = (
        scene([static_track(0.0, 0.0), static_track(0.0, 0.0)], still, valid=gap),
        [0.0, 1.0, 1.0],
        "An obstacle valid at the current step is tested at the prediction steps where it is valid, "
        "here from step 7 (4 s) on: an overlap for the 5 s and 8 s breakdowns, not for 3 s (steps 0-5).",
    )
    apart = np.stack([line((50.0, 0.0), (0.0, 0.0)), line((51.0, 0.0), (0.0, 0.0))])[None]  # [K=1, N=2, 16, 2]
    out["joint_predictions_are_not_tested_against_each_other"] = (
        scene([static_track(0.0, 0.0), static_track(6.0, 0.0)], apart, joint=(0, 1)),
        [0.0, 0.0, 0.0],
        "In a joint prediction each object's predicted box is tested against the other objects' "
        "ground-truth boxes only: the two predicted boxes (x = 50 and 51) overlap each other, but "
        "neither overlaps the other object's ground truth (x = 6 and x = 0).",
    )
    clash = np.stack([line((0.0, 0.0), (0.0, 0.0)), line((3.0, 0.0), (0.0, 0.0))])[None]
    out["joint_object_predicted_onto_the_others_ground_truth"] = (
        scene([static_track(0.0, 0.0), static_track(20.0, 0.0)], clash, joint=(0, 1)),
        [1.0, 1.0, 1.0],
        "Object 1 predicted at x = 3 (box x in [1, 5]) overlaps object 0's ground-truth box (x in [-2, 2]).",
    )
    two = np.stack([line((0.0, 30.0), (0.0, 0.0)), still])[:, None]  # [K=2, N=1, 16, 2]
    out["top_trajectory_by_normalised_score_negative_sum"] = (
        scene([static_track(0.0, 0.0), static_track(0.0, 0.0)], two, scores=[-0.1, -2.0]),
        [1.0, 1.0, 1.0],
        "The scores are divided by their sum before the maximum is taken; log-probability scores "
        "(-0.1, -2.0) have a negative sum, so the normalised maximum is trajectory 1, the less likely "
        "one, which stands on the obstacle.",
    )
    out["top_trajectory_by_normalised_score_positive_sum"] = (
        scene([static_track(0.0, 0.0), static_track(0.0, 0.0)], two, scores=[2.0, 0.1]),
        [0.0, 0.0, 0.0],
        "With positive scores (2.0, 0.1) the top trajectory is the highest-scoring one, 30 m away.",
    )
    return out


def main() -> None:
    """Write the cases, run the op, check its outputs against the hand-worked values, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--op-python", default="/work/womd_venv/bin/python")
    args = parser.parse_args()
    args.folder.mkdir(parents=True, exist_ok=True)
    built = cases()
    for name, (arrays, _, _, _) in built.items():
        np.savez_compressed(args.folder / f"{name}.npz", **arrays)
    subprocess.run([args.op_python, str(RUN_OP), str(args.folder)], check=True)
    expected, disagree = {}, []
    for name, (_, output, by_hand, rule) in built.items():
        outputs = json.loads((args.folder / f"{name}.json").read_text())
        op = outputs[output][:3]
        if not np.all(np.isnan(by_hand)) and not np.allclose(op, by_hand, atol=1e-6):
            disagree.append(f"{name}: op {op}, by hand {by_hand}")
        expected[f"{name}.npz"] = {"rule": rule, "output": output, "by_hand": by_hand, **outputs}
        (args.folder / f"{name}.json").unlink()
    (args.folder / "expected.json").write_text(json.dumps({"op": "waymo-open-dataset-tf-2-12-0 1.6.7", "cases": expected},
                                                          indent=1))
    print("\n".join(disagree) or "the op agrees with every hand-worked value")
    sys.exit(1 if disagree else 0)


if __name__ == "__main__":
    main()
