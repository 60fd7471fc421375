"""Scene-context modalities: a registry of small featuriser functions.

Each input modality of an example (agent history, roadgraph, traffic lights, and later e.g. a
planning route) is produced by one function registered here under a name; the builder runs the
ones named in :attr:`ExampleConfig.modalities` and stores their outputs in a dict, so adding a
modality means registering one function (and, if it has sizes, adding them to the config), not
editing every stage. Every modality has the layout ``features [S, T, D]`` float32 plus
``valid [S, T]`` bool — static ones (the roadgraph) have ``T = 1``, as in the report — with rows
nearest the AV first and padding rows all zero and invalid.

All coordinates are in the example frame: origin at the AV's position (x, y, z) at the current
step, +x along its heading.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from motionscale.data.scene import LaneState, LaneType, MapFeatureType, ObjectType, RoadEdgeType, RoadLineType, Scene, State

# ``ExampleConfig`` in the annotations is examples.config's; it is not imported, because
# examples.config checks its modality names against this module's registry.


@dataclass(frozen=True, eq=False)
class Modality:
    """One modality of an example: ``features [S, T, D]`` float32 and ``valid [S, T]`` bool."""

    features: np.ndarray
    valid: np.ndarray


@dataclass(eq=False)
class FrameContext:
    """What a featuriser gets: the scene, the window, the example frame and the agent order.

    ``history`` are the scene steps of the history window (oldest first, the current step
    last); ``origin`` ``[3]`` and ``heading`` are the AV pose defining the frame;
    ``agent_rows`` are the track indices of the context agents (modeled agents first);
    ``cache`` holds per-scene products a featuriser may reuse across windows of one scene.
    """

    scene: Scene
    config: ExampleConfig
    current_index: int
    history: np.ndarray
    origin: np.ndarray
    heading: float
    agent_rows: np.ndarray
    cache: dict = field(default_factory=dict)

    def points(self, xyz: np.ndarray) -> np.ndarray:
        """World points ``[..., 2 or 3]`` in the example frame."""
        c, s = np.cos(self.heading), np.sin(self.heading)
        d = xyz - self.origin[: xyz.shape[-1]]
        x, y = d[..., 0], d[..., 1]
        rotated = [c * x + s * y, -s * x + c * y]
        if xyz.shape[-1] == 3:
            rotated.append(d[..., 2])
        return np.stack(rotated, axis=-1)

    def vectors(self, xy: np.ndarray) -> np.ndarray:
        """World direction vectors ``[..., 2]`` (velocities) in the example frame."""
        c, s = np.cos(self.heading), np.sin(self.heading)
        x, y = xy[..., 0], xy[..., 1]
        return np.stack([c * x + s * y, -s * x + c * y], axis=-1)

    def headings(self, heading: np.ndarray) -> np.ndarray:
        """World headings in the example frame."""
        return heading - self.heading


Featuriser = Callable[[FrameContext], Modality]


@dataclass(frozen=True)
class ModalitySpec:
    """A registered modality: its featuriser, the names of its feature columns and the fixed
    scale of each column (what one unit of the model's input is, e.g. 50 m of position; see
    :func:`register_modality`)."""

    name: str
    featuriser: Featuriser
    feature_names: tuple[str, ...]
    scales: tuple[float, ...]
    rows_setting: str
    """The :class:`ExampleConfig` field that sets the modality's rows S."""
    static: bool
    """One step (``T = 1``, e.g. the roadgraph) rather than the history window's steps."""

    def shape(self, config: ExampleConfig) -> tuple[int, int, int]:
        """``(S, T, D)`` of this modality's features in examples built with ``config``."""
        steps = 1 if self.static else config.history_steps
        return getattr(config, self.rows_setting), steps, len(self.feature_names)


MODALITIES: dict[str, ModalitySpec] = {}
"""Registered modalities by name."""


POSITION_SCALE = 50.0
"""Metres per input unit of a position (the example frame is about 100 m across)."""
SPEED_SCALE = 10.0
"""Metres per second per input unit of a velocity."""
SIZE_SCALE = 5.0
"""Metres per input unit of a box dimension or segment length (a car is about 4.5 m long)."""


