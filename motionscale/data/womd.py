"""WOMD ``Scenario`` protobuf records <-> :class:`~motionscale.data.scene.Scene`.

The interchange format of the toolkit (docs/formats.md) is WOMD ``Scenario`` records in TFRecord files;
this module converts one record payload (the bytes inside a TFRecord frame) to a scene and back.
The round trip is lossless for every field the scene model holds: positions, timestamps, speed
limits and map points are doubles in WOMD and in the scene; box sizes, heading and velocity are
``float`` in WOMD, so a scene written here stores them rounded to float32 (values read from WOMD
already are float32 and come back bit-identical).

Speed: the record is parsed by the protobuf runtime against ``womd_wire.proto``, a
wire-compatible view of ``Scenario`` that leaves ObjectState, MapPoint and TrafficSignalLaneState
payloads as raw bytes; those are decoded in bulk with numpy by :mod:`motionscale.data.proto.wire`
(see there for the exact semantics). Tests check this path against the published schema.
"""

from __future__ import annotations

import os
from typing import Literal

import numpy as np
from google.protobuf.message import DecodeError

from motionscale.data.proto import map_pb2, womd_wire_pb2
from motionscale.data.proto.wire import Batch, decode, encode_fixed, sub_batch
from motionscale.data.scene import MapFeatures, MapFeatureType, Scene, Tracks, TrafficLights
from motionscale.errors import DataError, ParseError, SchemaError

# ObjectState field numbers in STATE_FIELDS order (x, y, z, length, width, height, heading, vx, vy).
_STATE_NUMBERS = (2, 3, 4, 5, 6, 7, 8, 9, 10)
_STATE_VALID = 11
_STATE_SCHEMA = {**{n: "double" if n <= 4 else "float" for n in _STATE_NUMBERS}, _STATE_VALID: "bool"}
_POINT_SCHEMA = {1: "double", 2: "double", 3: "double"}
_LANE_STATE_SCHEMA = {1: "varint", 2: "varint", 3: "message"}

# MapFeature oneof member -> (kind, name of the repeated MapPoint field inside it).
_FEATURE_KINDS = {
    "lane": (MapFeatureType.LANE, "polyline"),
    "road_line": (MapFeatureType.ROAD_LINE, "polyline"),
    "road_edge": (MapFeatureType.ROAD_EDGE, "polyline"),
    "stop_sign": (MapFeatureType.STOP_SIGN, None),
    "crosswalk": (MapFeatureType.CROSSWALK, "polygon"),
    "speed_bump": (MapFeatureType.SPEED_BUMP, "polygon"),
    "driveway": (MapFeatureType.DRIVEWAY, "polygon"),
}
_ONEOF_BY_KIND = {kind: name for name, (kind, _) in _FEATURE_KINDS.items()}
_SUBTYPED = (MapFeatureType.LANE, MapFeatureType.ROAD_LINE, MapFeatureType.ROAD_EDGE)
# Largest LaneType / RoadLineType / RoadEdgeType code, indexed by MapFeatureType (0 = no subtype).
_MAX_SUBTYPE = np.zeros(max(MapFeatureType) + 1, np.int64)
_MAX_SUBTYPE[[MapFeatureType.LANE, MapFeatureType.ROAD_LINE, MapFeatureType.ROAD_EDGE]] = (3, 8, 2)

_INT32 = (-(2**31), 2**31 - 1)


def _relocate(exc: DataError, path: str | os.PathLike | None, record: int | None) -> DataError:
    """The same error with the file and record filled in where the raiser did not know them."""
    return type(exc)(exc.message, path=exc.path if exc.path is not None else path,
                     record=exc.record if exc.record is not None else record,
                     offset=exc.offset, field=exc.field)


def _decode_points(batch: Batch) -> np.ndarray:
    """``[n, 3]`` x, y, z of a batch of MapPoint payloads."""
    fields = decode(batch, _POINT_SCHEMA, "MapPoint")
    return np.stack([fields[1][0], fields[2][0], fields[3][0]], axis=1)


