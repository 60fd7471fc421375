"""The scene model: one driving scenario as typed numpy arrays.

Every source (WOMD Scenario protobufs, WOMD tf.Example records, Argoverse 2, the SUMO engine) is
read into a :class:`Scene`, and everything downstream consumes only scenes. The containers are
frozen dataclasses of numpy arrays; their constructors check shapes and dtypes and name the field
that is wrong, so a malformed scene fails where it is built, not three stages later.

Conventions follow WOMD: positions in metres in a fixed world frame, headings in radians,
velocities in m/s, steps at a fixed rate (10 Hz for WOMD and Argoverse 2), object and map
feature codes as in ``scenario.proto`` / ``map.proto``. Ragged collections (polylines, lists of
lane ids) are stored flat with CSR offsets so they serialise and vectorise without Python loops.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from motionscale.errors import SchemaError


class ObjectType(enum.IntEnum):
    """WOMD ``Track.ObjectType`` codes."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


AGENT_GROUPS: tuple[str, ...] = ("av", "vehicle", "pedestrian", "cyclist")
"""The agent groups losses and metrics are reported for: the AV apart, then the other agents by
type. Agents of type UNSET / OTHER belong to none (group -1) and count only in totals."""

_GROUP_OF_TYPE = np.array([-1, 1, 2, 3, -1])


def agent_group(is_av, object_type):
    """Index into :data:`AGENT_GROUPS` per agent (-1: none) from the AV flag and WOMD object
    type; takes and returns numpy arrays or torch tensors alike."""
    if not isinstance(object_type, (np.ndarray, list, tuple, int)):  # a torch tensor: stay on its device
        import torch

        table = torch.as_tensor(_GROUP_OF_TYPE, device=object_type.device)
        code = object_type.long()
        group = torch.where((code >= 0) & (code < table.numel()), table[code.clamp(0, table.numel() - 1)], -1)
        return torch.where(is_av.bool(), 0, group)
    code = np.asarray(object_type, np.int64)
    inside = (code >= 0) & (code < _GROUP_OF_TYPE.size)
    group = np.where(inside, _GROUP_OF_TYPE[np.clip(code, 0, _GROUP_OF_TYPE.size - 1)], -1)
    return np.where(np.asarray(is_av, bool), 0, group)


class MapFeatureType(enum.IntEnum):
    """The kind of a map feature; the numbers are ours (WOMD uses a protobuf ``oneof``)."""

    LANE = 1
    ROAD_LINE = 2
    ROAD_EDGE = 3
    STOP_SIGN = 4
    CROSSWALK = 5
    SPEED_BUMP = 6
    DRIVEWAY = 7


class LaneType(enum.IntEnum):
    """WOMD ``LaneCenter.LaneType`` (the subtype of a LANE feature)."""

    UNDEFINED = 0
    FREEWAY = 1
    SURFACE_STREET = 2
    BIKE_LANE = 3


class RoadLineType(enum.IntEnum):
    """WOMD ``RoadLine.RoadLineType`` (the subtype of a ROAD_LINE feature)."""

    UNKNOWN = 0
    BROKEN_SINGLE_WHITE = 1
    SOLID_SINGLE_WHITE = 2
    SOLID_DOUBLE_WHITE = 3
    BROKEN_SINGLE_YELLOW = 4
    BROKEN_DOUBLE_YELLOW = 5
    SOLID_SINGLE_YELLOW = 6
    SOLID_DOUBLE_YELLOW = 7
    PASSING_DOUBLE_YELLOW = 8


class RoadEdgeType(enum.IntEnum):
    """WOMD ``RoadEdge.RoadEdgeType`` (the subtype of a ROAD_EDGE feature)."""

    UNKNOWN = 0
    BOUNDARY = 1
    MEDIAN = 2


