"""The scene model: construction checks, time slicing, traffic-light densification."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.data.scene import (
    STATE_FIELDS, LaneState, MapFeatures, MapFeatureType, ObjectType, Scene, TrafficLights, Tracks,
)
from motionscale.errors import SchemaError


def make_scene(num_tracks=3, num_steps=20, current=5):
    rng = np.random.default_rng(0)
    state = rng.normal(size=(num_tracks, num_steps, len(STATE_FIELDS)))
    valid = np.ones((num_tracks, num_steps), bool)
    valid[1, :3] = False
    tracks = Tracks(state, valid, ids=np.arange(10, 10 + num_tracks), object_type=[1, 2, 3][:num_tracks])
    map_features = MapFeatures.from_polylines(
        [100, 101, 102], [MapFeatureType.LANE, MapFeatureType.STOP_SIGN, MapFeatureType.CROSSWALK],
        [np.zeros((4, 2)), np.ones((1, 3)), np.ones((5, 3))],
        speed_limit_mph=[25.0, np.nan, np.nan], exit_lanes=[[7, 8], [], []], controlled_lanes=[[], [100], []],
    )
    lights = TrafficLights(step=[0, 0, 4, 9], lane_id=[100, 200, 100, 200], state=[4, 6, 6, 5],
                           stop_point=np.arange(12.0).reshape(4, 3))
    return Scene("s1", np.arange(num_steps) * 0.1, current, tracks, sdc_index=0, tracks_to_predict=[0, 2],
                 map_features=map_features, traffic_lights=lights)


def test_accessors():
    scene = make_scene()
    assert scene.num_tracks == 3 and scene.num_steps == 20
    np.testing.assert_array_equal(scene.tracks.field("heading"), scene.tracks.state[..., 6])
    assert scene.tracks.xy.shape == (3, 20, 2)
    assert scene.object_type_counts() == {"unset": 0, "vehicle": 1, "pedestrian": 1, "cyclist": 1, "other": 0}
    mf = scene.map_features
    assert mf.counts_by_type()["lane"] == 1 and mf.counts_by_type()["stop_sign"] == 1
    assert mf.polyline(1).shape == (1, 3)
    assert list(mf.lane_list("exit_lanes", 0)) == [7, 8] and list(mf.lane_list("controlled_lanes", 1)) == [100]
    assert list(mf.feature_index()) == [0] * 4 + [1] + [2] * 5
    with pytest.raises(KeyError, match="unknown state field"):
        scene.tracks.field("speed")


def test_slice_time_keeps_indices_and_renumbers_lights():
    scene = make_scene()
    window = scene.slice_time(4, 12)
    assert window.num_steps == 8 and window.current_index == 1
    np.testing.assert_array_equal(window.tracks.state, scene.tracks.state[:, 4:12])
    np.testing.assert_allclose(window.timestamps, scene.timestamps[4:12])
    assert list(window.traffic_lights.step) == [0, 5] and list(window.traffic_lights.lane_id) == [100, 200]
    assert window.sdc_index == 0 and list(window.tracks_to_predict) == [0, 2]
    assert scene.slice_time(0, 20, current_index=15).current_index == 15
    with pytest.raises(ValueError):
        scene.slice_time(5, 25)
    with pytest.raises(ValueError):
        scene.slice_time(0, 10, current_index=10)


def test_dense_traffic_lights():
    lanes, state, stop, valid = make_scene().traffic_lights.dense(20)
    assert list(lanes) == [100, 200]
    assert state[0].tolist() == [LaneState.STOP, LaneState.GO] and valid[0].all()
    assert state[4, 0] == LaneState.GO and not valid[4, 1]
    assert valid.sum() == 4
    np.testing.assert_array_equal(stop[9, 1], [9, 10, 11])


@pytest.mark.parametrize("change, field", [
    (dict(timestamps=np.arange(19)), "scene.timestamps"),
    (dict(current_index=20), "scene.current_index"),
    (dict(sdc_index=3), "scene.sdc_index"),
    (dict(tracks_to_predict=[5]), "scene.tracks_to_predict"),
    (dict(predict_difficulty=[1, 2]), "scene.predict_difficulty"),
    (dict(traffic_lights=TrafficLights([25], [1], [4], np.zeros((1, 3)))), "traffic_lights.step"),
])
def test_scene_validation_names_the_field(change, field):
    scene = make_scene()
    kwargs = dict(scenario_id=scene.scenario_id, timestamps=scene.timestamps, current_index=5, tracks=scene.tracks,
                  sdc_index=0, tracks_to_predict=[0], map_features=scene.map_features,
                  traffic_lights=scene.traffic_lights)
    kwargs.update(change)
    with pytest.raises(SchemaError) as err:
        Scene(**kwargs)
    assert err.value.field == field and field in str(err.value)


def test_component_validation():
    with pytest.raises(SchemaError, match="tracks.state"):
        Tracks(np.zeros((2, 5, 8)), np.zeros((2, 5), bool), [1, 2], [1, 1])
    with pytest.raises(SchemaError, match="tracks.valid"):
        Tracks(np.zeros((2, 5, 9)), np.zeros((2, 4), bool), [1, 2], [1, 1])
    with pytest.raises(SchemaError, match="tracks.object_type"):
        Tracks(np.zeros((2, 5, 9)), np.zeros((2, 5), bool), [1, 2], [1, 9])
    with pytest.raises(SchemaError, match="map_features.types"):
        MapFeatures.from_polylines([1], [9], [np.zeros((2, 3))])
    with pytest.raises(SchemaError, match="traffic_lights.step"):
        TrafficLights([3, 1], [1, 1], [4, 4], np.zeros((2, 3)))
    with pytest.raises(SchemaError, match="traffic_lights.state"):
        TrafficLights([1], [1], [12], np.zeros((1, 3)))


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 40), start=st.integers(0, 39), length=st.integers(1, 40))
def test_slice_of_slice_equals_direct_slice(n, start, length):
    scene = make_scene(num_steps=40, current=0)
    stop = min(start + length, 40)
    a = scene.slice_time(start, stop)
    inner = min(n, stop - start)
    b = a.slice_time(0, inner)
    c = scene.slice_time(start, start + inner)
    np.testing.assert_array_equal(b.tracks.state, c.tracks.state)
    np.testing.assert_array_equal(b.traffic_lights.step, c.traffic_lights.step)
    assert b.current_index == c.current_index


def test_object_type_codes_are_womd():
    assert (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST, ObjectType.OTHER) == (1, 2, 3, 4)
