"""What kind of driving a closed-loop scenario asks for, read from its log (docs/closedloop.md#scenario-kinds).

:func:`scenario_kind` gives one label per scenario from the *logged* AV and the other agents over
the simulated horizon (from the scene's current step), the first of :data:`KINDS` that matches:

- ``standing_start``: the AV is stopped at the start and later moves;
- ``junction_turn``: its heading turns by more than :data:`TURN_DEGREES` over the horizon, or it
  drives along a junction-internal lane (the map's ``interpolating`` lanes: SUMO's connectors,
  WOMD's lanes through intersections);
- ``lead_vehicle``: an agent stands or drives on the AV's route within :data:`LEAD_RANGE` ahead
  at the start, and limits the AV: it is not pulling away, or the AV brakes soon after;
- ``lane_keeping``: moving at the start, none of the above;
- ``other``: the rest (stopped all along, no logged AV to judge).

:func:`mine_scenes` chooses scenes covering the interesting kinds (a calibration set "mined for
interest"); :func:`classify_scenes` labels a stream of scenes for it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from motionscale.closedloop.route import point_at, scene_route
from motionscale.data.route import arc_length
from motionscale.data.scene import MapFeatureType, Scene, State
from motionscale.metrics.trajectory_types import wrap_angle

KINDS = ("standing_start", "junction_turn", "lead_vehicle", "lane_keeping", "other")
"""The scenario kinds, in the order they are tested (the first match wins)."""
INTERESTING = KINDS[:3]
"""The kinds a mined calibration set covers first."""

STOPPED_SPEED = 0.5
"""m/s: slower than this the AV is standing (SUMO's queue creep stays below it)."""
START_MOVE = 3.0
"""Metres from its start position the AV must get to have left a standstill (more than the
jitter of a standing box, less than a car length)."""
TURN_DEGREES = 30.0
"""A heading change beyond this is a turn: a lane change stays within about 15 degrees."""
JUNCTION_LATERAL = 1.0
"""Metres: the AV's centre this close to a junction lane's centre is driving along it."""
ALIGNED_DEGREES = 45.0
"""... with its heading within this of the lane's direction (not a lane crossing its path)."""
LEAD_RANGE = 30.0
"""Metres of route ahead of the AV searched for a lead agent (about 2 s at urban speed)."""
LANE_HALF_WIDTH = 1.6
"""Metres from the route within which an agent is in the AV's lane (half a 3.2 m SUMO lane)."""
FOLLOW_MARGIN = 1.0
"""m/s: a lead no faster than the AV plus this is not pulling away: the AV must follow it."""
BRAKE_DROP = 2.0
"""m/s: the AV brakes when its speed falls this far below its start speed ..."""
BRAKE_SECONDS = 5.0
"""... within this many seconds (the lead seen at the start is what it reacts to)."""
STEP_SECONDS = 0.1


def _horizon(log: Scene, steps: int) -> np.ndarray:
    """The scene steps from the current one over at most ``steps`` more where the AV is valid."""
    start = log.current_index
    window = np.arange(start, min(start + steps, log.num_steps - 1) + 1)
    return window[log.tracks.valid[log.sdc_index, window]]


def _on_junction_lane(log: Scene, xy: np.ndarray, heading: np.ndarray) -> bool:
    """Whether some position ``xy [N, 2]`` (heading ``[N]``) lies on a junction-internal lane."""
    features = log.map_features
    lanes = np.flatnonzero((features.types == MapFeatureType.LANE) & features.interpolating)
    if lanes.size == 0:
        return False
    lines = [features.polyline(int(i))[:, :2] for i in lanes]
    a = np.concatenate([line[:-1] for line in lines])
    b = np.concatenate([line[1:] for line in lines])
    chord = b - a
    rel = xy[:, None] - a[None]
    u = np.clip((rel * chord).sum(-1) / np.maximum((chord ** 2).sum(-1), 1e-12), 0.0, 1.0)
    near = np.hypot(*(rel - u[..., None] * chord).transpose(2, 0, 1)) < JUNCTION_LATERAL
    turn = wrap_angle(np.arctan2(chord[:, 1], chord[:, 0])[None] - heading[:, None])
    return bool(np.any(near & (np.abs(turn) < math.radians(ALIGNED_DEGREES))))


def _lead_limits(log: Scene, route: np.ndarray, steps: np.ndarray) -> bool:
    """Whether an agent on ``route`` within :data:`LEAD_RANGE` ahead of the AV at the start
    limits it (not pulling away, or the AV brakes within :data:`BRAKE_SECONDS`)."""
    tracks, av, start = log.tracks, log.sdc_index, log.current_index
    others = np.flatnonzero((np.arange(log.num_tracks) != av) & tracks.valid[:, start])
    if others.size == 0:
        return False
    ego = tracks.state[av, start]
    heading = float(ego[State.HEADING])
    s_ego = float(arc_length(route, ego[State.XY], heading))
    xy = tracks.state[others, start][:, State.XY]
    s = arc_length(route, xy, heading)
    lateral = np.hypot(*(xy - point_at(route, s)[0]).T)
    ahead = (lateral < LANE_HALF_WIDTH) & (s > s_ego) & (s - s_ego <= LEAD_RANGE)
    if not ahead.any():
        return False
    v0 = float(np.hypot(*ego[State.VELOCITY]))
    soon = steps[steps <= start + round(BRAKE_SECONDS / STEP_SECONDS)]
    brakes = float(np.hypot(*tracks.state[av, soon][:, State.VELOCITY].T).min()) < v0 - BRAKE_DROP
    lead_speed = np.hypot(*tracks.state[others[ahead], start][:, State.VELOCITY].T)
    return brakes or bool(np.any(lead_speed <= v0 + FOLLOW_MARGIN))


def scenario_kind(log: Scene, route: np.ndarray, steps: int) -> str:
    """The :data:`KINDS` label of the logged scene ``log`` over ``steps`` simulated steps from its
    current step (module doc), ``route [P, 2]`` the AV's progress route
    (:func:`~motionscale.closedloop.route.scene_route`). A function of the log alone: the same
    for every planner, and for any order of the other agents."""
    av, start = log.sdc_index, log.current_index
    if av < 0 or not log.tracks.valid[av, start]:
        return "other"
    window = _horizon(log, steps)
    state = log.tracks.state[av, window]
    speed0 = float(np.hypot(*state[0, State.VELOCITY]))
    moved = float(np.hypot(*(state[:, State.XY] - state[0, State.XY]).T).max())
    if speed0 < STOPPED_SPEED:
        return "standing_start" if moved > START_MOVE else "other"
    turn = np.abs(wrap_angle(state[:, State.HEADING] - state[0, State.HEADING])).max()
    if turn > math.radians(TURN_DEGREES) or _on_junction_lane(log, state[:, State.XY], state[:, State.HEADING]):
        return "junction_turn"
    return "lead_vehicle" if _lead_limits(log, route, window) else "lane_keeping"


def classify_scenes(scenes: Iterable[Scene], steps: int) -> list[tuple[str, str]]:
    """``(scenario id, kind)`` of each scene, in order (:func:`scenario_kind` over ``steps``)."""
    return [(scene.scenario_id, scenario_kind(scene, scene_route(scene), steps)) for scene in scenes]


def mine_scenes(kinds: Sequence[str], count: int) -> list[int]:
    """``count`` (at most ``len(kinds)``) distinct indices into ``kinds`` (one label per scene),
    ascending: the :data:`INTERESTING` kinds taken round robin (each kind's scenes in order), then
    the rest round robin the same way — so every interesting kind present gets a scene as soon as
    ``count`` allows."""
    queues = {kind: [i for i, k in enumerate(kinds) if k == kind] for kind in dict.fromkeys([*KINDS, *kinds])}
    chosen: list[int] = []
    for tier in (INTERESTING, [k for k in queues if k not in INTERESTING]):
        round_robin = [queues[k] for k in tier if queues[k]]
        depth = 0
        while len(chosen) < count and any(depth < len(q) for q in round_robin):
            chosen.extend(q[depth] for q in round_robin if depth < len(q))
            depth += 1
    return sorted(chosen[:count])
