"""The AV's planned route: a world-frame polyline derived once per scene from its log.

The report conditions the planner on "a coarse definition of the path the AV is expected to
follow", drawn like the roadgraph. Here it is derived from what the log shows the AV doing, the
same way for every source (WOMD, Argoverse 2, SUMO scenes read back from their Scenario
records; the SUMO engine's own route is not stored, so SUMO scenes take the map-lane rule too):

1. the AV's logged positions over all its valid steps, thinned to one every
   :attr:`RouteConfig.spacing_m` of travel;
2. each position is matched to the nearest lane centre within :attr:`RouteConfig.max_lateral_m`
   whose direction there is within :attr:`RouteConfig.max_heading_rad` of the AV's heading; the lane
   already followed is kept while it still matches (no flicker between overlapping lanes), and a
   successor of it (the map's ``exit_lanes``) is preferred over any other lane when it leaves;
3. consecutive matches on one lane form a run; a run continues to the end of its lane and the
   next from its start where the next lane is a successor, otherwise (a lane change) each is
   cut at the positions matched; logged stretches without a lane match are kept as driven;
4. past the log the route follows lane successors (at each lane end the one that turns least),
   then a straight line along the last direction, until it reaches
   ``max(min_ahead_m, horizon_s x the AV's top logged speed)`` ahead of the AV's position at the
   scene's current step — so a planner driven for ``horizon_s`` in closed loop still has a route.

If fewer than :attr:`RouteConfig.min_matched` of the positions match a lane, the route is the
logged path itself (source ``path``), extended straight. The result is a
:class:`~motionscale.data.scene.Route`: a fixed property of the scene. :func:`with_route` attaches
it, so a simulator that later overwrites the AV's track keeps the route of the original log;
:func:`route_of` is what the ``route`` input modality reads.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from motionscale.data.scene import LaneType, MapFeatureType, Route, Scene, State
from motionscale.errors import ConfigError


@dataclass(frozen=True)
class RouteConfig:
    """How a route is derived from a scene (module docstring)."""

    max_lateral_m: float = 2.0
    """A logged position matches a lane centre no farther than this (half a 4 m lane)."""
    max_heading_rad: float = math.pi / 4
    """... whose direction there differs from the AV's heading by at most this."""
    min_matched: float = 0.5
    """Below this share of matched positions the logged path is the route (source ``path``)."""
    spacing_m: float = 1.0
    """Logged positions closer than this to the previous kept one are dropped (a stopped AV)."""
    horizon_s: float = 30.0
    """The route reaches this many seconds at the AV's top logged speed past its current position."""
    min_ahead_m: float = 50.0
    """... and at least this many metres."""

    def __post_init__(self) -> None:
        for name in ("max_lateral_m", "max_heading_rad", "spacing_m", "horizon_s", "min_ahead_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"route.{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.min_matched <= 1:
            raise ConfigError(f"route.min_matched must be in [0, 1], got {self.min_matched}")


_CHUNK = 64

MAX_EXTENSION_LANES = 200
"""Lanes followed past the log at most (a guard against a successor cycle shorter than the route)."""


def route_of(scene: Scene, config: RouteConfig = RouteConfig()) -> Route:
    """The scene's attached route, else the one derived from its log (:func:`scene_route`)."""
    return scene.route if scene.route is not None else scene_route(scene, config)


def with_route(scene: Scene, config: RouteConfig = RouteConfig()) -> Scene:
    """``scene`` with its route attached (derived now unless one is attached already): call this
    on the original log before changing the AV's track, and the route stays the log's."""
    return scene if scene.route is not None else dataclasses.replace(scene, route=scene_route(scene, config))


@dataclass(frozen=True)
class _Lanes:
    """The lane centres of a map as one flat array of segments."""

    feature: np.ndarray  # [L] map feature index of each lane
    start: np.ndarray  # [S, 2] segment starts
    chord: np.ndarray  # [S, 2] segment end - start
    lane: np.ndarray  # [S] lane (0..L-1) of each segment
    base: np.ndarray  # [S] arc length of the segment start along its lane
    first: np.ndarray  # [L + 1] CSR of segments per lane


def _lanes(scene: Scene) -> _Lanes:
    mf = scene.map_features
    counts = np.diff(mf.offsets)
    keep = np.flatnonzero((mf.types == MapFeatureType.LANE) & (mf.subtypes != LaneType.BIKE_LANE) & (counts >= 2))
    starts, chords, lanes, bases, first = [], [], [], [], [0]
    for k, i in enumerate(keep):
        xy = mf.polyline(int(i))[:, :2]
        chord = np.diff(xy, axis=0)
        starts.append(xy[:-1])
        chords.append(chord)
        lanes.append(np.full(chord.shape[0], k))
        bases.append(np.concatenate([[0.0], np.cumsum(np.hypot(*chord.T))[:-1]]))
        first.append(first[-1] + chord.shape[0])
    if not starts:
        empty = np.zeros((0, 2))
        return _Lanes(keep, empty, empty, np.zeros(0, np.int64), np.zeros(0), np.zeros(1, np.int64))
    return _Lanes(keep, np.concatenate(starts), np.concatenate(chords), np.concatenate(lanes),
                  np.concatenate(bases), np.asarray(first, np.int64))


def _logged_path(scene: Scene, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The AV's valid ``xyz [Q, 3]``, ``heading [Q]`` and scene ``step [Q]``, thinned by ``spacing``."""
    av = scene.sdc_index
    steps = np.flatnonzero(scene.tracks.valid[av])
    state = scene.tracks.state[av, steps]
    kept, last = [], None
    for k, xy in enumerate(state[:, State.XY]):
        if last is None or np.hypot(*(xy - last)) >= spacing:
            kept.append(k)
            last = xy
    kept = np.asarray(kept, np.int64)
    return state[kept, State.XYZ], state[kept, State.HEADING], steps[kept]


def _match(lanes: _Lanes, xy: np.ndarray, heading: np.ndarray, config: RouteConfig,
           successors: list[set[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Per logged position, its lane (-1: none) and arc length along that lane (step 2)."""
    q = xy.shape[0]
    n_lanes = lanes.feature.size
    if n_lanes == 0:
        return np.full(q, -1), np.zeros(q)
    best = np.full((q, n_lanes), np.inf)  # distance to each lane's nearest matching segment
    arc_best = np.zeros((q, n_lanes))  # arc length of the foot point there
    length2 = np.maximum((lanes.chord**2).sum(axis=1), 1e-12)
    direction = np.arctan2(lanes.chord[:, 1], lanes.chord[:, 0])
    for lo in range(0, q, _CHUNK):  # positions x segments in chunks: bounded memory on big maps
        hi = min(lo + _CHUNK, q)
        rel = xy[lo:hi, None, :] - lanes.start[None]
        t = np.clip((rel * lanes.chord[None]).sum(axis=2) / length2, 0.0, 1.0)
        distance = np.hypot(*(rel - t[..., None] * lanes.chord[None]).transpose(2, 0, 1))
        turn = np.abs((heading[lo:hi, None] - direction[None] + np.pi) % (2 * np.pi) - np.pi)
        distance = np.where((distance <= config.max_lateral_m) & (turn <= config.max_heading_rad), distance, np.inf)
        best[lo:hi] = np.minimum.reduceat(distance, lanes.first[:-1], axis=1)
        rows, segments = np.nonzero(np.isfinite(distance) & (distance == best[lo:hi][:, lanes.lane]))
        arc_best[lo + rows, lanes.lane[segments]] = lanes.base[segments] + t[rows, segments] * np.sqrt(length2[segments])
    lane = np.full(q, -1)
    along = np.zeros(q)
    current = -1
    for k in range(q):
        ok = np.isfinite(best[k])
        if not ok.any():
            current = -1
        elif current < 0 or not ok[current]:
            following = [s for s in successors[current] if ok[s]] if current >= 0 else []
            pool = np.asarray(following) if following else np.flatnonzero(ok)
            current = int(pool[np.argmin(best[k, pool])])
        if current >= 0:
            lane[k], along[k] = current, arc_best[k, current]
    return lane, along


def _lane_piece(scene: Scene, lanes: _Lanes, lane: int, s0: float, s1: float) -> np.ndarray:
    """Lane ``lane``'s centre between arc lengths ``s0 <= s1`` (world ``[P, 3]``)."""
    points = scene.map_features.polyline(int(lanes.feature[lane]))
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points[:, :2], axis=0).T))])
    s0, s1 = float(np.clip(s0, 0.0, arc[-1])), float(np.clip(s1, 0.0, arc[-1]))
    inner = (arc > s0) & (arc < s1)
    ends = np.stack([np.interp([s0, s1], arc, points[:, c]) for c in range(3)], axis=1)
    return np.concatenate([ends[:1], points[inner], ends[1:]])


def polyline_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length ``[P]`` of a polyline (x, y)."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points[:, :2], axis=0).T))])


def _straightest(scene: Scene, lanes: _Lanes, lane: int, successors: list[set[int]]) -> int:
    """The successor of ``lane`` that turns least at the joint (-1: none)."""
    if not successors[lane]:
        return -1
    end = scene.map_features.polyline(int(lanes.feature[lane]))[-2:, :2]
    heading = math.atan2(*(end[1] - end[0])[::-1])

    def turn(s: int) -> tuple[float, int]:
        start = scene.map_features.polyline(int(lanes.feature[s]))[:2, :2]
        other = math.atan2(*(start[1] - start[0])[::-1])
        return abs((other - heading + math.pi) % (2 * math.pi) - math.pi), s

    return min(turn(s) for s in successors[lane])[1]


def scene_route(scene: Scene, config: RouteConfig = RouteConfig()) -> Route:
    """Derive the AV's route from the scene's log (module docstring); a scene without an AV
    track, or whose AV is never valid, is refused with a :class:`ConfigError`."""
    av = scene.sdc_index
    if av < 0 or not scene.tracks.valid[av].any():
        raise ConfigError(f"scene {scene.scenario_id}: no valid AV track to derive a route from")
    xyz, heading, steps = _logged_path(scene, config.spacing_m)
    lanes = _lanes(scene)
    mf = scene.map_features
    index_of = {int(mf.ids[f]): k for k, f in enumerate(lanes.feature)}
    successors = [{index_of[int(e)] for e in mf.lane_list("exit_lanes", int(f)) if int(e) in index_of}
                  for f in lanes.feature]
    lane, along = _match(lanes, xyz[:, :2], heading, config, successors)
    use_lanes = (lane >= 0).mean() >= config.min_matched and (lane >= 0).any()

    pieces: list[np.ndarray] = []
    route_lanes: list[int] = []
    last_lane = -1
    if use_lanes:
        # Runs of one lane (or of no lane) in driving order: (lane, first position, last position).
        cut = np.flatnonzero(np.diff(lane) != 0) + 1
        runs = [(int(lane[a]), a, b - 1) for a, b in zip(np.r_[0, cut], np.r_[cut, lane.size])]
        for k, (this, a, b) in enumerate(runs):
            if this < 0:
                pieces.append(xyz[a:b + 1])
                continue
            joined_before = k > 0 and runs[k - 1][0] >= 0 and this in successors[runs[k - 1][0]]
            joined_after = k + 1 < len(runs) and runs[k + 1][0] in successors[this]
            last = k + 1 == len(runs)
            s0 = 0.0 if joined_before else along[a]
            s1 = np.inf if joined_after or last else max(along[b], s0)
            pieces.append(_lane_piece(scene, lanes, this, s0, s1))
            route_lanes.append(this)
        last_lane = runs[-1][0]
    else:
        pieces.append(xyz)

    points = np.concatenate(pieces)
    points = points[np.r_[True, np.hypot(*np.diff(points[:, :2], axis=0).T) > 1e-6]]
    # The distance the route must reach past the AV at the scene's current step.
    speeds = np.hypot(*scene.tracks.state[av][scene.tracks.valid[av]][:, State.VELOCITY].T)
    ahead = max(config.min_ahead_m, config.horizon_s * float(speeds.max(initial=0.0)))
    current = min(int(np.searchsorted(steps, scene.current_index, side="right")) - 1, steps.size - 1)
    reach = float(arc_length(points, xyz[max(current, 0), :2])) + ahead  # arc length the route must reach

    extended = 0
    while last_lane >= 0 and polyline_length(points)[-1] < reach and extended < MAX_EXTENSION_LANES:
        last_lane = _straightest(scene, lanes, last_lane, successors)
        if last_lane < 0:
            break
        piece = _lane_piece(scene, lanes, last_lane, 0.0, np.inf)
        points = np.concatenate([points, piece[np.hypot(*(piece[:, :2] - points[-1, :2]).T) > 1e-6]])
        route_lanes.append(last_lane)
        extended += 1
    missing = reach - polyline_length(points)[-1]
    if missing > 0 or points.shape[0] < 2:
        if points.shape[0] >= 2 and np.hypot(*(points[-1, :2] - points[-2, :2])) > 1e-6:
            tail = points[-1] - points[-2]
            tail[2] = 0.0
        else:
            tail = np.array([math.cos(heading[-1]), math.sin(heading[-1]), 0.0])
        tail = tail / np.hypot(*tail[:2])
        points = np.concatenate([points, points[-1:] + max(missing, 1.0) * tail[None]])
    ids = mf.ids[lanes.feature[route_lanes]] if route_lanes else np.zeros(0, np.int64)
    return Route(points=points, source="lanes" if use_lanes else "path", lane_ids=ids)


def arc_length(polyline: np.ndarray, xy: np.ndarray, heading: float | None = None) -> np.ndarray:
    """Arc length along ``polyline [P, 2 or 3]`` of its point nearest each of ``xy [..., 2]`` (the
    projection onto the nearest chord), ``[...]``. With a ``heading``, only chords heading within
    90 degrees of it are candidates (so a route that comes back on the other side of the road is
    not taken for the way ahead), all of them when none does."""
    polyline = np.asarray(polyline, np.float64)[:, :2]
    xy = np.asarray(xy, np.float64)
    flat = xy.reshape(-1, 2)
    start, chord = polyline[:-1], np.diff(polyline, axis=0)
    if chord.shape[0] == 0:
        return np.zeros(xy.shape[:-1])
    length = np.hypot(chord[:, 0], chord[:, 1])
    cumulative = polyline_length(polyline)[:-1]
    if heading is not None:
        ahead = chord @ np.array([math.cos(heading), math.sin(heading)]) > 0
        keep = np.flatnonzero(ahead) if ahead.any() else np.arange(chord.shape[0])
    else:
        # Only chords that can hold a nearest point: none is farther than the vertex nearest the
        # points' box centre is from the farthest point, so chords whose box misses the points'
        # box grown by that distance are left out (the same answer, a fraction of the cost on a
        # long route).
        lo, hi = flat.min(axis=0), flat.max(axis=0)
        centre = 0.5 * (lo + hi)
        reach = float(np.sqrt(((polyline - centre) ** 2).sum(-1)).min() + np.hypot(*(hi - lo)) / 2)
        lo, hi = lo - reach, hi + reach
        ends = start + chord
        keep = np.flatnonzero(np.all((np.minimum(start, ends) <= hi) & (np.maximum(start, ends) >= lo), axis=1))
    start, chord, length, cumulative = start[keep], chord[keep], length[keep], cumulative[keep]
    rel = flat[:, None, :] - start[None]
    u = np.clip((rel * chord[None]).sum(-1) / np.maximum(length, 1e-12) ** 2, 0.0, 1.0)
    gap = rel - u[..., None] * chord[None]
    nearest = np.argmin((gap ** 2).sum(-1), axis=1)
    s = cumulative[nearest] + u[np.arange(flat.shape[0]), nearest] * length[nearest]
    return s.reshape(xy.shape[:-1])