def scene_from_scenario_bytes(data: bytes, *, path: str | os.PathLike | None = None,
                              record: int | None = None) -> Scene:
    """Convert one serialized WOMD ``Scenario`` to a :class:`Scene`.

    ``path`` / ``record`` only locate errors: a payload that does not decode raises
    :class:`ParseError`; a Scenario that decodes but is inconsistent (a track whose number of
    states differs from the number of timestamps, an index out of range, ...) raises
    :class:`SchemaError` naming the Scenario field. An absent ``sdc_track_index`` becomes -1;
    map features of a kind this schema does not know (a newer oneof member) are skipped.
    """
    try:
        message = womd_wire_pb2.Scenario.FromString(bytes(data))
    except DecodeError as exc:
        raise ParseError(f"payload is not a WOMD Scenario ({exc})", path=path, record=record) from None
    try:
        return _scene_from_message(message)
    except DataError as exc:
        raise _relocate(exc, path, record) from None


def _scene_from_message(message: womd_wire_pb2.Scenario) -> Scene:
    timestamps = np.array(message.timestamps_seconds, dtype=np.float64)
    num_steps = timestamps.shape[0]
    tracks = _tracks_from_message(message, num_steps)
    num_tracks = tracks.num_tracks
    current = message.current_time_index
    if num_steps and not 0 <= current < num_steps:
        raise SchemaError(f"{current} is outside 0..{num_steps - 1}", field="current_time_index")
    sdc = message.sdc_track_index if message.HasField("sdc_track_index") else -1
    if not -1 <= sdc < num_tracks:
        raise SchemaError(f"{sdc} is outside 0..{num_tracks - 1}", field="sdc_track_index")
    ttp = np.array([p.track_index for p in message.tracks_to_predict], dtype=np.int64)
    if ttp.size and (ttp.min() < 0 or ttp.max() >= num_tracks):
        bad = int(ttp[(ttp < 0) | (ttp >= num_tracks)][0])
        raise SchemaError(f"track_index {bad} is outside 0..{num_tracks - 1}", field="tracks_to_predict")
    if not isinstance(message.scenario_id, str):  # upb hands proto2 strings that are not UTF-8 over as bytes
        raise SchemaError("is not valid UTF-8", field="scenario_id")
    difficulty = np.array([p.difficulty for p in message.tracks_to_predict], dtype=np.int64)
    if difficulty.size and (difficulty.min() < 0 or difficulty.max() > 2):
        raise SchemaError("difficulty must be 0..2", field="tracks_to_predict.difficulty")
    return Scene(
        scenario_id=message.scenario_id,
        timestamps=timestamps,
        current_index=current,
        tracks=tracks,
        sdc_index=sdc,
        tracks_to_predict=ttp,
        predict_difficulty=difficulty.astype(np.int8),
        objects_of_interest=np.array(message.objects_of_interest, dtype=np.int64),
        map_features=_map_from_message(message),
        traffic_lights=_lights_from_message(message, num_steps),
        source="womd_scenario",
    )


def _tracks_from_message(message: womd_wire_pb2.Scenario, num_steps: int) -> Tracks:
    tracks = message.tracks
    payloads: list[bytes] = []
    for i, track in enumerate(tracks):
        states = track.states
        if len(states) != num_steps:
            raise SchemaError(f"{len(states)} states but {num_steps} timestamps", field=f"tracks[{i}].states")
        payloads.extend(states)
    fields = decode(Batch.from_payloads(payloads), _STATE_SCHEMA, "ObjectState")
    shape = (len(tracks), num_steps)
    state = np.empty(shape + (len(_STATE_NUMBERS),), np.float64)
    for column, number in enumerate(_STATE_NUMBERS):
        state[..., column] = fields[number][0].reshape(shape)
    object_type = np.array([t.object_type for t in tracks], dtype=np.int64)
    if object_type.size and (object_type.min() < 0 or object_type.max() > 4):
        raise SchemaError("object_type codes must be 0..4", field="tracks.object_type")
    return Tracks(state=state, valid=fields[_STATE_VALID][0].reshape(shape),
                  ids=np.array([t.id for t in tracks], dtype=np.int64), object_type=object_type)


