"""The map of a loaded SUMO network as WOMD-style map features, read through ``libsumo``.

- **lanes** (``LANE``): centre lines of every lane vehicles or bicycles may use, including the
  junction-internal connector lanes (``interpolating = True``, as WOMD marks lanes synthesised
  through intersections); speed limit in mph; entry / exit lanes from SUMO's connections.
  Sidewalks and walking areas are not lanes.
- **road lines** (``ROAD_LINE``): broken white dividers between lanes of one edge and a solid
  double yellow centre line between the two directions of a two-way street.
- **road edges** (``ROAD_EDGE``): the outer (right) boundary of each edge's carriageway (beyond
  the parked cars where the street has a parking area), and its left boundary on one-way edges.
- **crosswalks** (``CROSSWALK``): SUMO pedestrian crossings as polygons.
- **stop signs** (``STOP_SIGN``): one per lane whose connections carry SUMO's stop / all-way-stop
  rule, at the stop line (the lane end).

Polylines are resampled to :data:`POINT_SPACING` (SUMO stores straight lanes as two points).
Feature ids: lanes first (sorted by SUMO lane id), then the other kinds.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from motionscale.data.scene import LaneState, LaneType, MapFeatures, MapFeatureType, RoadEdgeType, RoadLineType
from motionscale.synth.demand import parking_depth

POINT_SPACING = 1.0  # metres between polyline points
MPH_PER_MPS = 3600.0 / 1609.344
FREEWAY_MIN_SPEED = 22.0  # m/s (~50 mph): faster lanes are typed FREEWAY

_CROSSING = re.compile(r"_c\d+$")
_WALKINGAREA = re.compile(r"_w\d+$")
_STOP_LINKS = frozenset("sw")  # SUMO link states: priority stop, all-way stop

# SUMO signal characters -> WOMD lane states. 'u' is red+yellow (about to turn green), 's' a
# green arrow that requires stopping first, 'o' blinking yellow (signal off), 'O' no signal.
_SIGNAL_STATES = {
    "r": LaneState.STOP, "u": LaneState.STOP, "s": LaneState.STOP,
    "y": LaneState.CAUTION, "Y": LaneState.CAUTION,
    "g": LaneState.GO, "G": LaneState.GO,
    "o": LaneState.FLASHING_CAUTION, "O": LaneState.UNKNOWN,
}
SIGNAL_CODE = np.zeros(256, np.int8)
for _char, _state in _SIGNAL_STATES.items():
    SIGNAL_CODE[ord(_char)] = _state
# When one lane has several signalled connections (e.g. straight and left), its state is the
# most permissive one: GO over CAUTION over STOP over the rest.
_PERMISSIVENESS = np.zeros(max(LaneState) + 1, np.int8)
_PERMISSIVENESS[[LaneState.STOP, LaneState.FLASHING_CAUTION, LaneState.CAUTION, LaneState.GO]] = [1, 2, 3, 4]


def resample_polyline(points: np.ndarray, spacing: float = POINT_SPACING) -> np.ndarray:
    """Points every ``spacing`` metres along ``points [P, 2]`` (both ends kept)."""
    points = np.asarray(points, dtype=np.float64)
    if points.shape[0] < 2:
        return points
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    if arc[-1] <= 0:
        return points[:1]
    n = max(int(np.ceil(arc[-1] / spacing)), 1) + 1
    s = np.linspace(0.0, arc[-1], n)
    return np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], axis=1)


def offset_polyline(points: np.ndarray, distance: float) -> np.ndarray:
    """``points [P, 2]`` shifted ``distance`` metres to the left of the direction of travel."""
    points = np.asarray(points, dtype=np.float64)
    seg = np.diff(points, axis=0)
    seg /= np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-9)[:, None]
    tangent = np.concatenate([seg[:1], seg[:-1] + seg[1:], seg[-1:]])
    tangent /= np.maximum(np.hypot(tangent[:, 0], tangent[:, 1]), 1e-9)[:, None]
    return points + distance * np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def select_features(features: MapFeatures, keep: np.ndarray) -> MapFeatures:
    """The features where ``keep [F]`` is true; lane lists are filtered to the kept ids."""
    keep = np.asarray(keep, dtype=bool)
    kept_ids = features.ids[keep]
    point_keep = keep[features.feature_index()]
    offsets = np.concatenate([[0], np.cumsum(np.diff(features.offsets)[keep])])
    new_index = np.cumsum(keep) - 1
    lists = {}
    for name in ("entry_lanes", "exit_lanes", "controlled_lanes"):
        values = getattr(features, name)
        old_offsets = getattr(features, name[:-1] + "_offsets")
        owner = np.repeat(np.arange(features.num_features), np.diff(old_offsets))
        mask = keep[owner] & np.isin(values, kept_ids)
        counts = np.bincount(new_index[owner[mask]], minlength=kept_ids.size)
        lists[name] = values[mask]
        lists[name[:-1] + "_offsets"] = np.concatenate([[0], np.cumsum(counts)])
    return MapFeatures(
        ids=kept_ids, types=features.types[keep], subtypes=features.subtypes[keep],
        points=features.points[point_keep], offsets=offsets,
        speed_limit_mph=features.speed_limit_mph[keep], interpolating=features.interpolating[keep],
        **lists,
    )


@dataclass(frozen=True, eq=False)
class RoadMap:
    """A network's map features plus what is needed to report its signals per step.

    ``signal_lanes [L]`` is the lane feature id of each signalled connection, in the order of the
    concatenated state strings of ``signal_ids``; ``signal_stop_points [L, 3]`` its stop line.
    """

    features: MapFeatures
    signal_ids: tuple[str, ...]
    signal_lanes: np.ndarray
    signal_stop_points: np.ndarray

    def lane_states(self, signal_chars: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-lane WOMD states from per-connection SUMO signal characters ``[T, L]`` (uint8).

        Returns ``(lane_ids [S], states [T, S] int8, stop_points [S, 3])``. Connections that
        start on no lane of the map (pedestrian crossings' signals) are left out.
        """
        used = self.signal_lanes > 0
        lanes, first, column = np.unique(self.signal_lanes[used], return_index=True, return_inverse=True)
        codes = SIGNAL_CODE[signal_chars[:, used]]
        rank = _PERMISSIVENESS[codes]
        best = np.zeros((codes.shape[0], lanes.size), np.int8)
        np.maximum.at(best.T, column, rank.T)
        states = np.zeros_like(best)
        for code in (LaneState.STOP, LaneState.FLASHING_CAUTION, LaneState.CAUTION, LaneState.GO):
            states[best == _PERMISSIVENESS[code]] = code
        return lanes, states, self.signal_stop_points[used][first]


