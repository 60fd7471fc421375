"""Constant-velocity and CTRV baselines."""

from __future__ import annotations

import numpy as np
import pytest

from motionscale.predict.baselines import constant_turn_rate_velocity, constant_velocity
from motionscale.data.scene import Scene, Tracks
from motionscale.errors import SchemaError

from factories import straight_state

STEPS, CURRENT = 91, 10


def _scene(states, valid=None):
    states = np.asarray(states, np.float64)
    num = states.shape[0]
    tracks = Tracks(states, np.ones(states.shape[:2], bool) if valid is None else valid,
                    np.arange(num), np.ones(num, np.int8))
    return Scene("synthetic", np.arange(STEPS) * 0.1, CURRENT, tracks, 0, np.arange(num))


def _circle(speed, yaw_rate, heading0=0.3):
    """[91, 9] states on a circle (current step at the origin)."""
    t = (np.arange(STEPS) - CURRENT) * 0.1
    h = heading0 + yaw_rate * t
    x = speed / yaw_rate * (np.sin(h) - np.sin(heading0))
    y = speed / yaw_rate * (np.cos(heading0) - np.cos(h))
    zeros = np.zeros(STEPS)
    return np.stack([x, y, zeros, zeros + 4, zeros + 2, zeros + 1.5, h, speed * np.cos(h), speed * np.sin(h)], -1)


def _line(start, velocity):
    """[91, 9] states through ``start`` at the current step with constant ``velocity``."""
    heading, speed = float(np.arctan2(velocity[1], velocity[0])), float(np.hypot(*velocity))
    return straight_state(STEPS, CURRENT, start, heading, speed, size=(4.0, 2.0, 1.5))


def test_constant_velocity_extrapolates_at_2hz():
    scene = _scene([_line((5.0, -2.0), (3.0, 4.0))])
    pred = constant_velocity(scene)
    assert pred.shape == (1, 1, 16, 2)
    np.testing.assert_allclose(pred[0, 0], scene.tracks.xy[0, 15::5])


def test_ctrv_follows_a_circle_and_cv_does_not():
    scene = _scene([_circle(8.0, 0.25)])
    truth = scene.tracks.xy[0, 15::5]
    ctrv = constant_turn_rate_velocity(scene)[0, 0]
    np.testing.assert_allclose(ctrv, truth, atol=1e-9)
    assert np.hypot(*(constant_velocity(scene)[0, 0, -1] - truth[-1])) > 5.0


def test_ctrv_without_turning_is_constant_velocity_and_the_yaw_rate_is_clipped():
    scene = _scene([_line((0.0, 0.0), (10.0, 0.0)), _circle(8.0, 2.0)])
    ctrv = constant_turn_rate_velocity(scene)
    np.testing.assert_allclose(ctrv[0], constant_velocity(scene)[0])
    # Turning at 2 rad/s, clipped to 1 rad/s: predicted like the same car turning at 1 rad/s.
    slower = constant_turn_rate_velocity(_scene([_circle(8.0, 1.0)]))
    np.testing.assert_allclose(ctrv[1], slower[0], atol=1e-9)
    unclipped = constant_turn_rate_velocity(scene, [1], max_yaw_rate=3.0)
    np.testing.assert_allclose(unclipped[0, 0], scene.tracks.xy[1, 15::5], atol=1e-9)


def test_last_valid_history_state_is_used_and_tracks_without_history_are_nan():
    valid = np.ones((2, STEPS), bool)
    valid[0, CURRENT - 2:CURRENT + 1] = False  # last seen two steps before the current one
    valid[1, :CURRENT + 1] = False
    scene = _scene([_line((0.0, 0.0), (10.0, 0.0)), _line((0.0, 5.0), (1.0, 0.0))], valid)
    pred = constant_velocity(scene)
    np.testing.assert_allclose(pred[0, 0], scene.tracks.xy[0, 15::5])
    assert np.isnan(pred[1]).all() and np.isnan(constant_turn_rate_velocity(scene)[1]).all()


def test_bad_track_indices():
    scene = _scene([_line((0.0, 0.0), (1.0, 0.0))])
    with pytest.raises(SchemaError, match="track_indices"):
        constant_velocity(scene, [3])


def _womd_scene(path):
    womd = pytest.importorskip("motionscale.data.womd")
    from motionscale.data.tfrecord import iter_records

    record = next(iter(iter_records(path)))
    return womd.scene_from_scenario_bytes(record.data, path=path, record=0)


@pytest.mark.parametrize("scenario", ["637f20cafde22ff8", "ee519cf571686d19"])
def test_constant_velocity_reproduces_the_golden_fixture(data_dir, scenario):
    """The golden 'A_const_velocity' case holds the constant-velocity prediction as its mode 2."""
    files = {
        "637f20cafde22ff8": "motion_data_one_scenario.tfrecord",
        "ee519cf571686d19": "womd_scenario_input.tfrecord",
    }
    scene = _womd_scene(data_dir / "womd" / files[scenario])
    with np.load(data_dir / "womd_metrics_golden" / f"scenario_{scenario}__A_const_velocity.npz") as npz:
        indices = npz["prediction_ground_truth_indices"][0, :, 0]
        expected = npz["prediction_trajectory"][0, :, 2, 0]
    np.testing.assert_allclose(constant_velocity(scene, indices)[:, 0], expected, atol=1e-4)


def test_baselines_through_the_womd_metrics(data_dir):
    """Scene -> baseline -> metrics equals the metrics of the golden fixture's mode 2 alone."""
    from motionscale.metrics import womd_motion_metrics
    from motionscale.metrics.womd import scene_ground_truth

    scene = _womd_scene(data_dir / "womd" / "motion_data_one_scenario.tfrecord")
    num = scene.tracks_to_predict.size
    common = {
        "prediction_score": np.ones((1, num, 1)),
        "prediction_ground_truth_indices": scene.tracks_to_predict[None, :, None],
        "prediction_ground_truth_indices_mask": np.ones((1, num, 1), bool),
        **scene_ground_truth(scene),
    }
    results = {
        name: womd_motion_metrics(prediction_trajectory=predictor(scene)[None, :, :, None], **common)
        for name, predictor in (("cv", constant_velocity), ("ctrv", constant_turn_rate_velocity))
    }
    with np.load(data_dir / "womd_metrics_golden" / "scenario_637f20cafde22ff8__A_const_velocity.npz") as npz:
        golden_inputs = {key: npz[key] for key in npz.files if key not in ("object_id", "scenario_id")}
    golden_inputs["prediction_trajectory"] = golden_inputs["prediction_trajectory"][:, :, 2:3]
    golden_inputs["prediction_score"] = golden_inputs["prediction_score"][:, :, 2:3]
    mode2 = womd_motion_metrics(**golden_inputs)
    for metric in ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision"):
        np.testing.assert_allclose(results["cv"][metric], mode2[metric], atol=1e-5)
    assert results["ctrv"]["min_ade"] != results["cv"]["min_ade"]