def _map_from_message(message: womd_wire_pb2.Scenario) -> MapFeatures:
    ids, kinds, subtypes, counts, speeds, interpolating = [], [], [], [], [], []
    lists: dict[str, tuple[list[int], list[int]]] = {name: ([], []) for name in ("entry", "exit", "controlled")}
    payloads: list[bytes] = []
    for feature in message.map_features:
        member = feature.WhichOneof("feature_data")
        if member is None:
            continue
        kind, points_field = _FEATURE_KINDS[member]
        body = getattr(feature, member)
        speed, interp, subtype = np.nan, False, 0
        entry: list[int] = []
        exit_: list[int] = []
        controlled: list[int] = []
        if points_field is None:
            points = [body.position.SerializeToString()] if body.HasField("position") else []
            controlled = body.lane
        else:
            points = getattr(body, points_field)
        if kind in _SUBTYPED:
            subtype = body.type
        if kind == MapFeatureType.LANE:
            if body.HasField("speed_limit_mph"):
                speed = body.speed_limit_mph
            interp = body.interpolating
            entry, exit_ = body.entry_lanes, body.exit_lanes
        for name, values in (("entry", entry), ("exit", exit_), ("controlled", controlled)):
            lists[name][0].extend(values)
            lists[name][1].append(len(values))
        ids.append(feature.id)
        kinds.append(kind)
        subtypes.append(subtype)
        speeds.append(speed)
        interpolating.append(interp)
        counts.append(len(points))
        payloads.extend(points)
    subtype_array = np.array(subtypes, dtype=np.int64)
    _check_subtypes(subtype_array, np.array(kinds, np.int64), "map_features.type")

    def csr(counts_: list[int]) -> np.ndarray:
        offsets = np.zeros(len(counts_) + 1, np.int64)
        np.cumsum(counts_, out=offsets[1:])
        return offsets

    return MapFeatures(
        ids=np.array(ids, np.int64), types=np.array(kinds, np.int8), subtypes=subtype_array.astype(np.int8),
        points=_decode_points(Batch.from_payloads(payloads)), offsets=csr(counts),
        speed_limit_mph=np.array(speeds, np.float64), interpolating=np.array(interpolating, bool),
        entry_lanes=np.array(lists["entry"][0], np.int64), entry_lane_offsets=csr(lists["entry"][1]),
        exit_lanes=np.array(lists["exit"][0], np.int64), exit_lane_offsets=csr(lists["exit"][1]),
        controlled_lanes=np.array(lists["controlled"][0], np.int64),
        controlled_lane_offsets=csr(lists["controlled"][1]),
    )


def _lights_from_message(message: womd_wire_pb2.Scenario, num_steps: int) -> TrafficLights:
    states = message.dynamic_map_states
    if len(states) > num_steps:
        raise SchemaError(f"{len(states)} entries for {num_steps} timestamps", field="dynamic_map_states")
    payloads: list[bytes] = []
    counts = []
    for step_state in states:
        payloads.extend(step_state.lane_states)
        counts.append(len(step_state.lane_states))
    batch = Batch.from_payloads(payloads)
    fields = decode(batch, _LANE_STATE_SCHEMA, "TrafficSignalLaneState")
    lane_state = fields[2][0]
    if lane_state.size and (lane_state.min() < 0 or lane_state.max() > 8):
        raise SchemaError("lane state codes must be 0..8", field="dynamic_map_states.lane_states.state")
    spans, has_stop = fields[3]
    stop_point = np.zeros((batch.size, 3))
    stop_point[has_stop] = _decode_points(sub_batch(batch, spans, has_stop))
    return TrafficLights(step=np.repeat(np.arange(len(counts), dtype=np.int32), counts),
                         lane_id=fields[1][0], state=lane_state.astype(np.int8), stop_point=stop_point)


