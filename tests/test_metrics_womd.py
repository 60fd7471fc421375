"""The WOMD motion metrics: the official op's golden outputs, hand-computed cases, batching."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.errors import ConfigError, SchemaError
from motionscale.metrics import MotionMetricsAccumulator, MotionMetricsConfig, StepConfig, womd_motion_metrics
from motionscale.metrics.womd import average_precision, prediction_headings, speed_scale, top_trajectory_index

GOLDEN = "womd_metrics_golden"
INPUT_KEYS = (
    "prediction_trajectory", "prediction_score", "ground_truth_trajectory", "ground_truth_is_valid",
    "prediction_ground_truth_indices", "prediction_ground_truth_indices_mask", "object_type",
)
OFFICIAL_METRICS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision")


def _golden_results(data_dir):
    return json.loads((data_dir / GOLDEN / "golden_metrics.json").read_text())["results"]


def _inputs(data_dir, name):
    with np.load(data_dir / GOLDEN / name) as npz:
        return {key: npz[key] for key in INPUT_KEYS}


GOLDEN_FILES = [
    "scenario_637f20cafde22ff8__A_const_velocity.npz",
    "scenario_637f20cafde22ff8__B_gt_plus_noise_in_mode2.npz",
    "scenario_ee519cf571686d19__A_const_velocity.npz",
    "scenario_ee519cf571686d19__B_gt_plus_noise_in_mode2.npz",
    "scenario_ee519cf571686d19__C_joint_objects_of_interest.npz",
    "tfexample_a3bb37c25ce56418__A_const_velocity.npz",
    "tfexample_a3bb37c25ce56418__B_gt_plus_noise_in_mode2.npz",
    "tfexample_a3bb37c25ce56418__C_joint_objects_of_interest.npz",
]


def test_golden_file_list_is_complete(data_dir):
    assert sorted(r["file"] for r in _golden_results(data_dir)) == sorted(GOLDEN_FILES)


@pytest.mark.parametrize("name", GOLDEN_FILES)
def test_matches_the_official_op(data_dir, name):
    expected = next(r for r in _golden_results(data_dir) if r["file"] == name)
    result = womd_motion_metrics(**_inputs(data_dir, name))
    assert result["breakdown_names"] == expected["breakdown_names"]
    for metric in OFFICIAL_METRICS:
        np.testing.assert_allclose(result[metric], expected[metric], atol=1e-4, err_msg=metric)
    assert len(result["soft_mean_average_precision"]) == 9


def test_golden_cases_include_the_quirks(data_dir):
    """The fixtures exercise absent types (-1) and a type whose ground truth is invalid at the
    last measurement step (minADE reported, the others 0)."""
    tf_a = womd_motion_metrics(**_inputs(data_dir, "tfexample_a3bb37c25ce56418__A_const_velocity.npz"))
    assert tf_a["min_ade"][3:6] == [-1.0] * 3  # no pedestrian predicted
    assert tf_a["min_ade"][8] > 0 and tf_a["min_fde"][8] == 0.0 and tf_a["mean_average_precision"][8] == 0.0


# --- hand-made scenes -------------------------------------------------------------------------

STEPS = 91


def _track(start, heading, speed, length=4.0, width=2.0, yaw_rate=0.0):
    """A [91, 7] ground-truth track at 10 Hz, current step 10 at ``start``."""
    t = (np.arange(STEPS) - 10) * 0.1
    h = heading + yaw_rate * t
    if yaw_rate == 0.0:
        x = start[0] + speed * np.cos(heading) * t
        y = start[1] + speed * np.sin(heading) * t
    else:
        x = start[0] + speed / yaw_rate * (np.sin(h) - np.sin(heading))
        y = start[1] + speed / yaw_rate * (np.cos(heading) - np.cos(h))
    return np.stack([x, y, np.full(STEPS, length), np.full(STEPS, width), h,
                     speed * np.cos(h), speed * np.sin(h)], axis=-1)


def _arrays(tracks, predictions, scores, types=None, valid=None, joint=None):
    """Op arrays for one scenario: ``predictions [M, K, N, 16, 2]`` of objects ``joint [M, N]``
    (default: object m for prediction m)."""
    gt = np.stack(tracks)[None]
    num_a = gt.shape[1]
    predictions = np.asarray(predictions, np.float64)
    num_m, _, num_n = predictions.shape[:3]
    joint = np.arange(num_m)[:, None] if joint is None else np.asarray(joint)
    return {
        "prediction_trajectory": predictions[None],
        "prediction_score": np.asarray(scores, np.float64)[None],
        "ground_truth_trajectory": gt,
        "ground_truth_is_valid": np.ones((1, num_a, STEPS), bool) if valid is None else np.asarray(valid)[None],
        "prediction_ground_truth_indices": joint[None],
        "prediction_ground_truth_indices_mask": np.ones((1, num_m, num_n), bool),
        "object_type": np.ones((1, num_a), np.int64) if types is None else np.asarray(types)[None],
    }


def _future(track):
    """The 2 Hz future positions [16, 2] of a [91, 7] track."""
    return track[15::5, :2].copy()


def test_speed_scale_is_the_clamped_ramp():
    config = MotionMetricsConfig()
    np.testing.assert_allclose(speed_scale([0.0, 1.4, 6.2, 11.0, 30.0], config), [0.5, 0.5, 0.75, 1.0, 1.0])


@pytest.mark.parametrize(
    ("lateral", "longitudinal", "missed"),
    [(0.7, 0.0, False), (0.8, 0.0, True), (0.0, 1.4, False), (0.0, 1.6, True), (-0.8, 0.0, True), (0.0, -1.4, False)],
)
def test_miss_thresholds_are_speed_scaled_and_rotated_into_the_heading(lateral, longitudinal, missed):
    """At 6.2 m/s the scale is 0.75: the 3 s thresholds become 0.75 m lateral, 1.5 m longitudinal."""
    heading = np.deg2rad(30.0)
    track = _track((5.0, -3.0), heading, 6.2)
    pred = _future(track)
    forward, left = np.array([np.cos(heading), np.sin(heading)]), np.array([-np.sin(heading), np.cos(heading)])
    pred[5] += longitudinal * forward + lateral * left
    result = womd_motion_metrics(**_arrays([track], pred[None, None, None], [[1.0]]))
    assert result["miss_rate"][0] == float(missed)
    assert result["min_fde"][0] == pytest.approx(np.hypot(lateral, longitudinal))


def test_joint_prediction_misses_when_any_agent_misses():
    first, second = _track((0, 0), 0.0, 12.0), _track((0, 20), 0.0, 12.0)
    good = np.stack([_future(first), _future(second)])  # [N, 16, 2]
    bad = good.copy()
    bad[1, 5, 1] += 1.5  # lateral 1.5 m > 1.0 m on the second agent only
    arrays = _arrays([first, second], np.stack([bad, good])[None], [[0.9, 0.1]], joint=[[0, 1]])
    assert womd_motion_metrics(**arrays)["miss_rate"][0] == 0.0  # the second trajectory hits
    arrays = _arrays([first, second], np.stack([bad, bad])[None], [[0.9, 0.1]], joint=[[0, 1]])
    assert womd_motion_metrics(**arrays)["miss_rate"][0] == 1.0


def test_min_ade_averages_the_valid_steps_up_to_the_measurement_step():
    track = _track((0, 0), 0.0, 5.0)
    pred = _future(track)
    pred[:, 1] += np.arange(16)  # error i at prediction step i
    valid = np.ones((1, STEPS), bool)
    valid[0, 20] = False  # prediction step 1 has no ground truth
    result = womd_motion_metrics(**_arrays([track], pred[None, None, None], [[1.0]], valid=valid))
    np.testing.assert_allclose(result["min_ade"][:3], [np.mean([0, 2, 3, 4, 5]), np.mean([0, *range(2, 10)]),
                                                       np.mean([0, *range(2, 16)])])
    np.testing.assert_allclose(result["min_fde"][:3], [5.0, 9.0, 15.0])


def test_overlap_of_two_boxes():
    """A car predicted to drive through a parked one overlaps; one predicted to stop short does not."""
    mover = _track((0, 0), 0.0, 10.0)  # ground truth: drives on
    parked = _track((20.0, 0.5), np.pi / 2, 0.0)
    through = np.stack([np.linspace(5, 80, 16), np.zeros(16)], axis=-1)  # x = 20 at step 3
    stop = np.stack([np.minimum(np.linspace(5, 80, 16), 15.0), np.zeros(16)], axis=-1)  # front 17 < 19
    for pred, expected in ((through, [1.0, 1.0, 1.0]), (stop, [0.0, 0.0, 0.0])):
        result = womd_motion_metrics(**_arrays([mover, parked], pred[None, None, None], [[1.0]]))
        assert result["overlap_rate"][:3] == expected


def test_overlap_ignores_objects_not_visible_at_the_current_step_and_uses_the_top_score():
    mover = _track((0, 0), 0.0, 10.0)
    parked = _track((20.0, 0.5), np.pi / 2, 0.0)
    through = np.stack([np.linspace(5, 80, 16), np.zeros(16)], axis=-1)
    valid = np.ones((2, STEPS), bool)
    valid[1, 10] = False
    result = womd_motion_metrics(**_arrays([mover, parked], through[None, None, None], [[1.0]], valid=valid))
    assert result["overlap_rate"][0] == 0.0
    aside = through + [0.0, 30.0]
    two_modes = np.stack([aside, through])[None, :, None]  # [M=1, K=2, N=1, 16, 2]
    low = womd_motion_metrics(**_arrays([mover, parked], two_modes, [[0.9, 0.1]]))
    high = womd_motion_metrics(**_arrays([mover, parked], two_modes, [[0.1, 0.9]]))
    assert (low["overlap_rate"][0], high["overlap_rate"][0]) == (0.0, 1.0)


def test_prediction_headings_come_from_the_predicted_points_alone():
    """End steps take their one segment; interior steps the circular mean of both (1.6.7's
    AverageAngle: segments at +170 and -170 degrees average to 180, not to 0); a zero-length
    segment has angle 0."""
    trajectory = np.array([[1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [0.0, 1.0]])
    np.testing.assert_allclose(prediction_headings(trajectory), [np.pi / 2, np.pi / 4, np.pi / 2, np.pi])
    back = np.array([[0.0, 0.0], [-np.cos(0.17), np.sin(0.17)], [-2 * np.cos(0.17), 0.0]])
    heading = prediction_headings(back)[1]
    assert abs(np.cos(heading) + 1.0) < 1e-12
    np.testing.assert_allclose(prediction_headings(np.zeros((3, 2))), [0.0] * 3)


def test_top_trajectory_is_chosen_on_normalised_scores():
    """First maximum of score / sum over all K, among the first max_predictions: the highest score
    for a positive sum, the lowest for a negative one (log probabilities), index 0 for a zero sum."""
    scores = np.array([[0.1, 0.5, 0.5, 0.2], [-1.0, -0.2, -3.0, -0.5], [0.0, 0.0, 0.0, 0.0], [0.1, 0.2, 0.3, 0.9]])
    np.testing.assert_array_equal(top_trajectory_index(scores, 3), [1, 2, 0, 2])


def test_average_precision_of_a_hand_made_list():
    # Precision 1, 1/2, 2/3, 1/2 -> envelope 1, 2/3, 2/3, 1/2; recall gains 1/3 at the TPs.
    assert average_precision([0.9, 0.8, 0.7, 0.6], [True, False, True, False], 3) == pytest.approx((1 + 2 / 3) / 3)
    # Tied scores enter the curve together, whatever their order.
    assert average_precision([0.5, 0.5], [True, False], 1) == pytest.approx(0.5)
    assert average_precision([0.5, 0.5], [False, True], 1) == pytest.approx(0.5)
    assert average_precision([0.4], [True], 0) == 0.0


def test_map_counts_later_hits_as_false_positives_and_soft_map_ignores_them():
    """Two straight vehicles; the first hits with its two best trajectories (0.9, 0.8), the
    second with 0.7 only. mAP: TP, FP, TP -> (1 + 2/3) / 2; soft mAP drops the 0.8 -> 1."""
    first, second = _track((0, 0), 0.0, 12.0), _track((0, 50), 0.0, 12.0)
    far = [0.0, 40.0]

    def modes(track, hits):
        return np.stack([_future(track) + (0.0 if hit else far) for hit in hits])

    preds = np.stack([modes(first, [True, True, False]), modes(second, [False, False, True])])[:, :, None]
    result = womd_motion_metrics(**_arrays([first, second], preds, [[0.9, 0.8, 0.1], [0.2, 0.3, 0.7]]))
    assert result["mean_average_precision"][0] == pytest.approx((1 + 2 / 3) / 2)
    assert result["soft_mean_average_precision"][0] == pytest.approx(1.0)


def test_map_is_the_mean_over_non_empty_trajectory_buckets():
    """A straight vehicle that hits and a left-turning one that misses: AP 1 and 0 -> mAP 0.5."""
    straight, turning = _track((0, 0), 0.0, 10.0), _track((0, 50), 0.0, 8.0, yaw_rate=0.3)
    preds = np.stack([_future(straight), _future(turning) + [0.0, 30.0]])[:, None, None]
    result = womd_motion_metrics(**_arrays([straight, turning], preds, [[1.0], [1.0]]))
    assert result["mean_average_precision"][:3] == pytest.approx([0.5, 0.5, 0.5])


def test_absent_types_report_minus_one_and_unmeasured_ones_zero():
    track = _track((0, 0), 0.0, 5.0)
    valid = np.ones((1, STEPS), bool)
    valid[0, 90] = False  # no ground truth at 8 s
    result = womd_motion_metrics(**_arrays([track], _future(track)[None, None, None], [[1.0]], types=[2], valid=valid))
    assert result["min_ade"][0:3] == [-1.0] * 3 and result["min_ade"][6:9] == [-1.0] * 3
    assert result["min_ade"][5] == pytest.approx(0.0) and result["min_fde"][5] == 0.0
    assert result["miss_rate"][5] == 0.0 and result["mean_average_precision"][5] == 0.0
    assert result["mean_average_precision"][3] == 1.0


def test_joint_type_is_the_rarest_type():
    a, b = _track((0, 0), 0.0, 5.0), _track((0, 10), 0.0, 1.0)
    preds = np.stack([_future(a), _future(b)])[None, None]
    result = womd_motion_metrics(**_arrays([a, b], preds, [[1.0]], types=[1, 3], joint=[[0, 1]]))
    assert result["min_ade"][6] == pytest.approx(0.0) and result["min_ade"][0] == -1.0


def test_only_the_first_max_predictions_are_used():
    track = _track((0, 0), 0.0, 5.0)
    preds = np.stack([_future(track) + [0, 10]] * 2 + [_future(track)])[None, :, None]
    config = MotionMetricsConfig(max_predictions=2)
    assert womd_motion_metrics(**_arrays([track], preds, [[0.2, 0.3, 0.5]]), config=config)["miss_rate"][0] == 1.0
    assert womd_motion_metrics(**_arrays([track], preds, [[0.2, 0.3, 0.5]]))["miss_rate"][0] == 0.0


def test_config_and_shape_errors_name_the_field():
    with pytest.raises(ConfigError, match="measurement_step"):
        MotionMetricsConfig(step_configurations=(StepConfig(16, 1.0, 2.0),))
    track = _track((0, 0), 0.0, 5.0)
    arrays = _arrays([track], _future(track)[None, None, None], [[1.0]])
    with pytest.raises(SchemaError, match="prediction_score"):
        womd_motion_metrics(**{**arrays, "prediction_score": np.ones((1, 1, 2))})
    with pytest.raises(SchemaError, match="prediction_ground_truth_indices"):
        womd_motion_metrics(**{**arrays, "prediction_ground_truth_indices": np.full((1, 1, 1), 5)})
    with pytest.raises(SchemaError, match="ground_truth_trajectory"):
        womd_motion_metrics(**{**arrays, "ground_truth_trajectory": arrays["ground_truth_trajectory"][:, :, :50]})


# --- batching -----------------------------------------------------------------------------------

def _stack_cases(data_dir):
    """The single-agent golden cases as one batch (objects and predictions padded, masked)."""
    cases = [_inputs(data_dir, name) for name in GOLDEN_FILES if "__C_" not in name]
    num_a = max(c["ground_truth_trajectory"].shape[1] for c in cases)
    num_m = max(c["prediction_trajectory"].shape[1] for c in cases)
    batch = {}
    for key in INPUT_KEYS:
        parts = []
        for c in cases:
            array = c[key]
            pad = [(0, 0)] * array.ndim
            if key in ("ground_truth_trajectory", "ground_truth_is_valid", "object_type"):
                pad[1] = (0, num_a - array.shape[1])
            else:
                pad[1] = (0, num_m - array.shape[1])
            parts.append(np.pad(array, pad))
        batch[key] = np.concatenate(parts)
    return batch


def _slice(batch, rows):
    return {key: value[rows] for key, value in batch.items()}


def test_accumulating_batches_equals_one_call(data_dir):
    batch = _stack_cases(data_dir)
    whole = womd_motion_metrics(**batch)
    accumulator = MotionMetricsAccumulator()
    for rows in (slice(0, 1), slice(1, 4), slice(4, 6)):
        accumulator.update(**_slice(batch, rows))
    result = accumulator.result()
    assert result["breakdown_names"] == whole["breakdown_names"]
    for metric in (*OFFICIAL_METRICS, "soft_mean_average_precision"):
        np.testing.assert_allclose(result[metric], whole[metric], atol=1e-12)
    # mAP over the set is not the mean of per-scenario mAPs.
    singles = [womd_motion_metrics(**_slice(batch, slice(i, i + 1)))["mean_average_precision"][0] for i in range(6)]
    assert whole["mean_average_precision"][0] != pytest.approx(np.mean(singles))


@settings(max_examples=15, deadline=None)
@given(st.lists(st.integers(0, 5), min_size=1, max_size=5))
def test_any_split_of_the_set_gives_the_same_result(data_dir, cuts):
    batch = _stack_cases(data_dir)
    bounds = sorted(set([0, *cuts, 6]))
    accumulator = MotionMetricsAccumulator()
    for start, stop in zip(bounds[:-1], bounds[1:]):
        accumulator.update(**_slice(batch, slice(start, stop)))
    expected = womd_motion_metrics(**batch)
    for metric in (*OFFICIAL_METRICS, "soft_mean_average_precision"):
        np.testing.assert_allclose(accumulator.result()[metric], expected[metric], atol=1e-12)


def test_merged_accumulators_equal_one_accumulator(data_dir):
    batch = _stack_cases(data_dir)
    first, second = MotionMetricsAccumulator(), MotionMetricsAccumulator()
    first.update(**_slice(batch, slice(0, 2)))
    second.update(**_slice(batch, slice(2, 6)))
    first.merge(second)
    expected = womd_motion_metrics(**batch)
    for metric in (*OFFICIAL_METRICS, "soft_mean_average_precision"):
        np.testing.assert_allclose(first.result()[metric], expected[metric], atol=1e-12)
    with pytest.raises(ConfigError):
        first.merge(MotionMetricsAccumulator(MotionMetricsConfig(max_predictions=3)))


def test_an_empty_accumulator_reports_minus_one():
    result = MotionMetricsAccumulator().result()
    assert all(result[m] == [-1.0] * 9 for m in (*OFFICIAL_METRICS, "soft_mean_average_precision"))