def register_modality(name: str, feature_names: tuple[str, ...], *, rows: str, static: bool,
                      scales: dict[str, float] | None = None) -> Callable[[Featuriser], Featuriser]:
    """Decorator registering ``fn(context) -> Modality`` as modality ``name`` whose last axis
    holds ``feature_names``, with as many rows as the ExampleConfig field ``rows`` says and one
    step (``static``) or the history window's.

    ``scales`` maps feature names to the value that becomes one unit when a model normalises its
    inputs (``features / scale``, :attr:`motionscale.model.config.ModalitySpec.scales`); columns
    not named (one-hots, flags, cosines) have scale 1."""
    scales = dict(scales or {})
    unknown = sorted(set(scales) - set(feature_names))
    if unknown:
        raise ValueError(f"modality {name!r}: scales for unknown features {unknown}")
    if any(not value > 0 for value in scales.values()):
        raise ValueError(f"modality {name!r}: scales must be positive, got {scales}")

    def decorate(fn: Featuriser) -> Featuriser:
        if name in MODALITIES:
            raise ValueError(f"modality {name!r} is already registered")
        MODALITIES[name] = ModalitySpec(name, fn, tuple(feature_names),
                                        tuple(float(scales.get(f, 1.0)) for f in feature_names), rows, static)
        return fn

    return decorate


def _one_hot(codes: np.ndarray, size: int) -> np.ndarray:
    return (codes[..., None] == np.arange(size)).astype(np.float64)


def _pad_rows(array: np.ndarray, rows: int) -> np.ndarray:
    out = np.zeros((rows,) + array.shape[1:], dtype=array.dtype)
    out[: array.shape[0]] = array
    return out


def _modality(features: np.ndarray, valid: np.ndarray, rows: int) -> Modality:
    features = np.where(valid[..., None], features, 0.0)
    return Modality(_pad_rows(features, rows).astype(np.float32), _pad_rows(valid, rows))


AGENT_TYPES = (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST, ObjectType.OTHER)
"""Agent type one-hot columns; UNSET counts as OTHER."""


def agent_type_class(object_type: np.ndarray) -> np.ndarray:
    """Column of :data:`AGENT_TYPES` for WOMD object type codes."""
    lookup = np.array([3, 0, 1, 2, 3])
    return lookup[np.asarray(object_type, np.int64)]


@register_modality(
    "agents",
    ("x", "y", "z", "cos_heading", "sin_heading", "vx", "vy", "length", "width", "height",
     "is_vehicle", "is_pedestrian", "is_cyclist", "is_other", "valid"),
    scales={"x": POSITION_SCALE, "y": POSITION_SCALE, "z": SIZE_SCALE, "vx": SPEED_SCALE, "vy": SPEED_SCALE,
            "length": SIZE_SCALE, "width": SIZE_SCALE, "height": SIZE_SCALE},
    rows="max_agents", static=False,
)
def agent_history(ctx: FrameContext) -> Modality:
    """Agent history ``[S_a, T_hist, 15]`` of the context agents (modeled first, then nearest)."""
    tracks = ctx.scene.tracks
    rows = ctx.agent_rows
    state = tracks.state[rows][:, ctx.history]
    valid = tracks.valid[rows][:, ctx.history]
    heading = ctx.headings(state[..., State.HEADING])
    type_hot = _one_hot(agent_type_class(tracks.object_type[rows]), len(AGENT_TYPES))
    features = np.concatenate(
        [
            ctx.points(state[..., State.XYZ]),
            np.cos(heading)[..., None], np.sin(heading)[..., None],
            ctx.vectors(state[..., State.VELOCITY]),
            state[..., State.BOX],
            np.broadcast_to(type_hot[:, None, :], valid.shape + (len(AGENT_TYPES),)),
            valid[..., None].astype(np.float64),
        ],
        axis=-1,
    )
    return _modality(features, valid, ctx.config.max_agents)


def _roadgraph_classes() -> tuple[tuple[str, ...], np.ndarray]:
    """Column names, and a ``[type, subtype] -> column`` lookup in which an unknown subtype
    falls back to the type's first (undefined / unknown) column."""
    names: list[str] = []
    lookup = np.zeros((len(MapFeatureType) + 1, 16), np.int64)
    subtypes = {MapFeatureType.LANE: LaneType, MapFeatureType.ROAD_LINE: RoadLineType,
                MapFeatureType.ROAD_EDGE: RoadEdgeType}
    for kind in MapFeatureType:
        for sub in subtypes.get(kind, (None,)):
            code = 0 if sub is None else int(sub)
            if code == 0:
                lookup[kind, :] = len(names)
            lookup[kind, code] = len(names)
            names.append(kind.name.lower() if sub is None else f"{kind.name.lower()}_{sub.name.lower()}")
    return tuple(names), lookup


ROADGRAPH_CLASSES, _CLASS_LOOKUP = _roadgraph_classes()
"""Roadgraph type one-hot columns: every (feature type, subtype) pair (20)."""

_IS_POLYGON = np.zeros(len(MapFeatureType) + 1, bool)
_IS_POLYGON[[MapFeatureType.CROSSWALK, MapFeatureType.SPEED_BUMP, MapFeatureType.DRIVEWAY]] = True


