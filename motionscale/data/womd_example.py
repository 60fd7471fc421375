"""WOMD ``tf.Example`` motion records -> :class:`~motionscale.data.scene.Scene`.

The tf.Example layout of WOMD is a flat map of fixed-size tensors: ``state/{past,current,future}/*``
are ``[agents, steps]`` (128 agents x 10 / 1 / 80 steps), ``roadgraph_samples/*`` are sampled map
points with a per-point feature id and type code, and ``traffic_light_state/*/*`` are
``[steps, lights]``. This module regroups them into a scene: agents that are padding (valid at no
step and id -1) are dropped; roadgraph points are grouped into one map feature per (id, kind) in
order of first appearance; every valid traffic-light entry becomes one row.

Information the layout does not carry stays at the scene defaults: lane speed limits (NaN),
``interpolating``, entry/exit lanes and stop-sign lanes (empty). ``vel_yaw``, ``speed`` and the
roadgraph ``dir`` are derived quantities and are not kept. Roadgraph code 20 (driveway, in newer
WOMD releases) becomes a DRIVEWAY feature; points with any other code outside the table
(unknown -1, reserved 0/4/5/14) are dropped.
"""

from __future__ import annotations

import os

import numpy as np
from google.protobuf.message import DecodeError

from motionscale.data.proto import example_pb2
from motionscale.data.scene import MapFeatures, MapFeatureType, Scene, Tracks, TrafficLights
from motionscale.errors import ParseError, SchemaError

_PARTS = ("past", "current", "future")
# tf.Example per-agent feature -> column of Tracks.state.
_STATE_KEYS = ("x", "y", "z", "length", "width", "height", "bbox_yaw", "velocity_x", "velocity_y")
_DEFAULT_STEP_SECONDS = 0.1


def _roadgraph_code_table() -> tuple[np.ndarray, np.ndarray]:
    """Roadgraph type code (0..20) -> (MapFeatureType or 0 = drop, subtype)."""
    kind = np.zeros(21, np.int8)
    subtype = np.zeros(21, np.int8)
    for code, lane_type in ((1, 1), (2, 2), (3, 3)):
        kind[code], subtype[code] = MapFeatureType.LANE, lane_type
    for code in range(6, 14):
        kind[code], subtype[code] = MapFeatureType.ROAD_LINE, code - 5
    for code in (15, 16):
        kind[code], subtype[code] = MapFeatureType.ROAD_EDGE, code - 14
    kind[17], kind[18], kind[19], kind[20] = (MapFeatureType.STOP_SIGN, MapFeatureType.CROSSWALK,
                                              MapFeatureType.SPEED_BUMP, MapFeatureType.DRIVEWAY)
    return kind, subtype


_CODE_KIND, _CODE_SUBTYPE = _roadgraph_code_table()


class _Features:
    """Typed, shape-checked access to the ``feature`` map of one tf.Example."""

    def __init__(self, example: example_pb2.Example) -> None:
        self._map = example.features.feature

    def __contains__(self, key: str) -> bool:
        return key in self._map

    def get(self, key: str, dtype: type, size: int | None = None) -> np.ndarray:
        """The values of ``key`` as a flat array (SchemaError if missing or of the wrong size)."""
        if key not in self._map:
            raise SchemaError("missing from the tf.Example", field=key)
        feature = self._map[key]
        kind = feature.WhichOneof("kind")
        if kind not in ("float_list", "int64_list"):
            raise SchemaError(f"expected a float or int64 list, got {kind}", field=key)
        values = np.array(getattr(feature, kind).value, dtype=dtype)
        if size is not None and values.shape[0] != size:
            raise SchemaError(f"has {values.shape[0]} values, expected {size}", field=key)
        return values

    def text(self, key: str) -> str:
        """The first bytes value of ``key`` decoded as UTF-8 ("" if absent)."""
        if key not in self._map or not self._map[key].bytes_list.value:
            return ""
        return self._map[key].bytes_list.value[0].decode("utf-8", errors="replace")