def read_road_map(ls: ModuleType) -> RoadMap:
    """Read the map of the network loaded in ``libsumo`` (module ``ls``, after ``start``)."""
    lane_names = sorted(ls.lane.getIDList())
    edge_of = {name: ls.lane.getEdgeID(name) for name in lane_names}
    allowed = {name: ls.lane.getAllowed(name) for name in lane_names}
    drivable = [
        name for name in lane_names
        if not _CROSSING.search(edge_of[name]) and not _WALKINGAREA.search(edge_of[name])
        and tuple(allowed[name]) != ("pedestrian",)
    ]
    lane_id = {name: i + 1 for i, name in enumerate(drivable)}
    shapes = {name: np.asarray(ls.lane.getShape(name), dtype=np.float64) for name in lane_names}
    widths = {name: ls.lane.getWidth(name) for name in lane_names}

    ids, types, subtypes, lines, speeds, interp = [], [], [], [], [], []
    exits: dict[int, list[int]] = {i: [] for i in lane_id.values()}
    entries: dict[int, list[int]] = {i: [] for i in lane_id.values()}
    stop_lanes = []
    for name in drivable:
        fid = lane_id[name]
        speed = ls.lane.getMaxSpeed(name)
        only_bikes = tuple(allowed[name]) == ("bicycle",)
        ids.append(fid)
        types.append(MapFeatureType.LANE)
        subtypes.append(LaneType.BIKE_LANE if only_bikes else
                        LaneType.FREEWAY if speed >= FREEWAY_MIN_SPEED else LaneType.SURFACE_STREET)
        lines.append(resample_polyline(shapes[name]))
        speeds.append(speed * MPH_PER_MPS)
        interp.append(name.startswith(":"))
        for link in ls.lane.getLinks(name):
            target = link[4] or link[0]  # the junction-internal lane when there is one
            if target in lane_id:
                exits[fid].append(lane_id[target])
                entries[lane_id[target]].append(fid)
            if not name.startswith(":") and link[5] in _STOP_LINKS and fid not in stop_lanes:
                stop_lanes.append(fid)

    next_id = len(drivable) + 1
    extra: list[tuple[int, int, np.ndarray, list[int]]] = []  # (type, subtype, points, controlled)

    def add(kind: int, subtype: int, points: np.ndarray, controlled: list[int] | None = None) -> None:
        extra.append((kind, subtype, points, controlled or []))

    edges: dict[str, list[str]] = {}
    for name in drivable:
        if not name.startswith(":"):
            edges.setdefault(edge_of[name], []).append(name)
    ends = {edge: (ls.edge.getFromJunction(edge), ls.edge.getToJunction(edge)) for edge in edges}
    kerb_offset = {ls.parkingarea.getLaneID(area): parking_depth(area) for area in ls.parkingarea.getIDList()}
    two_way = {ends[e] for e in edges}
    for edge, names in sorted(edges.items()):
        names.sort(key=lambda n: int(n.rsplit("_", 1)[1]))
        for i, name in enumerate(names):
            centre, half = shapes[name], widths[name] / 2.0
            if i == 0:
                add(MapFeatureType.ROAD_EDGE, RoadEdgeType.BOUNDARY,
                    resample_polyline(offset_polyline(centre, -half - kerb_offset.get(name, 0.0))))
            if i < len(names) - 1:
                add(MapFeatureType.ROAD_LINE, RoadLineType.BROKEN_SINGLE_WHITE,
                    resample_polyline(offset_polyline(centre, half)))
            elif (ends[edge][1], ends[edge][0]) not in two_way:
                add(MapFeatureType.ROAD_EDGE, RoadEdgeType.BOUNDARY, resample_polyline(offset_polyline(centre, half)))
            elif ends[edge][0] < ends[edge][1]:  # draw the shared centre line once
                add(MapFeatureType.ROAD_LINE, RoadLineType.SOLID_DOUBLE_YELLOW,
                    resample_polyline(offset_polyline(centre, half)))
    for name in lane_names:
        if _CROSSING.search(edge_of[name]):
            centre, half = shapes[name], widths[name] / 2.0
            add(MapFeatureType.CROSSWALK, 0, np.concatenate([offset_polyline(centre, half),
                                                           offset_polyline(centre, -half)[::-1]]))
    for fid in stop_lanes:
        add(MapFeatureType.STOP_SIGN, 0, shapes[drivable[fid - 1]][-1:], [fid])

    controlled = [[] for _ in ids]
    for kind, subtype, points, ctrl in extra:
        ids.append(next_id)
        next_id += 1
        types.append(kind)
        subtypes.append(subtype)
        lines.append(points)
        speeds.append(np.nan)
        interp.append(False)
        controlled.append(ctrl)
    n_lanes = len(drivable)
    features = MapFeatures.from_polylines(
        ids, types, lines, subtypes=subtypes, speed_limit_mph=speeds, interpolating=interp,
        entry_lanes=[entries[i] for i in range(1, n_lanes + 1)] + [[] for _ in extra],
        exit_lanes=[exits[i] for i in range(1, n_lanes + 1)] + [[] for _ in extra],
        controlled_lanes=controlled,
    )

    signal_ids = tuple(sorted(ls.trafficlight.getIDList()))
    signal_lanes, stop_points = [], []
    for tls in signal_ids:
        for links in ls.trafficlight.getControlledLinks(tls):
            incoming = links[0][0] if links else ""
            signal_lanes.append(lane_id.get(incoming, 0))
            end = shapes[incoming][-1] if incoming in shapes else np.zeros(2)
            stop_points.append([end[0], end[1], 0.0])
    return RoadMap(features, signal_ids, np.asarray(signal_lanes, np.int64),
                   np.asarray(stop_points, np.float64).reshape(-1, 3))