def roadgraph_segments(scene: Scene, max_length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut every map polyline into equal chords no longer than ``max_length`` metres.

    Returns world ``start [N, 3]``, ``end [N, 3]`` and the :data:`ROADGRAPH_CLASSES` column
    ``[N]``. A polygon (crosswalk, speed bump, driveway) also gets its closing edge, cut as a
    polyline of its own; a one-point feature (a stop sign) is one segment of zero length; a
    feature without points has none. Chord endpoints lie on the polyline, so a curve is
    followed to within the sagitta of a ``max_length`` chord.
    """
    mf = scene.map_features
    counts = np.diff(mf.offsets)
    kinds = mf.types.astype(np.int64)
    subtypes = np.clip(mf.subtypes.astype(np.int64), 0, _CLASS_LOOKUP.shape[1] - 1)
    points = mf.points
    close = np.flatnonzero(_IS_POLYGON[kinds] & (counts >= 3))
    if close.size:
        closing = np.stack([points[mf.offsets[close + 1] - 1], points[mf.offsets[close]]], axis=1)
        points = np.concatenate([points, closing.reshape(-1, 3)])
        counts = np.concatenate([counts, np.full(close.size, 2)])
        kinds = np.concatenate([kinds, kinds[close]])
        subtypes = np.concatenate([subtypes, subtypes[close]])
    keep = counts > 0
    counts, kinds, subtypes = counts[keep], kinds[keep], subtypes[keep]
    n_lines = counts.size
    ends = np.cumsum(counts)
    first = ends - counts
    x, y = points[:, 0], points[:, 1]
    hop = np.sqrt((x[1:] - x[:-1]) ** 2 + (y[1:] - y[:-1]) ** 2)
    # One increasing coordinate over all polylines, with a 1 m gap from one polyline's last
    # point to the next one's first, so a single searchsorted places every cut point.
    hop[ends[:-1] - 1] = 1.0
    coord = np.concatenate([[0.0], np.cumsum(hop)])
    base = coord[first]
    total = coord[ends - 1] - base
    pieces = np.maximum(np.ceil(total / max_length - 1e-9), 1).astype(np.int64)
    line_of_cut = np.repeat(np.arange(n_lines), pieces + 1)
    k = np.arange(line_of_cut.size) - np.repeat(np.cumsum(pieces + 1) - (pieces + 1), pieces + 1)
    query = base[line_of_cut] + total[line_of_cut] * (k / pieces[line_of_cut])
    right = np.clip(np.searchsorted(coord, query, side="right"), 1, coord.size - 1)
    right = np.minimum(right, ends[line_of_cut] - 1)
    left = np.maximum(right - 1, first[line_of_cut])
    span = coord[right] - coord[left]
    w = np.where(span > 0, (query - coord[left]) / np.where(span > 0, span, 1.0), 0.0)
    cuts = points[left] + np.clip(w, 0.0, 1.0)[:, None] * (points[right] - points[left])
    is_start = k < pieces[line_of_cut]
    start, end = cuts[is_start], cuts[np.flatnonzero(is_start) + 1]
    classes = _CLASS_LOOKUP[kinds, subtypes][line_of_cut[is_start]]
    return start, end, classes


@register_modality(
    "roadgraph",
    ("start_x", "start_y", "start_z", "end_x", "end_y", "end_z", "dir_x", "dir_y", "length")
    + tuple(f"is_{name}" for name in ROADGRAPH_CLASSES) + ("valid",),
    scales={"start_x": POSITION_SCALE, "start_y": POSITION_SCALE, "start_z": SIZE_SCALE, "end_x": POSITION_SCALE,
            "end_y": POSITION_SCALE, "end_z": SIZE_SCALE, "length": SIZE_SCALE},
    rows="max_roadgraph_segments", static=True,
)
def roadgraph(ctx: FrameContext) -> Modality:
    """Roadgraph ``[S_r, 1, 30]``: the ``S_r`` segments nearest the AV (point-to-segment
    distance), nearest first."""
    key = ("roadgraph", ctx.config.roadgraph_segment_length)
    if key not in ctx.cache:
        ctx.cache[key] = roadgraph_segments(ctx.scene, ctx.config.roadgraph_segment_length)
    start_w, end_w, classes = ctx.cache[key]
    # Distances are rotation-invariant: measure them in the world, transform only the kept.
    rel = start_w[:, :2] - ctx.origin[:2]
    chord_w = end_w[:, :2] - start_w[:, :2]
    length = np.sqrt((chord_w**2).sum(axis=1))
    along = np.clip(-(rel * chord_w).sum(axis=1) / np.maximum(length**2, 1e-12), 0.0, 1.0)
    distance = np.sqrt(((rel + along[:, None] * chord_w) ** 2).sum(axis=1))
    keep = _nearest(distance, ctx.config.max_roadgraph_segments)
    start, end = ctx.points(start_w[keep]), ctx.points(end_w[keep])
    direction = (end[:, :2] - start[:, :2]) / np.maximum(length[keep], 1e-9)[:, None]
    features = np.concatenate(
        [start, end, direction, length[keep, None],
         _one_hot(classes[keep], len(ROADGRAPH_CLASSES)), np.ones((keep.size, 1))],
        axis=1,
    )
    valid = np.ones((keep.size, 1), bool)
    return _modality(features[:, None, :], valid, ctx.config.max_roadgraph_segments)


def _nearest(distance: np.ndarray, count: int) -> np.ndarray:
    """Indices of the ``count`` smallest distances, nearest first (ties by index)."""
    candidates = np.argpartition(distance, count - 1)[:count] if distance.size > count else np.arange(distance.size)
    return candidates[np.lexsort((candidates, distance[candidates]))]


LIGHT_STATES = tuple(state.name.lower() for state in LaneState)
"""Traffic-light state one-hot columns (WOMD lane-state codes 0..8)."""


@register_modality(
    "traffic_lights",
    ("x", "y", "z") + tuple(f"is_{name}" for name in LIGHT_STATES) + ("confidence", "valid"),
    scales={"x": POSITION_SCALE, "y": POSITION_SCALE, "z": SIZE_SCALE},
    rows="max_traffic_lights", static=False,
)
def traffic_lights(ctx: FrameContext) -> Modality:
    """Traffic-light history ``[S_tls, T_hist, 14]``: per signal-controlled lane, its stop
    point, state one-hot, confidence and validity at each history step; the ``S_tls`` lanes
    whose last observed stop point is nearest the AV. Logs carry no confidence, so it is 1
    for every observed state."""
    h0, h1 = int(ctx.history[0]), int(ctx.history[-1]) + 1
    _, state, stop_point, valid = ctx.scene.traffic_lights.slice_time(h0, h1).dense(h1 - h0)
    rows = ctx.config.max_traffic_lights
    if state.shape[1] == 0:
        width = len(MODALITIES["traffic_lights"].feature_names)
        return _modality(np.zeros((0, h1 - h0, width)), np.zeros((0, h1 - h0), bool), rows)
    state, stop_point, valid = state.T, stop_point.transpose(1, 0, 2), valid.T
    last = (h1 - h0 - 1) - np.argmax(valid[:, ::-1], axis=1)
    position = ctx.points(stop_point)
    distance = np.linalg.norm(position[np.arange(last.size), last, :2], axis=1)
    keep = _nearest(distance, rows)
    features = np.concatenate(
        [position[keep], _one_hot(state[keep].astype(np.int64), len(LIGHT_STATES)),
         valid[keep][..., None].astype(np.float64), valid[keep][..., None].astype(np.float64)],
        axis=-1,
    )
    return _modality(features, valid[keep], rows)


@register_modality(
    "route",
    ("start_x", "start_y", "start_z", "end_x", "end_y", "end_z", "dir_x", "dir_y", "length", "valid"),
    scales={"start_x": POSITION_SCALE, "start_y": POSITION_SCALE, "start_z": SIZE_SCALE, "end_x": POSITION_SCALE,
            "end_y": POSITION_SCALE, "end_z": SIZE_SCALE, "length": SIZE_SCALE},
    rows="max_route_segments", static=True,
)
def route(ctx: FrameContext) -> Modality:
    """Planning route ``[S_route, 1, 10]``: the scene's route (:func:`motionscale.data.route.route_of`,
    derived once per scene and cached) cut into chords of ``route_segment_length`` metres, in
    path order from the AV's foot point on it (:func:`motionscale.data.route.arc_length` with the
    AV's heading); rows past the route's end are padding."""
    from motionscale.data.route import arc_length, polyline_length, route_of

    config = ctx.config
    if "route" not in ctx.cache:
        points = route_of(ctx.scene).points
        ctx.cache["route"] = (points, polyline_length(points))
    points, arc = ctx.cache["route"]
    foot = float(arc_length(points, ctx.origin[:2], ctx.heading))
    cuts = np.minimum(foot + config.route_segment_length * np.arange(config.max_route_segments + 1), arc[-1])
    xyz = ctx.points(np.stack([np.interp(cuts, arc, points[:, c]) for c in range(3)], axis=1))
    seg_start, seg_end = xyz[:-1], xyz[1:]
    seg_length = np.diff(cuts)
    valid = seg_length > 1e-6
    direction = (seg_end[:, :2] - seg_start[:, :2]) / np.maximum(seg_length, 1e-9)[:, None]
    features = np.concatenate([seg_start, seg_end, direction, seg_length[:, None], valid[:, None]], axis=1)
    return _modality(features[:, None, :], valid[:, None], config.max_route_segments)