def scenes_from_tf_example_bytes(data: bytes, *, path: str | os.PathLike | None = None,
                                 record: int | None = None) -> Scene:
    """Convert one serialized WOMD ``tf.Example`` motion record to a :class:`Scene`.

    Steps are past + current + future (91 for WOMD) with ``current_index`` = number of past
    steps; timestamps come from ``state/*/timestamp_micros`` where every step has a valid agent,
    else a 10 Hz grid from 0. ``path`` / ``record`` locate errors: an undecodable payload raises
    :class:`ParseError`, a missing or mis-sized feature :class:`SchemaError` naming its key.
    """
    try:
        example = example_pb2.Example.FromString(bytes(data))
    except DecodeError as exc:
        raise ParseError(f"payload is not a tf.Example ({exc})", path=path, record=record) from None
    try:
        return _scene_from_features(_Features(example))
    except SchemaError as exc:
        raise SchemaError(exc.message, path=path, record=record, field=exc.field) from None


def _agent_tracks(features: _Features) -> tuple[Tracks, np.ndarray, np.ndarray, list[int]]:
    """The non-padding agents' tracks plus (timestamps [T], their agent indices, steps per part)."""
    ids = features.get("state/id", np.float64)
    num_agents = ids.shape[0]
    per_part = []
    for part in _PARTS:
        length = features.get(f"state/{part}/x", np.float32).shape[0]
        if length % max(num_agents, 1):
            raise SchemaError(f"{length} values is not a multiple of {num_agents} agents", field=f"state/{part}/x")
        per_part.append(length // max(num_agents, 1))
    state = np.concatenate([
        np.stack([features.get(f"state/{part}/{key}", np.float32, num_agents * steps).reshape(num_agents, steps)
                  for key in _STATE_KEYS], axis=-1)
        for part, steps in zip(_PARTS, per_part)], axis=1).astype(np.float64)
    valid = np.concatenate([features.get(f"state/{part}/valid", np.int64, num_agents * steps).reshape(num_agents, steps)
                            for part, steps in zip(_PARTS, per_part)], axis=1) > 0
    keep = np.flatnonzero(valid.any(axis=1) | (ids != -1))
    object_type = features.get("state/type", np.float64, num_agents)
    tracks = Tracks(state=state[keep], valid=valid[keep], ids=ids[keep].astype(np.int64),
                    object_type=object_type[keep].astype(np.int64))
    return tracks, _timestamps(features, valid, num_agents, per_part), keep, per_part


def _timestamps(features: _Features, valid: np.ndarray, num_agents: int, per_part: list[int]) -> np.ndarray:
    num_steps = sum(per_part)
    keys = [f"state/{part}/timestamp_micros" for part in _PARTS]
    if all(key in features for key in keys):
        micros = np.concatenate([features.get(key, np.int64, num_agents * steps).reshape(num_agents, steps)
                                 for key, steps in zip(keys, per_part)], axis=1)
        observed = valid.any(axis=0)
        if observed.all():
            return np.where(valid, micros, np.iinfo(np.int64).min).max(axis=0) * 1e-6
    return np.arange(num_steps) * _DEFAULT_STEP_SECONDS


def _roadgraph(features: _Features) -> MapFeatures:
    ids = features.get("roadgraph_samples/id", np.int64)
    n = ids.shape[0]
    xyz = features.get("roadgraph_samples/xyz", np.float32, 3 * n).reshape(n, 3).astype(np.float64)
    codes = features.get("roadgraph_samples/type", np.int64, n)
    valid = features.get("roadgraph_samples/valid", np.int64, n) > 0
    in_table = (codes >= 0) & (codes < _CODE_KIND.shape[0])
    kinds = np.where(in_table, _CODE_KIND[np.clip(codes, 0, _CODE_KIND.shape[0] - 1)], 0)
    keep = np.flatnonzero(valid & (kinds > 0))
    ids, kinds, codes, xyz = ids[keep], kinds[keep], codes[keep], xyz[keep]
    # One feature per (id, kind), numbered by first appearance; points keep their sample order.
    keys = np.stack([ids, kinds.astype(np.int64)], axis=1)
    _, first, group = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    rank = np.empty(first.shape[0], np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.shape[0])
    feature_of_point = rank[group.ravel()]
    order = np.argsort(feature_of_point, kind="stable")
    starts = np.sort(first)
    num_features = starts.shape[0]
    offsets = np.zeros(num_features + 1, np.int64)
    np.cumsum(np.bincount(feature_of_point, minlength=num_features), out=offsets[1:])
    empty = np.zeros(num_features + 1, np.int64)
    return MapFeatures(
        ids=ids[starts], types=kinds[starts], subtypes=_CODE_SUBTYPE[codes[starts]], points=xyz[order],
        offsets=offsets, speed_limit_mph=np.full(num_features, np.nan), interpolating=np.zeros(num_features, bool),
        entry_lanes=np.zeros(0, np.int64), entry_lane_offsets=empty,
        exit_lanes=np.zeros(0, np.int64), exit_lane_offsets=empty.copy(),
        controlled_lanes=np.zeros(0, np.int64), controlled_lane_offsets=empty.copy(),
    )


def _traffic_lights(features: _Features, per_part: list[int]) -> TrafficLights:
    if not all(f"traffic_light_state/{part}/state" in features for part in _PARTS):
        return TrafficLights.empty()
    columns: dict[str, list[np.ndarray]] = {name: [] for name in ("state", "x", "y", "z", "id", "valid")}
    num_lights = None
    for part, steps in zip(_PARTS, per_part):
        size = features.get(f"traffic_light_state/{part}/state", np.int64).shape[0]
        if steps and size % steps:
            raise SchemaError(f"{size} values is not a multiple of {steps} steps", field=f"traffic_light_state/{part}/state")
        lights = size // steps if steps else 0
        if num_lights is not None and lights != num_lights:
            raise SchemaError(f"{lights} lights per step, expected {num_lights}", field=f"traffic_light_state/{part}/state")
        num_lights = lights
        for name in columns:
            dtype = np.float64 if name in ("x", "y", "z") else np.int64
            columns[name].append(features.get(f"traffic_light_state/{part}/{name}", dtype, size))
    flat = {name: np.concatenate(values) for name, values in columns.items()}
    rows = np.flatnonzero(flat["valid"] > 0)
    return TrafficLights(
        step=(rows // max(num_lights or 1, 1)).astype(np.int32), lane_id=flat["id"][rows],
        state=flat["state"][rows], stop_point=np.stack([flat["x"][rows], flat["y"][rows], flat["z"][rows]], axis=1),
    )


def _scene_from_features(features: _Features) -> Scene:
    tracks, timestamps, keep, per_part = _agent_tracks(features)
    num_agents = features.get("state/id", np.float64).shape[0]
    is_sdc = np.flatnonzero(features.get("state/is_sdc", np.int64, num_agents)[keep] > 0)
    if is_sdc.size > 1:
        raise SchemaError(f"{is_sdc.size} agents are marked as the SDC", field="state/is_sdc")
    predict = np.flatnonzero(features.get("state/tracks_to_predict", np.int64, num_agents)[keep] > 0)
    difficulty = (features.get("state/difficulty_level", np.int64, num_agents)[keep][predict]
                  if "state/difficulty_level" in features else np.zeros(predict.shape[0], np.int64))
    interest = features.get("state/objects_of_interest", np.int64, num_agents)[keep] > 0
    return Scene(
        scenario_id=features.text("scenario/id"),
        timestamps=timestamps,
        current_index=per_part[0],
        tracks=tracks,
        sdc_index=int(is_sdc[0]) if is_sdc.size else -1,
        tracks_to_predict=predict,
        predict_difficulty=difficulty,
        objects_of_interest=tracks.ids[interest],
        map_features=_roadgraph(features),
        traffic_lights=_traffic_lights(features, per_part),
        source="womd_tf_example",
    )
