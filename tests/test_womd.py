"""WOMD adapter: Scenario <-> Scene, the bulk wire codec, layout detection and tf.Example reading."""

from __future__ import annotations

import re
import struct
import subprocess
import sys
from pathlib import Path

import google.protobuf
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from motionscale.data.proto import example_pb2, map_pb2, scenario_pb2, womd_wire_pb2
from motionscale.data.proto.wire import Batch, decode, encode_fixed
from motionscale.data.scene import (
    STATE_FIELDS, MapFeatures, MapFeatureType, Scene, Tracks, TrafficLights,
)
from motionscale.data.tfrecord import iter_records
from motionscale.data.womd import detect_layout, scene_from_scenario_bytes, scene_to_scenario_bytes
from motionscale.data.womd_example import scenes_from_tf_example_bytes
from motionscale.errors import ParseError, SchemaError

PROTO_DIR = Path(__file__).resolve().parents[1] / "motionscale" / "data" / "proto"


def _payload(path: Path) -> bytes:
    (record,) = list(iter_records(path))
    return record.data


@pytest.fixture(scope="module")
def scenario_bytes(womd_scenario_path: Path) -> bytes:
    return _payload(womd_scenario_path)


@pytest.fixture(scope="module")
def scenario_input_bytes(womd_scenario_input_path: Path) -> bytes:
    return _payload(womd_scenario_input_path)


@pytest.fixture(scope="module")
def example_bytes(womd_tf_example_path: Path) -> bytes:
    return _payload(womd_tf_example_path)


@pytest.fixture(params=["one_scenario", "scenario_input"])
def any_scenario_bytes(request, scenario_bytes: bytes, scenario_input_bytes: bytes) -> bytes:
    return scenario_bytes if request.param == "one_scenario" else scenario_input_bytes