class LaneState(enum.IntEnum):
    """WOMD ``TrafficSignalLaneState.State`` codes."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


STATE_FIELDS: tuple[str, ...] = (
    "x", "y", "z", "length", "width", "height", "heading", "vx", "vy",
)
"""Order of the last axis of :attr:`Tracks.state`."""

_STATE_INDEX = {name: i for i, name in enumerate(STATE_FIELDS)}


class State:
    """Named columns of :attr:`Tracks.state` (``state[..., State.VELOCITY]``), so that no code
    spells the field order as numbers."""

    XY = slice(0, 2)
    XYZ = slice(0, 3)
    BOX = slice(3, 6)
    """length, width, height"""
    HEADING = 6
    VELOCITY = slice(7, 9)


def _as_array(owner: str, name: str, value: Any, dtype: Any, ndim: int) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"cannot convert to {np.dtype(dtype)}: {exc}", field=f"{owner}.{name}") from None
    if array.ndim != ndim:
        raise SchemaError(
            f"expected {ndim} dimensions, got shape {array.shape}", field=f"{owner}.{name}"
        )
    return array


def _check_len(owner: str, name: str, array: np.ndarray, expected: int, what: str) -> None:
    if array.shape[0] != expected:
        raise SchemaError(
            f"length {array.shape[0]} does not match {what} ({expected})", field=f"{owner}.{name}"
        )


def _check_offsets(owner: str, name: str, offsets: np.ndarray, n_values: int) -> None:
    if offsets.shape[0] < 1 or offsets[0] != 0 or offsets[-1] != n_values or np.any(np.diff(offsets) < 0):
        raise SchemaError(
            f"CSR offsets must start at 0, be non-decreasing and end at {n_values}",
            field=f"{owner}.{name}",
        )


def _frozen_set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True, eq=False)
class Tracks:
    """Agent states over time.

    ``state`` is ``[A, T, 9]`` float64 in :data:`STATE_FIELDS` order (x, y, z, length, width,
    height, heading, vx, vy); ``valid`` is ``[A, T]`` bool; ``ids`` are the source's track ids and
    ``object_type`` the WOMD codes (:class:`ObjectType`). Values at invalid steps are meaningless
    (readers store them as given; builders may leave zeros).
    """

    state: np.ndarray
    valid: np.ndarray
    ids: np.ndarray
    object_type: np.ndarray

    def __post_init__(self) -> None:
        state = _as_array("tracks", "state", self.state, np.float64, 3)
        if state.shape[2] != len(STATE_FIELDS):
            raise SchemaError(
                f"last axis must hold {len(STATE_FIELDS)} fields {STATE_FIELDS}, got {state.shape[2]}",
                field="tracks.state",
            )
        valid = _as_array("tracks", "valid", self.valid, bool, 2)
        if valid.shape != state.shape[:2]:
            raise SchemaError(
                f"shape {valid.shape} does not match state {state.shape[:2]}", field="tracks.valid"
            )
        ids = _as_array("tracks", "ids", self.ids, np.int64, 1)
        object_type = _as_array("tracks", "object_type", self.object_type, np.int8, 1)
        _check_len("tracks", "ids", ids, state.shape[0], "the number of tracks")
        _check_len("tracks", "object_type", object_type, state.shape[0], "the number of tracks")
        if object_type.size and (object_type.min() < 0 or object_type.max() > max(ObjectType)):
            raise SchemaError("object type codes must be 0..4", field="tracks.object_type")
        for name, value in (("state", state), ("valid", valid), ("ids", ids), ("object_type", object_type)):
            _frozen_set(self, name, value)

    @property
    def num_tracks(self) -> int:
        """Number of tracks A."""
        return self.state.shape[0]

    @property
    def num_steps(self) -> int:
        """Number of time steps T."""
        return self.state.shape[1]

    def field(self, name: str) -> np.ndarray:
        """One state field as an ``[A, T]`` view, e.g. ``tracks.field("heading")``."""
        try:
            return self.state[..., _STATE_INDEX[name]]
        except KeyError:
            raise KeyError(f"unknown state field {name!r}; fields are {STATE_FIELDS}") from None

    @property
    def xy(self) -> np.ndarray:
        """Positions ``[A, T, 2]`` (view)."""
        return self.state[..., State.XY]

    @property
    def velocity(self) -> np.ndarray:
        """Velocities ``[A, T, 2]`` (view)."""
        return self.state[..., State.VELOCITY]

    def slice_time(self, start: int, stop: int) -> "Tracks":
        """The same tracks restricted to steps ``[start, stop)``."""
        return Tracks(self.state[:, start:stop].copy(), self.valid[:, start:stop].copy(), self.ids, self.object_type)

    def select(self, indices: np.ndarray) -> "Tracks":
        """The tracks at ``indices`` (in that order)."""
        indices = np.asarray(indices, dtype=np.int64)
        return Tracks(self.state[indices], self.valid[indices], self.ids[indices], self.object_type[indices])


@dataclass(frozen=True, eq=False)
class MapFeatures:
    """Static map features as polylines (or polygons, for crosswalks, speed bumps, driveways).

    Feature ``i`` has id ``ids[i]``, kind ``types[i]`` (:class:`MapFeatureType`), subtype
    ``subtypes[i]`` (:class:`LaneType`, :class:`RoadLineType` or :class:`RoadEdgeType`; 0 for the
    other kinds) and points ``points[offsets[i]:offsets[i+1]]`` (``[P, 3]`` float64 x, y, z; a stop
    sign is one point). Lanes also carry ``speed_limit_mph`` (NaN where unknown or not a lane),
    ``interpolating`` (WOMD's flag for lanes synthesised through intersections), entry and exit
    lanes (ids, CSR by ``entry_lane_offsets`` / ``exit_lane_offsets``); stop signs carry the ids of the lanes they control
    (CSR by ``controlled_lane_offsets``); these lists are empty for other features.
    """

    ids: np.ndarray
    types: np.ndarray
    subtypes: np.ndarray
    points: np.ndarray
    offsets: np.ndarray
    speed_limit_mph: np.ndarray
    interpolating: np.ndarray
    entry_lanes: np.ndarray
    entry_lane_offsets: np.ndarray
    exit_lanes: np.ndarray
    exit_lane_offsets: np.ndarray
    controlled_lanes: np.ndarray
    controlled_lane_offsets: np.ndarray

    def __post_init__(self) -> None:
        o = "map_features"
        ids = _as_array(o, "ids", self.ids, np.int64, 1)
        n = ids.shape[0]
        types = _as_array(o, "types", self.types, np.int8, 1)
        subtypes = _as_array(o, "subtypes", self.subtypes, np.int8, 1)
        raw_points = np.asarray(self.points)
        points = _as_array(o, "points", raw_points.reshape(0, 3) if raw_points.size == 0 else raw_points, np.float64, 2)
        if points.shape[1] != 3:
            raise SchemaError(f"points must be [P, 3], got {points.shape}", field=f"{o}.points")
        offsets = _as_array(o, "offsets", self.offsets, np.int64, 1)
        speed = _as_array(o, "speed_limit_mph", self.speed_limit_mph, np.float64, 1)
        interpolating = _as_array(o, "interpolating", self.interpolating, bool, 1)
        for name, arr in (("types", types), ("subtypes", subtypes), ("speed_limit_mph", speed), ("interpolating", interpolating)):
            _check_len(o, name, arr, n, "the number of features")
        _check_len(o, "offsets", offsets, n + 1, "the number of features + 1")
        _check_offsets(o, "offsets", offsets, points.shape[0])
        if types.size and (types.min() < 1 or types.max() > max(MapFeatureType)):
            raise SchemaError("map feature type codes must be 1..7", field=f"{o}.types")
        values = {"ids": ids, "types": types, "subtypes": subtypes, "points": points, "offsets": offsets,
                  "speed_limit_mph": speed, "interpolating": interpolating}
        for list_name in ("entry_lanes", "exit_lanes", "controlled_lanes"):
            offset_name = list_name[:-1] + "_offsets"
            lst = _as_array(o, list_name, getattr(self, list_name), np.int64, 1)
            lst_offsets = _as_array(o, offset_name, getattr(self, offset_name), np.int64, 1)
            _check_len(o, offset_name, lst_offsets, n + 1, "the number of features + 1")
            _check_offsets(o, offset_name, lst_offsets, lst.shape[0])
            values[list_name] = lst
            values[offset_name] = lst_offsets
        for name, value in values.items():
            _frozen_set(self, name, value)

    @classmethod
    def empty(cls) -> "MapFeatures":
        """A map with no features."""
        return cls.from_polylines([], [], [])

    @classmethod
    def from_polylines(
        cls,
        ids: list[int] | np.ndarray,
        types: list[int] | np.ndarray,
        polylines: list[np.ndarray],
        *,
        subtypes: list[int] | np.ndarray | None = None,
        speed_limit_mph: list[float] | np.ndarray | None = None,
        interpolating: list[bool] | np.ndarray | None = None,
        entry_lanes: list[list[int]] | None = None,
        exit_lanes: list[list[int]] | None = None,
        controlled_lanes: list[list[int]] | None = None,
    ) -> "MapFeatures":
        """Build from one ``[P_i, 2 or 3]`` array per feature (z = 0 where only x, y are given)."""
        n = len(ids)
        pts = []
        for i, line in enumerate(polylines):
            line = np.asarray(line, dtype=np.float64)
            if line.size == 0:
                line = line.reshape(0, 3)
            if line.ndim == 2 and line.shape[1] == 2:
                line = np.concatenate([line, np.zeros((line.shape[0], 1))], axis=1)
            if line.ndim != 2 or line.shape[1] != 3:
                raise SchemaError(f"polyline {i} must have 2 or 3 coordinates, got {line.shape}", field="map_features.points")
            pts.append(line)
        if len(pts) != n:
            raise SchemaError(f"{len(pts)} polylines for {n} ids", field="map_features.points")
        offsets = np.zeros(n + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([p.shape[0] for p in pts])

        def ragged(lists: list[list[int]] | None) -> tuple[np.ndarray, np.ndarray]:
            lists = lists if lists is not None else [[] for _ in range(n)]
            off = np.zeros(n + 1, dtype=np.int64)
            off[1:] = np.cumsum([len(x) for x in lists])
            flat = np.fromiter((v for x in lists for v in x), dtype=np.int64, count=int(off[-1]))
            return flat, off

        entry, entry_off = ragged(entry_lanes)
        exit_, exit_off = ragged(exit_lanes)
        ctrl, ctrl_off = ragged(controlled_lanes)
        return cls(
            ids=np.asarray(ids, dtype=np.int64),
            types=np.asarray(types, dtype=np.int8),
            subtypes=np.zeros(n, np.int8) if subtypes is None else np.asarray(subtypes, np.int8),
            points=np.concatenate(pts) if pts else np.zeros((0, 3)),
            offsets=offsets,
            speed_limit_mph=np.full(n, np.nan) if speed_limit_mph is None else np.asarray(speed_limit_mph, np.float64),
            interpolating=np.zeros(n, bool) if interpolating is None else np.asarray(interpolating, bool),
            entry_lanes=entry, entry_lane_offsets=entry_off,
            exit_lanes=exit_, exit_lane_offsets=exit_off,
            controlled_lanes=ctrl, controlled_lane_offsets=ctrl_off,
        )

    @property
    def num_features(self) -> int:
        """Number of features F."""
        return self.ids.shape[0]

    def polyline(self, i: int) -> np.ndarray:
        """Points ``[P_i, 3]`` of feature ``i`` (view)."""
        return self.points[self.offsets[i]:self.offsets[i + 1]]

    def feature_index(self) -> np.ndarray:
        """For each point, the index of the feature it belongs to (``[P]`` int64)."""
        return np.repeat(np.arange(self.num_features), np.diff(self.offsets))

    def lane_list(self, name: str, i: int) -> np.ndarray:
        """Feature ``i``'s ``entry_lanes``, ``exit_lanes`` or ``controlled_lanes`` ids."""
        values = getattr(self, name)
        offsets = getattr(self, name[:-1] + "_offsets")
        return values[offsets[i]:offsets[i + 1]]

    def counts_by_type(self) -> dict[str, int]:
        """Number of features of each :class:`MapFeatureType`, by lower-case name."""
        counts = np.bincount(self.types.astype(np.int64), minlength=len(MapFeatureType) + 1)
        return {t.name.lower(): int(counts[t]) for t in MapFeatureType}


@dataclass(frozen=True, eq=False)
class TrafficLights:
    """Traffic-signal lane states, one row per (step, controlled lane) observation.

    ``step[k]`` is the time-step index, ``lane_id[k]`` the controlled lane's map feature id,
    ``state[k]`` the :class:`LaneState` code and ``stop_point[k]`` the ``[3]`` stop-line point.
    Rows are sorted by step; a step may have none.
    """

    step: np.ndarray
    lane_id: np.ndarray
    state: np.ndarray
    stop_point: np.ndarray

    def __post_init__(self) -> None:
        o = "traffic_lights"
        step = _as_array(o, "step", self.step, np.int32, 1)
        lane_id = _as_array(o, "lane_id", self.lane_id, np.int64, 1)
        state = _as_array(o, "state", self.state, np.int8, 1)
        stop_point = _as_array(o, "stop_point", np.reshape(self.stop_point, (-1, 3)), np.float64, 2)
        for name, arr in (("lane_id", lane_id), ("state", state), ("stop_point", stop_point)):
            _check_len(o, name, arr, step.shape[0], "the number of rows")
        if step.size and np.any(np.diff(step) < 0):
            raise SchemaError("rows must be sorted by step", field=f"{o}.step")
        if state.size and (state.min() < 0 or state.max() > max(LaneState)):
            raise SchemaError("lane state codes must be 0..8", field=f"{o}.state")
        for name, value in (("step", step), ("lane_id", lane_id), ("state", state), ("stop_point", stop_point)):
            _frozen_set(self, name, value)

    @classmethod
    def empty(cls) -> "TrafficLights":
        """No traffic-light observations."""
        return cls(np.zeros(0, np.int32), np.zeros(0, np.int64), np.zeros(0, np.int8), np.zeros((0, 3)))

    @property
    def num_rows(self) -> int:
        """Number of (step, lane) observations."""
        return self.step.shape[0]

    def lane_ids(self) -> np.ndarray:
        """The distinct controlled lane ids, sorted."""
        return np.unique(self.lane_id)

    def slice_time(self, start: int, stop: int) -> "TrafficLights":
        """Rows with ``start <= step < stop``, steps renumbered from 0."""
        keep = (self.step >= start) & (self.step < stop)
        return TrafficLights(self.step[keep] - start, self.lane_id[keep], self.state[keep], self.stop_point[keep])

    def dense(self, num_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per-step arrays over the distinct lanes: ``(lane_ids [S], state [T, S], stop_point
        [T, S, 3], valid [T, S])``; missing observations are ``valid = False``, state UNKNOWN."""
        lanes, column = np.unique(self.lane_id, return_inverse=True)
        state = np.zeros((num_steps, lanes.size), np.int8)
        stop_point = np.zeros((num_steps, lanes.size, 3))
        valid = np.zeros((num_steps, lanes.size), bool)
        inside = (self.step >= 0) & (self.step < num_steps)
        rows, cols = self.step[inside], column[inside]
        state[rows, cols] = self.state[inside]
        stop_point[rows, cols] = self.stop_point[inside]
        valid[rows, cols] = True
        return lanes, state, stop_point, valid


ROUTE_SOURCES: tuple[str, ...] = ("lanes", "path")
"""Where a :class:`Route` came from: the map lanes the AV's logged track follows (logged stretches
no lane matches are kept as driven), or the logged path alone when too few of its points match a
lane (see :mod:`motionscale.data.route`)."""


@dataclass(frozen=True, eq=False)
class Route:
    """The AV's planned path, fixed for the scene: ``points [P, 3]`` world-frame polyline in
    driving order (P >= 2), the ``source`` it was derived from (:data:`ROUTE_SOURCES`) and the
    ids of the lanes it runs along, in order (empty for ``path``)."""

    points: np.ndarray
    source: str
    lane_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        points = _as_array("route", "points", self.points, np.float64, 2)
        if points.shape[0] < 2 or points.shape[1] != 3 or not np.isfinite(points).all():
            raise SchemaError(f"must be [P >= 2, 3] finite, got shape {points.shape}", field="route.points")
        if self.source not in ROUTE_SOURCES:
            raise SchemaError(f"must be one of {ROUTE_SOURCES}, got {self.source!r}", field="route.source")
        _frozen_set(self, "points", points)
        _frozen_set(self, "lane_ids", _as_array("route", "lane_ids", self.lane_ids, np.int64, 1))


@dataclass(frozen=True, eq=False)
class Scene:
    """One driving scenario.

    ``timestamps`` are seconds ``[T]``; ``current_index`` is the step that separates history
    (``<= current_index``) from the future; ``sdc_index`` is the index of the autonomous vehicle's
    track; ``tracks_to_predict`` holds track *indices* with a per-entry WOMD difficulty
    (``predict_difficulty``, 0 where unknown); ``objects_of_interest`` holds track *ids*, as in
    WOMD. ``source`` names the format the scene was read from (informational only). ``route``
    is the AV's planned path when one was attached (:func:`motionscale.data.route.with_route`:
    derived once from the log, it stays when a simulator later rewrites the AV's track); no
    reader sets it.
    """

    scenario_id: str
    timestamps: np.ndarray
    current_index: int
    tracks: Tracks
    sdc_index: int
    tracks_to_predict: np.ndarray
    map_features: MapFeatures = field(default_factory=MapFeatures.empty)
    traffic_lights: TrafficLights = field(default_factory=TrafficLights.empty)
    predict_difficulty: np.ndarray | None = None
    objects_of_interest: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    source: str = ""
    route: Route | None = None

    def __post_init__(self) -> None:
        o = "scene"
        if not isinstance(self.scenario_id, str):
            raise SchemaError(f"must be a string, got {type(self.scenario_id).__name__}", field=f"{o}.scenario_id")
        if not isinstance(self.tracks, Tracks):
            raise SchemaError("must be a Tracks", field=f"{o}.tracks")
        timestamps = _as_array(o, "timestamps", self.timestamps, np.float64, 1)
        _check_len(o, "timestamps", timestamps, self.tracks.num_steps, "the number of track steps")
        n_tracks, n_steps = self.tracks.num_tracks, self.tracks.num_steps
        current = int(self.current_index)
        if not 0 <= current < max(n_steps, 1):
            raise SchemaError(f"{current} is outside 0..{n_steps - 1}", field=f"{o}.current_index")
        sdc = int(self.sdc_index)
        if not -1 <= sdc < n_tracks:
            raise SchemaError(f"{sdc} is outside -1..{n_tracks - 1}", field=f"{o}.sdc_index")
        ttp = _as_array(o, "tracks_to_predict", self.tracks_to_predict, np.int64, 1)
        if ttp.size and (ttp.min() < 0 or ttp.max() >= n_tracks):
            raise SchemaError(f"indices must be in 0..{n_tracks - 1}", field=f"{o}.tracks_to_predict")
        difficulty = (
            np.zeros(ttp.shape[0], np.int8)
            if self.predict_difficulty is None
            else _as_array(o, "predict_difficulty", self.predict_difficulty, np.int8, 1)
        )
        _check_len(o, "predict_difficulty", difficulty, ttp.shape[0], "tracks_to_predict")
        ooi = _as_array(o, "objects_of_interest", self.objects_of_interest, np.int64, 1)
        if not isinstance(self.map_features, MapFeatures):
            raise SchemaError("must be a MapFeatures", field=f"{o}.map_features")
        if not isinstance(self.traffic_lights, TrafficLights):
            raise SchemaError("must be a TrafficLights", field=f"{o}.traffic_lights")
        if self.route is not None and not isinstance(self.route, Route):
            raise SchemaError("must be a Route or None", field=f"{o}.route")
        tl = self.traffic_lights
        if tl.num_rows and (tl.step.min() < 0 or tl.step.max() >= n_steps):
            raise SchemaError(f"steps must be in 0..{n_steps - 1}", field="traffic_lights.step")
        for name, value in (("timestamps", timestamps), ("current_index", current), ("sdc_index", sdc),
                            ("tracks_to_predict", ttp), ("predict_difficulty", difficulty),
                            ("objects_of_interest", ooi)):
            _frozen_set(self, name, value)

    @property
    def num_tracks(self) -> int:
        """Number of tracks A."""
        return self.tracks.num_tracks

    @property
    def num_steps(self) -> int:
        """Number of time steps T."""
        return self.tracks.num_steps

    def slice_time(self, start: int, stop: int, current_index: int | None = None) -> "Scene":
        """The scene restricted to steps ``[start, stop)``.

        ``current_index`` is the new current step relative to ``start`` (default: the old one
        shifted, clipped into the window). Tracks keep their indices, so ``sdc_index`` and
        ``tracks_to_predict`` stay valid; a track may have no valid step in the window.
        """
        start, stop = int(start), int(stop)
        if not 0 <= start < stop <= self.num_steps:
            raise ValueError(f"slice [{start}, {stop}) is not inside 0..{self.num_steps}")
        if current_index is None:
            current_index = min(max(self.current_index - start, 0), stop - start - 1)
        if not 0 <= current_index < stop - start:
            raise ValueError(f"current_index {current_index} is outside the window of {stop - start} steps")
        return dataclasses.replace(
            self,
            timestamps=self.timestamps[start:stop].copy(),
            current_index=current_index,
            tracks=self.tracks.slice_time(start, stop),
            traffic_lights=self.traffic_lights.slice_time(start, stop),
        )

    def object_type_counts(self) -> dict[str, int]:
        """Number of tracks of each :class:`ObjectType`, by lower-case name."""
        counts = np.bincount(self.tracks.object_type.astype(np.int64), minlength=len(ObjectType))
        return {t.name.lower(): int(counts[t]) for t in ObjectType}