def _check_subtypes(subtypes: np.ndarray, kinds: np.ndarray, field: str) -> None:
    bad = np.flatnonzero((subtypes < 0) | (subtypes > _MAX_SUBTYPE[kinds]))
    if bad.size:
        raise SchemaError(f"type code {int(subtypes[bad[0]])} of map feature {int(bad[0])} is out of range for a "
                          f"{MapFeatureType(int(kinds[bad[0]])).name.lower()}", field=field)


def _check_int32(values: np.ndarray, field: str) -> None:
    if values.size and (values.min() < _INT32[0] or values.max() > _INT32[1]):
        raise SchemaError("does not fit the int32 WOMD field", field=field)


def _check_representable(features: MapFeatures) -> None:
    """Refuse map data that a Scenario cannot hold, rather than dropping it on write."""
    kinds = features.types
    lane = kinds == MapFeatureType.LANE
    per_feature = {
        "entry_lanes": np.diff(features.entry_lane_offsets) > 0,
        "exit_lanes": np.diff(features.exit_lane_offsets) > 0,
        "speed_limit_mph": ~np.isnan(features.speed_limit_mph),
        "interpolating": features.interpolating,
    }
    for name, used in per_feature.items():
        if np.any(used & ~lane):
            raise SchemaError(f"set on feature {int(np.flatnonzero(used & ~lane)[0])}, which is not a lane",
                              field=f"map_features.{name}")
    stop = kinds == MapFeatureType.STOP_SIGN
    if np.any((np.diff(features.controlled_lane_offsets) > 0) & ~stop):
        raise SchemaError("only stop signs control lanes", field="map_features.controlled_lanes")
    if np.any((np.diff(features.offsets) > 1) & stop):
        raise SchemaError("a stop sign has at most one point", field="map_features.points")
    _check_subtypes(features.subtypes.astype(np.int64), kinds.astype(np.int64), "map_features.subtypes")


def _encode_states(tracks: Tracks) -> list[bytes]:
    """ObjectState payloads, row-major over (track, step).

    An invalid state whose fields other than ``center_z`` are all +0.0 is written as just
    ``center_z`` and ``valid``, as Waymo's own files do; that reads back identically and keeps
    files with many unobserved steps ~30% smaller.
    """
    flat = tracks.state.reshape(-1, tracks.state.shape[-1])
    valid = tracks.valid.ravel()
    columns = [(number, "double" if number <= 4 else "float", flat[:, i]) for i, number in enumerate(_STATE_NUMBERS)]
    states = encode_fixed(columns + [(_STATE_VALID, "bool", valid)])
    z_column = _STATE_NUMBERS.index(4)
    others = [i for i in range(len(_STATE_NUMBERS)) if i != z_column]
    compact = np.flatnonzero(~valid & np.all(flat[:, others].view(np.uint64) == 0, axis=1))
    if compact.size:
        short = encode_fixed([(4, "double", flat[compact, z_column]), (_STATE_VALID, "bool", valid[compact])])
        for index, payload in zip(compact.tolist(), short):
            states[index] = payload
    return states


