"""WOMD metrics: one golden case per rule of the official op (the overlap rate's above all).

Every case of tests/data/womd_metrics_rules was built by tools/womd_diff/rule_cases.py; its
expected values come from two sources that agree: the vehicle values of the case's output worked
out by hand from the rule (``by_hand``, with the reasoning in ``rule``) and the outputs of the
official op (waymo-open-dataset 1.6.7, all five outputs) on the same arrays. The one case not
worked out by hand (a box with a negative length and a positive width) carries the op's values only.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from motionscale.metrics import womd_motion_metrics
from motionscale.metrics.boxes import boxes_overlap

FOLDER = "womd_metrics_rules"
INPUT_KEYS = (
    "prediction_trajectory", "prediction_score", "ground_truth_trajectory", "ground_truth_is_valid",
    "prediction_ground_truth_indices", "prediction_ground_truth_indices_mask", "object_type",
)
OUTPUTS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision")
CASES = [
    "heading_of_a_standing_prediction_is_world_x",
    "first_step_heading_from_the_first_two_predicted_points",
    "interior_heading_is_the_mean_of_both_segments",
    "box_takes_the_length_and_width_of_the_step_state",
    "invalid_step_stored_as_minus1_is_a_1m_box",
    "invalid_step_stored_as_zero_has_no_box",
    "negative_length_positive_width",
    "touching_boxes_do_not_overlap",
    "a_positive_area_overlaps",
    "obstacle_invalid_at_the_current_step_is_ignored",
    "obstacle_tested_only_at_its_valid_steps",
    "joint_predictions_are_not_tested_against_each_other",
    "joint_object_predicted_onto_the_others_ground_truth",
    "top_trajectory_by_normalised_score_negative_sum",
    "top_trajectory_by_normalised_score_positive_sum",
    "joint_min_ade_needs_every_object",
    "object_without_valid_states_is_the_first_track",
    "speed_scale_of_an_invalid_current_state",
    "joint_map_bucket_is_the_highest_ranked_type",
]


@pytest.fixture(scope="module")
def expected(data_dir):
    return json.loads((data_dir / FOLDER / "expected.json").read_text())["cases"]


def test_case_list_is_complete(expected):
    assert sorted(expected) == sorted(f"{name}.npz" for name in CASES)


@pytest.mark.parametrize("name", CASES)
def test_rule(data_dir, expected, name):
    case = expected[f"{name}.npz"]
    with np.load(data_dir / FOLDER / f"{name}.npz") as npz:
        result = womd_motion_metrics(**{key: npz[key] for key in INPUT_KEYS})
    by_hand = np.asarray(case["by_hand"], np.float64)
    if not np.isnan(by_hand).all():
        np.testing.assert_allclose(result[case["output"]][:3], by_hand, atol=1e-9, err_msg=case["rule"])
    for output in OUTPUTS:
        np.testing.assert_allclose(result[output], case[output], atol=1e-4, err_msg=f"{output}: {case['rule']}")


def test_box_overlap_needs_a_positive_area():
    """Edge-sharing and corner-touching boxes do not overlap, nor do boxes without area; a box
    with both dimensions negative is the box of their absolute values."""
    centre = np.zeros(2)

    def hit(other, heading=0.0, length=2.0, width=2.0, own=(2.0, 2.0)):
        return bool(boxes_overlap(centre, 0.0, own[0], own[1], np.asarray(other, float), heading, length, width))

    assert not hit([2.0, 0.0]) and not hit([2.0, 2.0]) and hit([1.999, 1.999])
    assert not hit([np.sqrt(2.0) + 1.001, 0.0], heading=np.pi / 4) and hit([np.sqrt(2.0) + 0.999, 0.0], heading=np.pi / 4)
    assert not hit([0.0, 0.0], own=(0.0, 2.0)) and not hit([0.5, 0.0], length=0.0)
    assert hit([1.4, 0.0], own=(-1.0, -1.0)) and not hit([1.6, 0.0], own=(-1.0, -1.0))
    assert not hit([0.0, 0.0], own=(-1.0, 2.0))


def test_an_area_below_the_ops_epsilon_is_no_overlap():
    """The op's polygon area is 0 up to 5e-11 m^2: a corner poking 1e-6 m into an edge (area
    1e-12) does not overlap, one poking 1e-5 m (1e-10) does, and so does a 1e-6 m sliver along a
    whole 2 m edge (2e-6). Found on a random batch where one prediction's corner poked 4e-6 m."""
    diagonal = np.sqrt(2.0)

    def hit(x, heading):
        return bool(boxes_overlap(np.zeros(2), 0.0, 2.0, 2.0, np.array([x, 0.0]), heading, 2.0, 2.0))

    assert not hit(1.0 + diagonal - 1e-6, np.pi / 4) and hit(1.0 + diagonal - 1e-5, np.pi / 4)
    assert hit(2.0 - 1e-6, 0.0)
