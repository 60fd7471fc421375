"""Cutting a run's :class:`~motionscale.synth.simulate.Recording` into WOMD-style scenes (pure numpy).

Mapping from SUMO:

- heading: radians counter-clockwise from +x in ``[-pi, pi)`` (SUMO's own angle is degrees
  clockwise from north; it is used only where the path does not tell);
- pose: SUMO reports an agent's front-bumper centre; the rear is taken where the front was one
  length of travel earlier, the box centre is the midpoint and the heading points from rear to
  front (see :func:`build_tracks`); z = 0;
- velocity: SUMO's speed along the heading;
- extents: length, width, height of the agent's SUMO type;
- pedestrians: positions smoothed over 0.9 s (SUMO's striping model shifts them sideways
  abruptly between sidewalk, walking area and crossing);
- tracks: an agent's rows become one track per stretch of consecutive steps without a jump (a
  SUMO teleport of a jammed vehicle, or a pedestrian's jam jump, starts a new track), so a track
  is valid exactly while the agent is in the simulation and moves without jumps;
- the AV: a passenger car (one of the AV fleet's, where the run has one) valid over the whole segment, drawn weighted by how many agents are
  around it; several AVs per segment are kept apart so their scenes show different places;
  tracks_to_predict: up to ``max_predict`` tracks valid over the whole segment, nearest the AV
  at the current step first, the AV first of all;
- scene extent: tracks that come within ``radius`` of the AV at the same step, map features with a
  point within ``radius + map_margin`` of the AV's path; signal states of the kept lanes.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from motionscale.data.scene import ObjectType, Scene, TrafficLights, Tracks
from motionscale.synth.roadmap import select_features
from motionscale.synth.simulate import STEP_SECONDS, Recording

CURRENT_INDEX = 10  # WOMD: 1.1 s of history at 10 Hz, the current step included
PEDESTRIAN_SMOOTHING = 9  # steps (0.9 s) of the pedestrian moving average
PARKING_SWING = 8.0  # m of travel over which a car swings between its lane and a parking space
STATIC_TRAVEL = 1.0  # m: a track that never gets farther than this from its start is static (parked)


@dataclass(frozen=True)
class SceneConfig:
    """How scenes are cut from a recording."""

    num_steps: int
    current_index: int = CURRENT_INDEX
    radius: float = 100.0  # m around the AV within which agents are kept
    map_margin: float = 30.0  # m added to ``radius`` for map features
    max_predict: int = 8
    min_agents: int = 8
    max_jump: float = 6.0  # m in one step (60 m/s): more is a teleport, not motion
    av_min_travel: float = 10.0  # m: an AV that never moves is not an interesting ego
    max_static_predict: int | None = None  # static (parked) tracks among tracks_to_predict; None = any
    av_type: str | None = None  # the vType an AV must have (an AV fleet's); None = any passenger car


@dataclass(frozen=True, eq=False)
class TrackTable:
    """A recording's rows grouped into jump-free tracks, in box-centre WOMD conventions.

    Rows are sorted by (track, step); ``state [N, 9]`` is in ``STATE_FIELDS`` order. Track ``k``
    belongs to agent ``track_agent[k]`` and has id ``track_ids[k] = agent * 1000 + piece``.
    """

    step: np.ndarray
    track: np.ndarray
    state: np.ndarray
    track_agent: np.ndarray
    track_ids: np.ndarray


@dataclass(frozen=True, eq=False)
class Segment:
    """Dense arrays of the tracks seen in one segment: ``tracks [A]`` (indices into the table's
    tracks), ``state [A, T, 9]``, ``valid [A, T]``; ``start`` is the first recorded step."""

    start: int
    tracks: np.ndarray
    state: np.ndarray
    valid: np.ndarray


def wrap(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped into ``[-pi, pi)``."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def sumo_angle_to_heading(angle_deg: np.ndarray) -> np.ndarray:
    """SUMO angle (degrees clockwise from north) to heading (radians counter-clockwise from +x)."""
    return wrap(np.pi / 2.0 - np.deg2rad(angle_deg))


def _moving_average(points: np.ndarray, track: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average of ``points [N, 2]`` over ``window`` rows, within each track
    (rows sorted by track; the window shrinks at track ends)."""
    n = points.shape[0]
    index = np.arange(n)
    first = np.searchsorted(track, track, side="left")
    last = np.searchsorted(track, track, side="right") - 1
    lo = np.maximum(index - window // 2, first)
    hi = np.minimum(index + window // 2, last)
    total = np.concatenate([np.zeros((1, 2)), np.cumsum(points, axis=0)])
    return (total[hi + 1] - total[lo]) / (hi - lo + 1)[:, None]


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def smooth_parking(recording: Recording, swing: float = PARKING_SWING) -> Recording:
    """Parking manoeuvres instead of SUMO's one-step moves between a lane and a parking space.

    SUMO stops a car on its lane and moves it into the space (about 3 m sideways) in one step,
    and back when it leaves. For each ``recording.parking_events`` entry the largest one-step
    move of that car within 2 s is that switch, with vector ``J``: a car that parks swings ``J``
    sideways over the last ``swing`` metres of its approach, finishing one car length before it
    stops (so it stands parallel to the kerb); a car that pulls out starts in its space and
    swings back onto the lane over its first ``swing`` metres. Rows are otherwise unchanged.
    """
    events = recording.parking_events
    if events is None or events.size == 0:
        return recording
    x, y = recording.x.copy(), recording.y.copy()
    order = np.lexsort((recording.step, recording.agent))
    sorted_agent = recording.agent[order]
    for agent in np.unique(events[:, 1]).tolist():
        lo, hi = np.searchsorted(sorted_agent, [agent, agent + 1])
        rows = order[lo:hi]
        steps = recording.step[rows]
        step_move = np.hypot(np.diff(x[rows]), np.diff(y[rows]))
        length = float(recording.extent[agent, 0])
        for event_step, kind in events[events[:, 1] == agent][:, [0, 2]].tolist():
            near = np.flatnonzero(np.abs(steps[1:] - event_step) <= 20)
            if near.size == 0:
                continue
            k = int(near[np.argmax(step_move[near])])
            if step_move[k] < 1.0:
                continue
            jump = np.array([x[rows[k + 1]] - x[rows[k]], y[rows[k + 1]] - y[rows[k]]])
            travel = np.where(np.arange(step_move.size) == k, 0.0, step_move)
            arc = np.concatenate([[0.0], np.cumsum(travel)])
            if kind > 0:  # parks: rows up to k approach the space
                side = rows[: k + 1]
                weight = _smoothstep((swing + length - (arc[k] - arc[: k + 1])) / swing)
                x[side] += weight * jump[0]
                y[side] += weight * jump[1]
            else:  # pulls out: rows from k + 1 leave the space
                side = rows[k + 1:]
                weight = 1.0 - _smoothstep((arc[k + 1:] - arc[k + 1]) / swing)
                x[side] -= weight * jump[0]
                y[side] -= weight * jump[1]
    return dataclasses.replace(recording, x=x, y=y)


def build_tracks(recording: Recording, max_jump: float, smooth_steps: int = PEDESTRIAN_SMOOTHING) -> TrackTable:
    """Split agents into jump-free tracks and convert SUMO's front points to boxes.

    Pedestrian positions are first smoothed with a centred moving average of ``smooth_steps``
    steps: SUMO's striping model shifts a pedestrian sideways by up to a stripe width (~0.7 m)
    in one step where it passes between sidewalk, walking area and crossing.

    SUMO's reported angle follows the lane geometry under the front bumper and can turn by tens
    of degrees in one step at a junction, so pose comes from the path instead: the rear of an
    agent is where its front was ``length`` metres of travel earlier (before the track starts, it
    lies behind the first front point along SUMO's first angle); the box centre is the midpoint of
    front and rear and the heading points from rear to front.
    """
    order = np.lexsort((recording.step, recording.agent))
    step, agent = recording.step[order], recording.agent[order]
    front = np.stack([recording.x[order], recording.y[order]], axis=1)
    gaps = np.hypot(*np.diff(front, axis=0).T)
    breaks = np.concatenate([[True], (np.diff(agent) != 0) | (np.diff(step) != 1) | (gaps > max_jump)])
    track = np.cumsum(breaks) - 1
    starts = np.flatnonzero(breaks)

    if smooth_steps > 1:
        pedestrian = np.flatnonzero(recording.object_type[agent] == ObjectType.PEDESTRIAN)
        front[pedestrian] = _moving_average(front[pedestrian], track[pedestrian], smooth_steps)
        gaps = np.where(breaks[1:], gaps, np.hypot(*np.diff(front, axis=0).T))

    # Arc length of the front point along each track, then the rear point by interpolation in
    # (track, arc length) space: tracks are laid end to end ``stride`` metres apart.
    travelled = np.concatenate([[0.0], np.where(breaks[1:], 0.0, gaps)])
    arc = np.cumsum(travelled)
    arc -= arc[starts][track]
    length = recording.extent[agent, 0]
    stride = 2.0 * (arc.max() + length.max() + 1.0)
    key = track * stride + arc
    target = track * stride + np.maximum(arc - length, 0.0)
    rear = np.stack([np.interp(target, key, front[:, 0]), np.interp(target, key, front[:, 1])], axis=1)
    first_heading = sumo_angle_to_heading(recording.angle[order][starts])[track]
    short = np.maximum(length - arc, 0.0)
    rear -= short[:, None] * np.stack([np.cos(first_heading), np.sin(first_heading)], axis=1)

    chord = front - rear
    heading = np.arctan2(chord[:, 1], chord[:, 0])
    centre = 0.5 * (front + rear)
    speed = recording.speed[order]
    extent = recording.extent[agent]
    state = np.stack([centre[:, 0], centre[:, 1], np.zeros(len(step)), extent[:, 0], extent[:, 1],
                      extent[:, 2], heading, speed * np.cos(heading), speed * np.sin(heading)], axis=1)
    track_agent = agent[starts]
    new_agent = np.concatenate([[True], np.diff(track_agent) != 0])
    piece = np.arange(starts.size) - np.flatnonzero(new_agent)[np.cumsum(new_agent) - 1]
    return TrackTable(step=step, track=track, state=state, track_agent=track_agent,
                      track_ids=track_agent * 1000 + piece)


def cut_segment(table: TrackTable, start: int, num_steps: int) -> Segment:
    """Dense arrays of the steps ``[start, start + num_steps)`` of the recording."""
    inside = (table.step >= start) & (table.step < start + num_steps)
    tracks, column = np.unique(table.track[inside], return_inverse=True)
    state = np.zeros((tracks.size, num_steps, table.state.shape[1]))
    valid = np.zeros((tracks.size, num_steps), bool)
    steps = table.step[inside] - start
    state[column, steps] = table.state[inside]
    valid[column, steps] = True
    return Segment(start, tracks, state, valid)


def _distances_to(segment: Segment, row: int) -> np.ndarray:
    """``[A, T]`` distance of every track to track ``row`` at the same step (inf where either is absent)."""
    d = np.hypot(*(segment.state[:, :, :2] - segment.state[row, None, :, :2]).transpose(2, 0, 1))
    return np.where(segment.valid & segment.valid[row], d, np.inf)


def choose_avs(segment: Segment, table: TrackTable, recording: Recording, config: SceneConfig,
               count: int, rng: np.random.Generator) -> np.ndarray:
    """Rows of up to ``count`` AV choices: crowded cars, spread over the network.

    A candidate is a passenger car (of ``config.av_type`` where given: the AV fleet's) valid over
    the whole segment that moves at least
    ``config.av_min_travel``; its crowdedness is the mean number of agents within 30 m. Choices
    are drawn (weighted by crowdedness) one at a time among candidates farther than
    ``config.radius`` from every earlier choice at the current step, so one run's scenes show
    different parts of the network; only when none is left that far may they overlap.
    """
    full = segment.valid.all(axis=1)
    agents = table.track_agent[segment.tracks]
    if config.av_type is None:
        is_car = np.array([recording.vclass[a] == "passenger" for a in agents], bool)
    else:
        is_car = np.array([recording.type_ids[a] == config.av_type for a in agents], bool)
    xy = segment.state[:, :, :2]
    travel = np.where(full, np.hypot(*np.diff(xy, axis=1).transpose(2, 0, 1)).sum(axis=1), 0.0)
    candidates = np.flatnonzero(full & is_car & (travel >= config.av_min_travel))
    if candidates.size == 0:
        return candidates
    coarse = slice(None, None, 10)
    # Squared distances (no square root) in float32: this is the costliest step of a crowded run.
    points = xy[:, coarse].astype(np.float32)
    dx = points[None, :, :, 0] - points[candidates, None, :, 0]
    dy = points[None, :, :, 1] - points[candidates, None, :, 1]
    near = (dx * dx + dy * dy < np.float32(900.0)) & segment.valid[None, :, coarse]
    crowd = near.sum(axis=(1, 2)) / near.shape[2]
    now = xy[candidates, config.current_index]
    far = np.ones(candidates.size, bool)
    free = np.ones(candidates.size, bool)
    chosen = []
    for _ in range(min(count, candidates.size)):
        pool = np.flatnonzero(free & far) if np.any(free & far) else np.flatnonzero(free)
        weights = crowd[pool] + 1e-3
        pick = int(pool[rng.choice(pool.size, p=weights / weights.sum())])
        chosen.append(pick)
        free[pick] = False
        far &= np.hypot(*(now - now[pick]).T) > config.radius
    return candidates[np.asarray(chosen, np.int64)]


def make_scene(segment: Segment, av_row: int, table: TrackTable, recording: Recording,
               signals: tuple[np.ndarray, np.ndarray, np.ndarray], config: SceneConfig,
               scenario_id: str) -> Scene | None:
    """The scene around the AV ``av_row`` of ``segment``, or ``None`` if fewer than ``config.min_agents`` tracks."""
    distance = _distances_to(segment, av_row)
    keep = np.flatnonzero((distance < config.radius).any(axis=1))
    if keep.size < config.min_agents:
        return None
    rows = segment.tracks[keep]
    sdc_index = int(np.searchsorted(keep, av_row))
    full = segment.valid[keep].all(axis=1)
    now = distance[keep, config.current_index]
    order = np.lexsort((now, ~(keep == av_row)))
    predict = order[full[order]]
    if config.max_static_predict is not None:
        # WOMD's tracks_to_predict are chosen among agents worth predicting, not parked cars.
        xy = segment.state[keep[predict], :, :2]
        static = np.hypot(*(xy - xy[:, :1]).transpose(2, 0, 1)).max(axis=1) < STATIC_TRAVEL
        predict = predict[~static | (np.cumsum(static) <= config.max_static_predict)]
    predict = predict[: config.max_predict]
    tracks = Tracks(segment.state[keep], segment.valid[keep], table.track_ids[rows],
                    recording.object_type[table.track_agent[rows]])

    features = recording.road_map.features
    path = segment.state[av_row, ::5, :2]
    reach = config.radius + config.map_margin
    points = features.points[:, :2]
    box = np.all((points >= path.min(axis=0) - reach) & (points <= path.max(axis=0) + reach), axis=1)
    candidates = np.flatnonzero(box)
    gap = np.hypot(*(points[candidates, None, :] - path[None]).transpose(2, 0, 1)).min(axis=1)
    near = np.zeros(points.shape[0], bool)
    near[candidates[gap < reach]] = True
    kept_features = np.bincount(features.feature_index()[near], minlength=features.num_features) > 0
    map_features = select_features(features, kept_features)

    lanes, states, stop_points = signals
    window = states[segment.start: segment.start + config.num_steps]
    shown = np.isin(lanes, map_features.ids)
    n_lanes = int(shown.sum())
    traffic_lights = TrafficLights(
        step=np.repeat(np.arange(config.num_steps, dtype=np.int32), n_lanes),
        lane_id=np.tile(lanes[shown], config.num_steps),
        state=window[:, shown].ravel(),
        stop_point=np.tile(stop_points[shown], (config.num_steps, 1)),
    )
    return Scene(
        scenario_id=scenario_id,
        timestamps=np.arange(config.num_steps) * STEP_SECONDS,
        current_index=config.current_index,
        tracks=tracks,
        sdc_index=sdc_index,
        tracks_to_predict=predict,
        map_features=map_features,
        traffic_lights=traffic_lights,
        source="sumo",
    )