def scene_to_scenario_bytes(scene: Scene) -> bytes:
    """Serialize a :class:`Scene` as a WOMD ``Scenario`` (published field numbers and types).

    Every step of every track is written with all state fields (invalid steps whose other fields
    are zero with just ``center_z`` and ``valid``), one ``dynamic_map_states`` entry per step, and ``sdc_track_index`` unless it is -1. Box size,
    heading and velocity are stored as float32 (WOMD's type). Data a Scenario cannot represent
    (ids outside int32, entry lanes on a non-lane, two points for a stop sign, ...) raises
    :class:`SchemaError` naming the field instead of being dropped.
    """
    tracks = scene.tracks
    _check_int32(tracks.ids, "tracks.ids")
    _check_int32(scene.objects_of_interest, "objects_of_interest")
    features = scene.map_features
    _check_representable(features)
    message = womd_wire_pb2.Scenario(scenario_id=scene.scenario_id, current_time_index=scene.current_index)
    message.timestamps_seconds.extend(scene.timestamps.tolist())
    if scene.sdc_index >= 0:
        message.sdc_track_index = scene.sdc_index
    message.objects_of_interest.extend(scene.objects_of_interest.tolist())
    for index, difficulty in zip(scene.tracks_to_predict.tolist(), scene.predict_difficulty.tolist()):
        message.tracks_to_predict.add(track_index=index, difficulty=difficulty)

    states = _encode_states(tracks)
    steps = tracks.num_steps
    for i, (track_id, object_type) in enumerate(zip(tracks.ids.tolist(), tracks.object_type.tolist())):
        message.tracks.add(id=track_id, object_type=object_type).states.extend(states[i * steps:(i + 1) * steps])

    lights = scene.traffic_lights
    rows_per_step = np.bincount(lights.step, minlength=steps)
    row = 0
    for count in rows_per_step.tolist():
        entry = message.dynamic_map_states.add()
        for k in range(row, row + count):
            point = lights.stop_point[k]
            entry.lane_states.append(map_pb2.TrafficSignalLaneState(
                lane=int(lights.lane_id[k]), state=int(lights.state[k]),
                stop_point=map_pb2.MapPoint(x=point[0], y=point[1], z=point[2])).SerializeToString())
        row += count

    points = encode_fixed([(1, "double", features.points[:, 0]), (2, "double", features.points[:, 1]),
                           (3, "double", features.points[:, 2])])
    offsets = features.offsets.tolist()
    for i in range(features.num_features):
        kind = MapFeatureType(int(features.types[i]))
        feature = message.map_features.add(id=int(features.ids[i]))
        body = getattr(feature, _ONEOF_BY_KIND[kind])
        body.SetInParent()
        if kind == MapFeatureType.STOP_SIGN:
            body.lane.extend(features.lane_list("controlled_lanes", i).tolist())
            if offsets[i + 1] > offsets[i]:
                x, y, z = features.points[offsets[i]].tolist()
                body.position.x, body.position.y, body.position.z = x, y, z
            continue
        getattr(body, _FEATURE_KINDS[_ONEOF_BY_KIND[kind]][1]).extend(points[offsets[i]:offsets[i + 1]])
        if kind in _SUBTYPED:
            body.type = int(features.subtypes[i])
        if kind == MapFeatureType.LANE:
            speed = float(features.speed_limit_mph[i])
            if not np.isnan(speed):
                body.speed_limit_mph = speed
            body.interpolating = bool(features.interpolating[i])
            body.entry_lanes.extend(features.lane_list("entry_lanes", i).tolist())
            body.exit_lanes.extend(features.lane_list("exit_lanes", i).tolist())
    return message.SerializeToString()


Layout = Literal["scenario", "tf_example"]


def detect_layout(data: bytes, *, path: str | os.PathLike | None = None, record: int | None = None) -> Layout:
    """Tell which WOMD layout a TFRecord payload holds, from its first few bytes.

    A ``tf.Example`` is a single length-delimited field 1 (``features``) spanning the whole
    payload; a ``Scenario`` never starts that way (its field 1, ``timestamps_seconds``, is an
    unpacked double, and a packed one would span 8 bytes per step, not the record). Anything
    that starts like neither raises :class:`ParseError`.
    """
    head = bytes(data[:11])
    if not head:
        raise ParseError("empty payload", path=path, record=record)
    if head[0] == 0x0A:
        length, shift, i = 0, 0, 1
        while i < len(head) and shift < 64:
            length |= (head[i] & 0x7F) << shift
            shift += 7
            i += 1
            if head[i - 1] < 0x80:
                if i + length == len(data):
                    return "tf_example"
                break
    number, wire = head[0] >> 3, head[0] & 7
    # Published Scenario fields and their wire types (3, 12, 13 are fields motionscale skips).
    scenario_fields = {1: (1, 2), 2: (2,), 3: (2,), 4: (0, 2), 5: (2,), 6: (0,), 7: (2,), 8: (2,), 10: (0,),
                       11: (2,), 12: (2,), 13: (2,)}
    if wire in scenario_fields.get(number, ()):
        return "scenario"
    raise ParseError(f"payload starts with byte 0x{head[0]:02x}: neither a WOMD Scenario nor a tf.Example",
                     path=path, record=record)