def assert_scenes_equal(a: Scene, b: Scene) -> None:
    """Exact equality of every field the scene model holds (NaN equals NaN)."""
    assert a.scenario_id == b.scenario_id
    assert a.current_index == b.current_index and a.sdc_index == b.sdc_index
    for name in ("timestamps", "tracks_to_predict", "predict_difficulty", "objects_of_interest"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("state", "valid", "ids", "object_type"):
        np.testing.assert_array_equal(getattr(a.tracks, name), getattr(b.tracks, name), err_msg=f"tracks.{name}")
    for name in ("ids", "types", "subtypes", "points", "offsets", "speed_limit_mph", "interpolating",
                 "entry_lanes", "entry_lane_offsets", "exit_lanes", "exit_lane_offsets",
                 "controlled_lanes", "controlled_lane_offsets"):
        np.testing.assert_array_equal(getattr(a.map_features, name), getattr(b.map_features, name),
                                      err_msg=f"map_features.{name}")
    for name in ("step", "lane_id", "state", "stop_point"):
        np.testing.assert_array_equal(getattr(a.traffic_lights, name), getattr(b.traffic_lights, name),
                                      err_msg=f"traffic_lights.{name}")


def scene_via_published_schema(data: bytes) -> Scene:
    """The reference conversion: the published schema, one attribute at a time (slow, obvious)."""
    m = scenario_pb2.Scenario.FromString(data)
    state = np.array([[[s.center_x, s.center_y, s.center_z, s.length, s.width, s.height, s.heading,
                        s.velocity_x, s.velocity_y] for s in t.states] for t in m.tracks]).reshape(
        len(m.tracks), len(m.timestamps_seconds), len(STATE_FIELDS))
    valid = np.array([[s.valid for s in t.states] for t in m.tracks], bool).reshape(state.shape[:2])
    ids, kinds, subtypes, lines, speeds, interp, entry, exit_, ctrl = [], [], [], [], [], [], [], [], []
    for f in m.map_features:
        member = f.WhichOneof("feature_data")
        body = getattr(f, member)
        ids.append(f.id)
        kinds.append(MapFeatureType[member.upper()])
        subtypes.append(body.type if member in ("lane", "road_line", "road_edge") else 0)
        if member == "stop_sign":
            pts = [body.position] if body.HasField("position") else []
        else:
            pts = body.polygon if member in ("crosswalk", "speed_bump", "driveway") else body.polyline
        lines.append(np.array([[p.x, p.y, p.z] for p in pts]).reshape(-1, 3))
        speeds.append(body.speed_limit_mph if member == "lane" and body.HasField("speed_limit_mph") else np.nan)
        interp.append(member == "lane" and body.interpolating)
        entry.append(list(body.entry_lanes) if member == "lane" else [])
        exit_.append(list(body.exit_lanes) if member == "lane" else [])
        ctrl.append(list(body.lane) if member == "stop_sign" else [])
    rows = [(step, ls.lane, ls.state, (ls.stop_point.x, ls.stop_point.y, ls.stop_point.z))
            for step, d in enumerate(m.dynamic_map_states) for ls in d.lane_states]
    lights = TrafficLights(np.array([r[0] for r in rows], np.int32), np.array([r[1] for r in rows], np.int64),
                           np.array([r[2] for r in rows], np.int8), np.array([r[3] for r in rows]).reshape(-1, 3))
    return Scene(
        scenario_id=m.scenario_id, timestamps=np.array(m.timestamps_seconds), current_index=m.current_time_index,
        tracks=Tracks(state, valid, [t.id for t in m.tracks], [t.object_type for t in m.tracks]),
        sdc_index=m.sdc_track_index if m.HasField("sdc_track_index") else -1,
        tracks_to_predict=[p.track_index for p in m.tracks_to_predict],
        predict_difficulty=[p.difficulty for p in m.tracks_to_predict],
        objects_of_interest=list(m.objects_of_interest),
        map_features=MapFeatures.from_polylines(ids, kinds, lines, subtypes=subtypes, speed_limit_mph=speeds,
                                                interpolating=interp, entry_lanes=entry, exit_lanes=exit_,
                                                controlled_lanes=ctrl),
        traffic_lights=lights,
    )


# --- real Scenario samples ------------------------------------------------------------------

def test_scenario_sample_facts(scenario_bytes: bytes) -> None:
    scene = scene_from_scenario_bytes(scenario_bytes)
    assert scene.scenario_id == "637f20cafde22ff8"
    assert scene.num_steps == 91 and scene.current_index == 10
    assert scene.num_tracks == 83 and scene.sdc_index == 82
    assert scene.object_type_counts() == {"unset": 0, "vehicle": 70, "pedestrian": 10, "cyclist": 3, "other": 0}
    assert scene.map_features.num_features == 301
    assert scene.map_features.counts_by_type() == {"lane": 199, "road_line": 59, "road_edge": 28, "stop_sign": 8,
                                                   "crosswalk": 4, "speed_bump": 3, "driveway": 0}
    np.testing.assert_allclose(np.diff(scene.timestamps), 0.1, atol=1e-4)  # real clocks jitter
    np.testing.assert_array_equal(scene.tracks_to_predict, [72, 43, 42])
    np.testing.assert_array_equal(scene.predict_difficulty, [1, 1, 2])
    # 1092 lane states spread over the 91 dynamic_map_states, 12 lanes per step.
    assert scene.traffic_lights.num_rows == 1092
    np.testing.assert_array_equal(np.bincount(scene.traffic_lights.step), np.full(91, 12))
    stop_signs = np.flatnonzero(scene.map_features.types == MapFeatureType.STOP_SIGN)
    assert all(scene.map_features.polyline(i).shape == (1, 3) for i in stop_signs)
    assert scene.map_features.lane_list("controlled_lanes", stop_signs[0]).size == 4


def test_scenario_input_sample_facts(scenario_input_bytes: bytes) -> None:
    scene = scene_from_scenario_bytes(scenario_input_bytes)
    assert scene.scenario_id == "ee519cf571686d19"
    assert (scene.num_tracks, scene.num_steps, scene.sdc_index) == (257, 91, 256)
    np.testing.assert_array_equal(scene.objects_of_interest, [625, 2694])
    assert scene.traffic_lights.num_rows == 0
    assert scene.map_features.num_features == 215


def test_bulk_conversion_matches_published_schema(any_scenario_bytes: bytes) -> None:
    assert_scenes_equal(scene_from_scenario_bytes(any_scenario_bytes), scene_via_published_schema(any_scenario_bytes))


def test_round_trip_is_exact(any_scenario_bytes: bytes) -> None:
    scene = scene_from_scenario_bytes(any_scenario_bytes)
    written = scene_to_scenario_bytes(scene)
    assert_scenes_equal(scene, scene_from_scenario_bytes(written))
    # What we write is a valid Scenario under the published schema too.
    assert_scenes_equal(scene, scene_via_published_schema(written))


def test_invalid_zero_states_are_written_compactly_and_exactly() -> None:
    state = np.zeros((1, 4, len(STATE_FIELDS)))
    state[0, :, 2] = -1.0  # center_z, kept in the compact form
    state[0, 2, 3] = -0.0  # a negative zero must survive: that state is written in full
    tracks = Tracks(state, np.array([[True, False, False, False]]), [1], [1])
    scene = Scene("z", np.arange(4) * 0.1, 0, tracks, 0, np.zeros(0))
    data = scene_to_scenario_bytes(scene)
    back = scene_from_scenario_bytes(data)
    assert_scenes_equal(scene, back)
    assert np.signbit(back.tracks.state[0, 2, 3]) and not np.signbit(back.tracks.state[0, 1, 3])
    sizes = [s.ByteSize() for s in scenario_pb2.Scenario.FromString(data).tracks[0].states]
    assert sizes == [59, 11, 59, 11]


def test_unknown_fields_are_skipped(scenario_bytes: bytes) -> None:
    m = scenario_pb2.Scenario.FromString(scenario_bytes)
    # Field 12 (compressed lidar) at the top, field 13 inside a track, 12 and 4000 inside states.
    extra_state = b"\x60\x05" + b"\x82\xfa\x01\x03abc"
    for track in m.tracks[:3]:
        for s in track.states:
            s.MergeFromString(extra_state)
        track.MergeFromString(b"\x6a\x02hi")
    data = m.SerializeToString() + b"\x62\x04\x01\x02\x03\x04"
    assert_scenes_equal(scene_from_scenario_bytes(scenario_bytes), scene_from_scenario_bytes(data))


# --- errors --------------------------------------------------------------------------------

@pytest.mark.parametrize("payload", [b"\xff\xff\xff\xff", b"\x12\x7f\x00", b"\x0b\x01", bytes(range(1, 200))])
def test_garbage_payload_raises_parse_error(payload: bytes) -> None:
    with pytest.raises(ParseError, match=r"data\.tfrecord, record 7"):
        scene_from_scenario_bytes(payload, path="data.tfrecord", record=7)


def test_truncated_payload_raises_parse_error(scenario_bytes: bytes) -> None:
    with pytest.raises(ParseError) as info:
        scene_from_scenario_bytes(scenario_bytes[: len(scenario_bytes) // 2], path="x.tfrecord", record=0)
    assert info.value.path == "x.tfrecord" and info.value.record == 0


@pytest.mark.parametrize("state_payload", [b"\x11\x00\x00", b"\x5b\x00", b"\x58\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01"])
def test_corrupt_object_state_raises_parse_error(state_payload: bytes) -> None:
    # Truncated double, group wire type, 11-byte varint: the bytes are framed correctly for the
    # outer messages, so only the bulk ObjectState decoder can notice.
    track = b"\x08\x01\x10\x01\x1a" + bytes([len(state_payload)]) + state_payload
    data = b"\x09" + struct.pack("<d", 0.0) + b"\x12" + bytes([len(track)]) + track
    with pytest.raises(ParseError, match="ObjectState"):
        scene_from_scenario_bytes(data, path="p", record=3)


def _tiny_scenario() -> scenario_pb2.Scenario:
    m = scenario_pb2.Scenario(scenario_id="t", current_time_index=0, sdc_track_index=0)
    m.timestamps_seconds.extend([0.0, 0.1])
    for track_id in (5, 6):
        track = m.tracks.add(id=track_id, object_type=1)
        for _ in range(2):
            track.states.add(center_x=1.0, valid=True)
    return m


def test_inconsistent_scenarios_raise_schema_error_naming_the_field() -> None:
    m = _tiny_scenario()
    m.tracks[1].states.add()
    with pytest.raises(SchemaError) as info:
        scene_from_scenario_bytes(m.SerializeToString(), path="f", record=1)
    assert info.value.field == "tracks[1].states" and info.value.path == "f" and info.value.record == 1
    m = _tiny_scenario()
    m.sdc_track_index = 2
    with pytest.raises(SchemaError) as info:
        scene_from_scenario_bytes(m.SerializeToString())
    assert info.value.field == "sdc_track_index"
    m = _tiny_scenario()
    m.tracks_to_predict.add(track_index=9)
    with pytest.raises(SchemaError, match="tracks_to_predict"):
        scene_from_scenario_bytes(m.SerializeToString())
    with pytest.raises(SchemaError, match="scenario_id"):
        scene_from_scenario_bytes(b"\x2a\x02\xff\xfe")
    m = _tiny_scenario()
    m.current_time_index = 2
    with pytest.raises(SchemaError, match="current_time_index"):
        scene_from_scenario_bytes(m.SerializeToString())
    m = _tiny_scenario()
    for _ in range(3):
        m.dynamic_map_states.add()
    with pytest.raises(SchemaError, match="dynamic_map_states"):
        scene_from_scenario_bytes(m.SerializeToString())


def test_out_of_range_codes_are_schema_errors() -> None:
    # The published schema's closed enums cannot even hold these codes; the wire view can.
    m = womd_wire_pb2.Scenario.FromString(_tiny_scenario().SerializeToString())
    m.tracks[1].object_type = 9
    with pytest.raises(SchemaError, match="object_type"):
        scene_from_scenario_bytes(m.SerializeToString())
    m = womd_wire_pb2.Scenario.FromString(_tiny_scenario().SerializeToString())
    m.map_features.add(id=1).road_edge.type = 3
    with pytest.raises(SchemaError, match="map_features.type"):
        scene_from_scenario_bytes(m.SerializeToString())


def test_writer_refuses_what_a_scenario_cannot_hold(scenario_bytes: bytes) -> None:
    scene = scene_from_scenario_bytes(scenario_bytes)
    big_ids = Tracks(scene.tracks.state, scene.tracks.valid, scene.tracks.ids + 2**31, scene.tracks.object_type)
    with pytest.raises(SchemaError, match="tracks.ids"):
        scene_to_scenario_bytes(Scene(scene.scenario_id, scene.timestamps, 10, big_ids, 82, np.zeros(0)))
    crosswalk_with_entry = MapFeatures.from_polylines([1], [MapFeatureType.CROSSWALK], [np.zeros((3, 3))],
                                                      entry_lanes=[[4]])
    with pytest.raises(SchemaError, match="entry_lanes"):
        scene_to_scenario_bytes(Scene("s", scene.timestamps, 10, scene.tracks, 82, np.zeros(0),
                                      map_features=crosswalk_with_entry))
    road_edge_type_5 = MapFeatures.from_polylines([1], [MapFeatureType.ROAD_EDGE], [np.zeros((2, 3))], subtypes=[5])
    with pytest.raises(SchemaError, match="subtypes"):
        scene_to_scenario_bytes(Scene("s", scene.timestamps, 10, scene.tracks, 82, np.zeros(0),
                                      map_features=road_edge_type_5))


# --- layout detection ----------------------------------------------------------------------

def test_detect_layout(scenario_bytes: bytes, scenario_input_bytes: bytes, example_bytes: bytes) -> None:
    assert detect_layout(scenario_bytes) == "scenario"
    assert detect_layout(scenario_input_bytes) == "scenario"
    assert detect_layout(example_bytes) == "tf_example"
    packed = scenario_pb2.Scenario.FromString(scenario_bytes)
    # A Scenario whose timestamps a non-WOMD writer packed still starts with tag 0x0a.
    head = struct.pack("<91d", *packed.timestamps_seconds)
    del packed.timestamps_seconds[:]
    repacked = b"\x0a" + bytes([0xd8, 0x05]) + head + packed.SerializeToString()
    assert detect_layout(repacked) == "scenario"
    np.testing.assert_array_equal(scene_from_scenario_bytes(repacked).timestamps,
                                  scene_from_scenario_bytes(scenario_bytes).timestamps)
    for garbage in (b"", b"\x07abc", b"\xff\xff"):
        with pytest.raises(ParseError):
            detect_layout(garbage, path="g", record=0)


# --- the bulk wire codec against the protobuf runtime --------------------------------------

def _varint(value: int) -> bytes:
    value &= (1 << 64) - 1
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


_STATE_FIELDS_PB = {2: ("center_x", "d"), 3: ("center_y", "d"), 4: ("center_z", "d"), 5: ("length", "f"),
                    6: ("width", "f"), 7: ("height", "f"), 8: ("heading", "f"), 9: ("velocity_x", "f"),
                    10: ("velocity_y", "f"), 11: ("valid", "b")}

_finite32 = st.floats(width=32, allow_nan=False)
_field_entry = st.one_of(
    st.tuples(st.sampled_from([2, 3, 4]), st.floats(allow_nan=False)),
    st.tuples(st.sampled_from([5, 6, 7, 8, 9, 10]), _finite32),
    st.tuples(st.just(11), st.integers(0, 2**64 - 1)),
    st.tuples(st.just("unknown"), st.tuples(st.integers(12, 3000), st.sampled_from([0, 1, 2, 5]), st.binary(max_size=6))),
    st.tuples(st.just("mismatch"), st.sampled_from([2, 5, 11])),
)


def _encode_entry(entry) -> bytes:
    number, value = entry
    if number == "unknown":
        number, wire, blob = value
        body = {0: _varint(len(blob)), 1: blob.ljust(8, b"\0")[:8], 2: _varint(len(blob)) + blob,
                5: blob.ljust(4, b"\0")[:4]}[wire]
        return _varint(number << 3 | wire) + body
    if number == "mismatch":  # a known field sent with a foreign wire type is skipped as unknown
        return _varint(value << 3 | 2) + b"\x01\x00"
    kind = _STATE_FIELDS_PB[number][1]
    if kind == "d":
        return bytes([number << 3 | 1]) + struct.pack("<d", value)
    if kind == "f":
        return bytes([number << 3 | 5]) + struct.pack("<f", value)
    return bytes([number << 3]) + _varint(value)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(_field_entry, max_size=14), min_size=1, max_size=8))
def test_wire_decoder_matches_protobuf_on_arbitrary_object_states(messages) -> None:
    payloads = [b"".join(_encode_entry(e) for e in entries) for entries in messages]
    schema = {n: ("double" if k == "d" else "float" if k == "f" else "bool") for n, (_, k) in _STATE_FIELDS_PB.items()}
    decoded = decode(Batch.from_payloads(payloads), schema, "ObjectState")
    for i, payload in enumerate(payloads):
        reference = scenario_pb2.ObjectState.FromString(payload)
        for number, (name, _) in _STATE_FIELDS_PB.items():
            values, present = decoded[number]
            assert bool(present[i]) == reference.HasField(name), name
            assert values[i] == getattr(reference, name), name


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_wire_decoder_uniform_layout_path_matches_protobuf(data) -> None:
    # Batches where most messages share one layout (the structured-array fast path) while some
    # rows deviate with the same length: another field order, or a multi-byte varint.
    template = data.draw(st.permutations(list(_STATE_FIELDS_PB)))[: data.draw(st.integers(1, 10))]
    count = data.draw(st.integers(1, 30))
    payloads = []
    for _ in range(count):
        values = {"d": st.floats(allow_nan=False), "f": _finite32, "b": st.sampled_from([0, 1, 5, 300])}
        entries = [(n, data.draw(values[_STATE_FIELDS_PB[n][1]])) for n in template]
        if data.draw(st.booleans()) and data.draw(st.booleans()):
            entries = data.draw(st.permutations(entries))
        payloads.append(b"".join(_encode_entry(e) for e in entries))
    schema = {n: ("double" if k == "d" else "float" if k == "f" else "bool") for n, (_, k) in _STATE_FIELDS_PB.items()}
    decoded = decode(Batch.from_payloads(payloads), schema, "ObjectState")
    for i, payload in enumerate(payloads):
        reference = scenario_pb2.ObjectState.FromString(payload)
        for number, (name, _) in _STATE_FIELDS_PB.items():
            assert bool(decoded[number][1][i]) == reference.HasField(name), name
            assert decoded[number][0][i] == getattr(reference, name), name


def test_wire_decoder_ignores_a_later_occurrence_with_a_foreign_wire_type() -> None:
    # center_x as a double, then field 2 again as fixed32 (unknown to protobuf), in every row.
    payload = b"\x11" + struct.pack("<d", 1.5) + b"\x15" + struct.pack("<f", 7.0) + b"\x58\x01"
    decoded = decode(Batch.from_payloads([payload] * 3), {2: "double", 11: "bool"}, "ObjectState")
    reference = scenario_pb2.ObjectState.FromString(payload)
    assert reference.center_x == 1.5 and reference.valid
    np.testing.assert_array_equal(decoded[2][0], [1.5] * 3)
    np.testing.assert_array_equal(decoded[11][0], [True] * 3)


def test_encode_fixed_parses_with_protobuf() -> None:
    xs = np.array([1.5, -2.25e10, 0.0])
    payloads = encode_fixed([(1, "double", xs), (2, "double", xs * 3), (3, "double", -xs)])
    for x, payload in zip(xs, payloads):
        point = map_pb2.MapPoint.FromString(payload)
        assert (point.x, point.y, point.z) == (x, x * 3, -x)


# --- hypothesis round trip on generated scenes ---------------------------------------------

@st.composite
def scenes(draw) -> Scene:
    num_tracks = draw(st.integers(0, 4))
    num_steps = draw(st.integers(1, 5))
    f64 = st.floats(allow_nan=False, allow_infinity=False, width=64)
    f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
    shape = (num_tracks, num_steps)
    xyz = np.array(draw(st.lists(f64, min_size=3 * num_tracks * num_steps, max_size=3 * num_tracks * num_steps)))
    rest = np.array(draw(st.lists(f32, min_size=6 * num_tracks * num_steps, max_size=6 * num_tracks * num_steps)))
    state = np.concatenate([xyz.reshape(shape + (3,)), rest.reshape(shape + (6,))], axis=-1)
    valid = np.array(draw(st.lists(st.booleans(), min_size=state[..., 0].size, max_size=state[..., 0].size))).reshape(shape)
    ids = draw(st.lists(st.integers(-(2**31), 2**31 - 1), min_size=num_tracks, max_size=num_tracks))
    types = draw(st.lists(st.integers(0, 4), min_size=num_tracks, max_size=num_tracks))
    tracks = Tracks(state, valid, ids, types)
    kinds = draw(st.lists(st.sampled_from(list(MapFeatureType)), max_size=6))
    lines, subtypes, speeds, interp, entry, exit_, ctrl = [], [], [], [], [], [], []
    id_list = st.lists(st.integers(-(2**63), 2**63 - 1), max_size=3)
    for kind in kinds:
        count = draw(st.integers(0, 1)) if kind == MapFeatureType.STOP_SIGN else draw(st.integers(0, 4))
        lines.append(np.array(draw(st.lists(f64, min_size=3 * count, max_size=3 * count))).reshape(count, 3))
        is_lane = kind == MapFeatureType.LANE
        subtypes.append({MapFeatureType.LANE: draw(st.integers(0, 3)), MapFeatureType.ROAD_LINE: draw(st.integers(0, 8)),
                         MapFeatureType.ROAD_EDGE: draw(st.integers(0, 2))}.get(kind, 0))
        speeds.append(draw(st.one_of(st.just(np.nan), f64)) if is_lane else np.nan)
        interp.append(draw(st.booleans()) if is_lane else False)
        entry.append(draw(id_list) if is_lane else [])
        exit_.append(draw(id_list) if is_lane else [])
        ctrl.append(draw(id_list) if kind == MapFeatureType.STOP_SIGN else [])
    map_features = MapFeatures.from_polylines(
        draw(st.lists(st.integers(-(2**63), 2**63 - 1), min_size=len(kinds), max_size=len(kinds))), kinds, lines,
        subtypes=subtypes, speed_limit_mph=speeds, interpolating=interp, entry_lanes=entry, exit_lanes=exit_,
        controlled_lanes=ctrl)
    num_rows = draw(st.integers(0, 5))
    steps = np.sort(np.array(draw(st.lists(st.integers(0, num_steps - 1), min_size=num_rows, max_size=num_rows)), np.int32))
    lights = TrafficLights(steps, draw(st.lists(st.integers(-(2**63), 2**63 - 1), min_size=num_rows, max_size=num_rows)),
                           draw(st.lists(st.integers(0, 8), min_size=num_rows, max_size=num_rows)),
                           np.array(draw(st.lists(f64, min_size=3 * num_rows, max_size=3 * num_rows))).reshape(-1, 3))
    ttp = draw(st.lists(st.integers(0, num_tracks - 1), max_size=3)) if num_tracks else []
    return Scene(
        scenario_id=draw(st.text(max_size=12)),
        timestamps=np.array(draw(st.lists(f64, min_size=num_steps, max_size=num_steps))),
        current_index=draw(st.integers(0, num_steps - 1)),
        tracks=tracks,
        sdc_index=draw(st.integers(-1, num_tracks - 1)),
        tracks_to_predict=ttp,
        predict_difficulty=draw(st.lists(st.integers(0, 2), min_size=len(ttp), max_size=len(ttp))),
        objects_of_interest=draw(st.lists(st.integers(-(2**31), 2**31 - 1), max_size=3)),
        map_features=map_features,
        traffic_lights=lights,
    )


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(scenes())
def test_round_trip_of_generated_scenes(scene: Scene) -> None:
    data = scene_to_scenario_bytes(scene)
    assert_scenes_equal(scene, scene_from_scenario_bytes(data))
    assert_scenes_equal(scene, scene_via_published_schema(data))


# --- tf.Example -----------------------------------------------------------------------------

def _raw(example: example_pb2.Example, key: str) -> np.ndarray:
    feature = example.features.feature[key]
    return np.array(getattr(feature, feature.WhichOneof("kind")).value)


def test_tf_example_sample(example_bytes: bytes) -> None:
    raw = example_pb2.Example.FromString(example_bytes)
    scene = scenes_from_tf_example_bytes(example_bytes)
    assert scene.scenario_id == "a3bb37c25ce56418"
    assert (scene.num_steps, scene.current_index) == (91, 10)
    valid = np.concatenate([_raw(raw, f"state/{p}/valid").reshape(128, -1) for p in ("past", "current", "future")], 1)
    ids = _raw(raw, "state/id")
    kept = np.flatnonzero(valid.any(1) | (ids != -1))
    assert scene.num_tracks == kept.size
    assert scene.tracks.valid.sum() == valid.sum()
    np.testing.assert_array_equal(scene.tracks.ids, ids[kept])
    np.testing.assert_array_equal(scene.tracks.field("x")[:, 10], _raw(raw, "state/current/x")[kept].astype(np.float64))
    np.testing.assert_array_equal(scene.tracks.field("heading")[:, 11:],
                                  _raw(raw, "state/future/bbox_yaw").reshape(128, 80)[kept].astype(np.float64))
    assert scene.sdc_index == int(np.flatnonzero(_raw(raw, "state/is_sdc")[kept])[0])
    np.testing.assert_array_equal(scene.tracks_to_predict, np.flatnonzero(_raw(raw, "state/tracks_to_predict")[kept]))
    np.testing.assert_array_equal(scene.objects_of_interest, ids[kept][_raw(raw, "state/objects_of_interest")[kept] > 0])
    np.testing.assert_allclose(scene.timestamps[:11], np.r_[_raw(raw, "traffic_light_state/past/timestamp_micros"),
                                                            _raw(raw, "traffic_light_state/current/timestamp_micros")] * 1e-6)
    rg_valid = _raw(raw, "roadgraph_samples/valid") > 0
    rg_type = _raw(raw, "roadgraph_samples/type")[rg_valid]
    rg_id = _raw(raw, "roadgraph_samples/id")[rg_valid]
    mf = scene.map_features
    assert mf.points.shape[0] == rg_valid.sum()
    assert mf.num_features == np.unique(rg_id).size
    assert mf.counts_by_type()["lane"] == np.unique(rg_id[(rg_type >= 1) & (rg_type <= 3)]).size
    assert mf.counts_by_type()["road_line"] == np.unique(rg_id[(rg_type >= 6) & (rg_type <= 13)]).size
    assert mf.counts_by_type()["road_edge"] == np.unique(rg_id[(rg_type >= 15) & (rg_type <= 16)]).size
    first = np.flatnonzero(rg_id == mf.ids[0])
    np.testing.assert_array_equal(mf.polyline(0), _raw(raw, "roadgraph_samples/xyz").reshape(-1, 3)[rg_valid][first])
    edge = np.flatnonzero(mf.types == MapFeatureType.ROAD_EDGE)[0]
    assert mf.subtypes[edge] == rg_type[rg_id == mf.ids[edge]][0] - 14
    tl_valid = sum(int((_raw(raw, f"traffic_light_state/{p}/valid") > 0).sum()) for p in ("past", "current", "future"))
    assert scene.traffic_lights.num_rows == tl_valid
    lights_at_current = scene.traffic_lights.step == 10
    np.testing.assert_array_equal(scene.traffic_lights.lane_id[lights_at_current],
                                  _raw(raw, "traffic_light_state/current/id")[_raw(raw, "traffic_light_state/current/valid") > 0])


def test_tf_example_drops_padding_agents(example_bytes: bytes) -> None:
    example = example_pb2.Example.FromString(example_bytes)
    features = example.features.feature
    pad = 3  # a tracks_to_predict agent in the sample; the later indices must shift down
    features["state/id"].float_list.value[pad] = -1.0
    for part in ("past", "current", "future"):
        values = features[f"state/{part}/valid"].int64_list.value
        steps = len(values) // 128
        for k in range(pad * steps, (pad + 1) * steps):
            values[k] = 0
    features["state/tracks_to_predict"].int64_list.value[pad] = 0
    scene = scenes_from_tf_example_bytes(example.SerializeToString())
    original = scenes_from_tf_example_bytes(example_bytes)
    assert scene.num_tracks == original.num_tracks - 1
    np.testing.assert_array_equal(scene.tracks.ids, np.delete(original.tracks.ids, pad))
    np.testing.assert_array_equal(scene.tracks_to_predict, [0, 1, 2, 3, 4, 5, 6])
    assert scene.sdc_index == original.sdc_index - 1


def test_tf_example_errors(example_bytes: bytes) -> None:
    with pytest.raises(ParseError, match="e.tfrecord"):
        scenes_from_tf_example_bytes(b"\x0a\x05\x0a\x03", path="e.tfrecord", record=0)
    example = example_pb2.Example.FromString(example_bytes)
    del example.features.feature["state/future/velocity_x"]
    with pytest.raises(SchemaError) as info:
        scenes_from_tf_example_bytes(example.SerializeToString(), path="e.tfrecord", record=2)
    assert info.value.field == "state/future/velocity_x" and info.value.record == 2


# --- generated code -------------------------------------------------------------------------

def test_generated_code_version_loads_with_runtime() -> None:
    runtime = tuple(int(x) for x in google.protobuf.__version__.split(".")[:3])
    for module in PROTO_DIR.glob("*_pb2.py"):
        gencode = re.search(r"Protobuf Python Version: (\d+)\.(\d+)\.(\d+)", module.read_text())
        version = tuple(int(x) for x in gencode.groups())
        assert version[0] == runtime[0] and version <= runtime, module.name


def test_generated_modules_match_proto_sources(tmp_path: Path) -> None:
    pytest.importorskip("grpc_tools")
    from google.protobuf import descriptor_pb2

    root = PROTO_DIR.parents[2]
    protos = sorted(str(p.relative_to(root)) for p in PROTO_DIR.glob("*.proto"))
    out = tmp_path / "set.pb"
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", "-I.", f"--descriptor_set_out={out}", *protos],
                   cwd=root, check=True)
    fresh = {f.name: f for f in descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file}

    def strip_json_names(messages) -> None:  # protoc adds them to descriptor sets, not to gencode
        for message in messages:
            for field in message.field:
                field.ClearField("json_name")
            strip_json_names(message.nested_type)

    for proto in fresh.values():
        strip_json_names(proto.message_type)
    modules = {m.DESCRIPTOR.name: m for m in (example_pb2, map_pb2, scenario_pb2, womd_wire_pb2)}
    assert set(fresh) == set(modules)
    for name, module in modules.items():
        assert descriptor_pb2.FileDescriptorProto.FromString(module.DESCRIPTOR.serialized_pb) == fresh[name], name
