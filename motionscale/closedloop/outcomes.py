"""What one closed-loop scenario came to, and eta over many (docs/closedloop.md).

Per scenario (:func:`scenario_outcome`), from the executed ego states and the other agents':

- **collision**: the ego's box overlaps another agent's box with a positive area at some step
  (:func:`motionscale.metrics.boxes.boxes_overlap`, the WOMD overlap test); agents already
  overlapping the ego at the start step are left out, and so is an overlap with an agent within
  1 s of a step where the *logged* AV overlaps that agent (a box overlap already in the log is no event of the
  policy: SUMO lets cars waiting inside a junction overlap the boxes of turning cars, and 11 of
  the demo's 48 logs hold one). By default only a collision the ego **causes** counts (the
  report: "the policy causes a collision"), told apart by nuPlan's collision types at the first
  contact with each agent (:func:`collision_kind`): the ego stopped, or hit on its rear bumper
  and not its front, is not at fault; hitting a stopped agent, a front contact and a lateral one
  are (nuPlan excuses a lateral contact unless the ego straddles lanes; here it always counts,
  the stricter reading). An agent that touched the ego without its fault (a non-reactive log car
  driving into a slower ego) is then left out of the rest of the scenario. ``collisions="any"``
  (``sim run --collisions any``) counts every contact, as Waymax's overlap metric.
- **progress**: metres along the route from the start pose to the last executed pose, beside the
  logged driver's over the same number of steps; **more / less progress** when the policy's
  exceeds ``logged * (1 + relative) + margin`` or falls below ``logged * (1 - relative) - margin``
  (:class:`FailureRule`).
- **off-road**: a corner of the ego box is off the drivable area when the straight segment from
  the nearest lane-centre point to it crosses a road edge, or no lane centre lies within
  ``max_lane_distance`` (:func:`offroad_steps`): orientation-free, so road edges drawn in either
  direction (SUMO's left kerbs of one-way streets) and junctions without edges work alike.
- **kinematic infeasibility** (Waymax's ``KinematicsInfeasibilityMetric``): per step the
  inverse bicycle model's acceleration ``(v1 - v0) / dt`` and curvature ``dyaw / (v0 dt + a dt^2
  / 2)`` (zero below 0.6 m/s; both yaws from the velocity direction), infeasible beyond
  10.4 m/s^2 or 0.3 1/m.
- **comfort** (nuPlan's ``ego_is_comfortable`` bounds): longitudinal acceleration in [-4.05,
  2.40] m/s^2, |lateral acceleration| <= 4.89 m/s^2, |jerk| <= 8.37 m/s^3, |longitudinal jerk|
  <= 4.13 m/s^3, |yaw rate| <= 0.95 rad/s, |yaw acceleration| <= 1.93 rad/s^2, derivatives by a
  Savitzky-Golay filter (window 5, degree 2) as nuPlan's state extractors take them.

A scenario **fails** when the ego collides or makes more or less progress than the logged
driver; eta is the number of failed scenarios (:func:`eta_summary`, with a Wilson interval).

Beside them each row holds the scenario's **kind** (:func:`motionscale.closedloop.taxonomy.scenario_kind`,
from the log) and the planner's **open-loop** measures at the start step against constant
velocity (:mod:`motionscale.closedloop.openloop`); :func:`eta_summary` breaks eta down by kind.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from statistics import NormalDist

import numpy as np

from motionscale.closedloop.openloop import FIELDS as OPEN_LOOP_FIELDS
from motionscale.closedloop.openloop import OpenLoop
from motionscale.closedloop.taxonomy import KINDS
from motionscale.data.route import arc_length
from motionscale.data.scene import MapFeatures, MapFeatureType, State
from motionscale.errors import ConfigError
from motionscale.metrics.boxes import boxes_overlap
from motionscale.metrics.trajectory_types import wrap_angle

STEP_SECONDS = 0.1
FAILURE_KINDS = ("collision", "more_progress", "less_progress")
COLLISION_RULES = ("at-fault", "any")
STOPPED_SPEED = 0.05
"""m/s: below it an agent is stopped (nuPlan's ``stopped_speed_threshold``)."""
BUMPER_DEPTH = 0.2
"""Metres of the ego box's front / rear end that count as its bumper."""
AT_FAULT_KINDS = ("other_stopped", "front", "lateral")
"""The :func:`collision_kind` values the ego is at fault for."""

# Waymax KinematicsInfeasibilityMetric and its inverse bicycle model.
WAYMAX_MAX_ACCEL = 10.4
WAYMAX_MAX_CURVATURE = 0.3
WAYMAX_MIN_SPEED = 0.6
# nuPlan ego_is_comfortable bounds.
COMFORT_BOUNDS = {"min_lon_accel": -4.05, "max_lon_accel": 2.40, "max_abs_lat_accel": 4.89,
                  "max_abs_jerk": 8.37, "max_abs_lon_jerk": 4.13, "max_abs_yaw_rate": 0.95,
                  "max_abs_yaw_accel": 1.93}


@dataclass(frozen=True)
class FailureRule:
    """When progress differs "significantly" from the logged driver's (docs/closedloop.md argues
    the defaults): more than ``relative`` of the logged progress plus ``margin`` metres."""

    relative: float = 0.2
    margin: float = 5.0
    max_lane_distance: float = 6.0
    """Metres: a box corner farther than this from every lane centre is off-road."""
    collisions: str = "at-fault"
    """``at-fault``: only collisions the ego causes fail a scenario (module doc); ``any``: every contact."""

    def __post_init__(self) -> None:
        if self.collisions not in COLLISION_RULES:
            raise ConfigError(f"the collision rule must be one of {', '.join(COLLISION_RULES)}, got {self.collisions!r}")
        if not 0.0 <= self.relative < 1.0:
            raise ConfigError(f"the relative progress threshold must be in [0, 1), got {self.relative}")
        if not self.margin >= 0.0 or not self.max_lane_distance > 0.0:
            raise ConfigError(f"the progress margin must be >= 0 and the lane distance > 0, got "
                              f"{self.margin}, {self.max_lane_distance}")

    def progress_verdict(self, progress: float, logged: float) -> str | None:
        """``"more_progress"``, ``"less_progress"`` or None."""
        if progress > logged * (1.0 + self.relative) + self.margin:
            return "more_progress"
        if progress < logged * (1.0 - self.relative) - self.margin:
            return "less_progress"
        return None

    def fails(self, kind: str) -> bool:
        """Whether a contact of :func:`collision_kind` ``kind`` is a collision that fails the scenario."""
        return self.collisions == "any" or kind in AT_FAULT_KINDS


@dataclass(frozen=True)
class ScenarioOutcome:
    """One scenario's result (a row of the per-scenario CSV)."""

    scenario_id: str
    kind: str
    planner: str
    agents: str
    alpha: float
    steps: int
    seconds: float
    end: str
    failed: bool
    failure: str
    collision: bool
    collision_step: int
    collision_track: int
    collision_kind: str
    contacts_not_at_fault: int
    progress: float
    logged_progress: float
    offroad: bool
    offroad_fraction: float
    kinematic_infeasible_fraction: float
    comfortable: bool
    max_abs_lon_accel: float
    max_abs_lat_accel: float
    max_abs_jerk: float
    max_abs_yaw_rate: float
    open_loop_ade: float
    open_loop_min_ade: float
    open_loop_miss: float
    cv_ade: float
    cv_miss: float

    def row(self) -> dict:
        """The outcome as a flat dict (CSV row / JSON)."""
        return asdict(self)

    def __eq__(self, other: object) -> bool:
        """Field by field, an undefined (NaN) measure equal to an undefined one: two runs of one
        scenario that agree give equal outcomes."""
        if not isinstance(other, ScenarioOutcome):
            return NotImplemented

        def same(a, b) -> bool:
            return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))

        mine, theirs = self.row(), other.row()
        return all(same(mine[k], theirs[k]) for k in mine)


def overlaps(ego: np.ndarray, others: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``[A, N]``: whether the ego box ``ego [N, 9]`` overlaps each of ``others [A, N, 9]`` (where
    ``valid [A, N]``) at each step."""
    if others.shape[0] == 0:
        return np.zeros(valid.shape, bool)
    overlap = boxes_overlap(ego[None, :, State.XY], ego[None, :, State.HEADING], ego[None, :, 3], ego[None, :, 4],
                            others[..., State.XY], others[..., State.HEADING], others[..., 3], others[..., 4])
    return overlap & valid


def first_collision(ego: np.ndarray, others: np.ndarray, valid: np.ndarray,
                    excused: np.ndarray | None = None) -> tuple[int, int]:
    """``(step, agent row)`` of the first overlap of the ego box ``ego [N, 9]`` with an agent of
    ``others [A, N, 9]`` valid at that step, or ``(-1, -1)``. Agents overlapping at step 0 are
    ignored, and so are the (agent, step) pairs marked in ``excused [A, N]`` (the overlaps the
    logged driver had at those steps)."""
    overlap = overlaps(ego, others, valid)
    if excused is not None:
        overlap &= ~excused
    overlap[overlap[:, 0]] = False
    hits = np.argwhere(overlap)
    if hits.size == 0:
        return -1, -1
    first = hits[np.argmin(hits[:, 1])]
    return int(first[1]), int(first[0])


def _bumper(ego: np.ndarray, sign: float) -> tuple[np.ndarray, float]:
    """Centre and heading of the front (``sign`` 1) or rear (-1) bumper strip of the ego box."""
    heading = float(ego[State.HEADING])
    offset = sign * (float(ego[3]) - BUMPER_DEPTH) / 2.0
    return ego[State.XY] + offset * np.array([math.cos(heading), math.sin(heading)]), heading


def collision_kind(ego: np.ndarray, other: np.ndarray) -> str:
    """nuPlan's type of a contact between the ego box ``ego [9]`` and another agent's ``other
    [9]`` at one step: ``ego_stopped`` (the ego slower than :data:`STOPPED_SPEED`),
    ``other_stopped``, ``front`` (the other box touches the ego's front bumper strip), ``rear``
    (its rear strip and not the front), ``lateral`` (neither)."""
    if np.hypot(*ego[State.VELOCITY]) < STOPPED_SPEED:
        return "ego_stopped"
    if np.hypot(*other[State.VELOCITY]) < STOPPED_SPEED:
        return "other_stopped"

    def touches(sign: float) -> bool:
        centre, heading = _bumper(ego, sign)
        return bool(boxes_overlap(centre, np.float64(heading), np.float64(BUMPER_DEPTH), ego[4],
                                  other[State.XY], other[State.HEADING], other[3], other[4]))

    if touches(1.0):
        return "front"
    return "rear" if touches(-1.0) else "lateral"


def resolve_contacts(ego: np.ndarray, others: np.ndarray, valid: np.ndarray, excused: np.ndarray,
                     rule: FailureRule) -> tuple[int, int, str, list[tuple[int, int, str]]]:
    """The first collision that fails the scenario under ``rule`` — ``(step, agent row, kind)``,
    ``(-1, -1, "")`` when none — and the contacts before it the ego was not at fault for, as
    ``(step, row, kind)``. ``excused [A, N]`` is updated in place: an agent that touched the ego
    without its fault is excused from that step on."""
    contacts = []
    while True:
        step, row = first_collision(ego, others, valid, excused)
        if step < 0:
            return -1, -1, "", contacts
        kind = collision_kind(ego[step], others[row, step])
        if rule.fails(kind):
            return step, row, kind, contacts
        excused[row, step:] = True
        contacts.append((step, row, kind))


def box_corners(state: np.ndarray) -> np.ndarray:
    """Corners ``[..., 4, 2]`` of the boxes of states ``[..., 9]``."""
    c, s = np.cos(state[..., State.HEADING]), np.sin(state[..., State.HEADING])
    hl, hw = state[..., 3] / 2, state[..., 4] / 2
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], np.float64)
    dx, dy = signs[:, 0] * hl[..., None], signs[:, 1] * hw[..., None]
    return np.stack([state[..., 0, None] + c[..., None] * dx - s[..., None] * dy,
                     state[..., 1, None] + s[..., None] * dx + c[..., None] * dy], -1)


def _segments(features: MapFeatures, kind: MapFeatureType) -> tuple[np.ndarray, np.ndarray]:
    starts, ends = [], []
    for i in np.flatnonzero(features.types == kind):
        line = features.polyline(int(i))[:, :2]
        if len(line) >= 2:
            starts.append(line[:-1])
            ends.append(line[1:])
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(starts), np.concatenate(ends)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def offroad_steps(ego: np.ndarray, features: MapFeatures, max_lane_distance: float = 6.0) -> np.ndarray:
    """``[N]``: whether the ego box ``ego [N, 9]`` is off the drivable area at each step (rule in
    the module doc). A map without lanes gives all False (nothing to judge by)."""
    lane_a, lane_b = _segments(features, MapFeatureType.LANE)
    if lane_a.shape[0] == 0:
        return np.zeros(ego.shape[0], bool)
    corners = box_corners(ego).reshape(-1, 2)
    reach = max_lane_distance + 10.0
    lo, hi = corners.min(0) - reach, corners.max(0) + reach
    near = np.all((np.minimum(lane_a, lane_b) <= hi) & (np.maximum(lane_a, lane_b) >= lo), axis=1)
    lane_a, lane_b = lane_a[near], lane_b[near]
    if lane_a.shape[0] == 0:
        return np.ones(ego.shape[0], bool)
    seg = lane_b - lane_a
    rel = corners[:, None] - lane_a[None]
    u = np.clip((rel * seg).sum(-1) / np.maximum((seg ** 2).sum(-1), 1e-12), 0.0, 1.0)
    foot = lane_a[None] + u[..., None] * seg[None]
    dist = np.hypot(*(corners[:, None] - foot).transpose(2, 0, 1))
    nearest = np.argmin(dist, axis=1)
    anchor = foot[np.arange(corners.shape[0]), nearest]
    off = dist[np.arange(corners.shape[0]), nearest] > max_lane_distance
    edge_a, edge_b = _segments(features, MapFeatureType.ROAD_EDGE)
    if edge_a.shape[0]:
        keep = np.all((np.minimum(edge_a, edge_b) <= hi) & (np.maximum(edge_a, edge_b) >= lo), axis=1)
        edge_a, edge_b = edge_a[keep], edge_b[keep]
    if edge_a.shape[0]:
        # Proper crossing of segment anchor -> corner with each edge segment (orientation tests).
        d = corners - anchor
        e = edge_b - edge_a
        o1 = _cross(d[:, None], edge_a[None] - anchor[:, None])
        o2 = _cross(d[:, None], edge_b[None] - anchor[:, None])
        o3 = _cross(e[None], anchor[:, None] - edge_a[None])
        o4 = _cross(e[None], corners[:, None] - edge_a[None])
        crosses = ((o1 * o2) < 0) & ((o3 * o4) < 0)
        off |= crosses.any(axis=1)
    return off.reshape(ego.shape[0], 4).any(axis=1)


def kinematic_infeasible(ego: np.ndarray, dt: float = STEP_SECONDS) -> np.ndarray:
    """``[N - 1]``: Waymax's kinematic infeasibility of each transition of ``ego [N, 9]``."""
    speed = np.hypot(ego[:, 7], ego[:, 8])
    accel = np.diff(speed) / dt
    moving = speed > WAYMAX_MIN_SPEED
    # Both yaws from the velocity where moving (Waymax takes the first from the box heading): a
    # logged box heading a few degrees off the direction of motion (2-8 degrees in the WOMD
    # samples) would otherwise read as steering beyond 0.3 1/m at walking speeds.
    yaw = np.where(moving, np.arctan2(ego[:, 8], ego[:, 7]), ego[:, State.HEADING])
    with np.errstate(divide="ignore", invalid="ignore"):
        curvature = wrap_angle(yaw[1:] - yaw[:-1]) / (speed[:-1] * dt + 0.5 * accel * dt ** 2)
    curvature = np.where(moving[:-1] & moving[1:], curvature, 0.0)
    return (np.abs(accel) > WAYMAX_MAX_ACCEL + 1e-3) | (np.abs(curvature) > WAYMAX_MAX_CURVATURE + 1e-3)


def comfort_metrics(ego: np.ndarray, dt: float = STEP_SECONDS) -> dict[str, float]:
    """Extremes of the ego's longitudinal / lateral acceleration, jerk, yaw rate and yaw
    acceleration (Savitzky-Golay derivatives), and ``comfortable`` against
    :data:`COMFORT_BOUNDS`."""
    from scipy.signal import savgol_filter

    n = ego.shape[0]
    if n < 3:
        return {"comfortable": True, "max_abs_lon_accel": 0.0, "max_abs_lat_accel": 0.0, "max_abs_jerk": 0.0,
                "max_abs_yaw_rate": 0.0}
    window = min(5, n if n % 2 else n - 1)

    def derivative(y: np.ndarray, order: int) -> np.ndarray:
        return savgol_filter(y, window_length=window, polyorder=min(2, window - 1), deriv=order, delta=dt)

    speed = np.hypot(ego[:, 7], ego[:, 8])
    heading = np.unwrap(ego[:, State.HEADING])
    lon_accel = derivative(speed, 1)
    yaw_rate = derivative(heading, 1)
    yaw_accel = derivative(heading, 2)
    lat_accel = speed * yaw_rate
    lon_jerk = derivative(lon_accel, 1)
    jerk = derivative(np.hypot(lon_accel, lat_accel), 1)
    b = COMFORT_BOUNDS
    comfortable = bool(np.all(lon_accel >= b["min_lon_accel"]) and np.all(lon_accel <= b["max_lon_accel"])
                       and np.all(np.abs(lat_accel) <= b["max_abs_lat_accel"])
                       and np.all(np.abs(jerk) <= b["max_abs_jerk"])
                       and np.all(np.abs(lon_jerk) <= b["max_abs_lon_jerk"])
                       and np.all(np.abs(yaw_rate) <= b["max_abs_yaw_rate"])
                       and np.all(np.abs(yaw_accel) <= b["max_abs_yaw_accel"]))
    return {"comfortable": comfortable, "max_abs_lon_accel": float(np.abs(lon_accel).max()),
            "max_abs_lat_accel": float(np.abs(lat_accel).max()), "max_abs_jerk": float(np.abs(jerk).max()),
            "max_abs_yaw_rate": float(np.abs(yaw_rate).max())}


def scenario_outcome(*, scenario_id: str, planner: str, agents: str, alpha: float, ego: np.ndarray,
                     others: np.ndarray, others_valid: np.ndarray, others_ids: np.ndarray, logged_ego: np.ndarray,
                     excused: np.ndarray, route: np.ndarray, features: MapFeatures, rule: FailureRule,
                     end: str, kind: str = "other", open_loop: OpenLoop = OpenLoop()) -> ScenarioOutcome:
    """The :class:`ScenarioOutcome` of executed ego states ``ego [N, 9]`` (step 0 = the start), the other
    agents' ``others [A, N, 9]`` / ``others_valid [A, N]`` (track ids ``others_ids``), the
    logged AV's states over the same steps ``logged_ego [N, 9]`` and the logged overlaps
    ``excused [A, N]`` (:func:`first_collision`); contacts are judged by ``rule``
    (:func:`resolve_contacts`). ``kind`` (a :data:`~motionscale.closedloop.taxonomy.KINDS` label)
    and ``open_loop`` are recorded as given."""
    steps = ego.shape[0] - 1
    step, row, hit_kind, contacts = resolve_contacts(ego, others, others_valid, np.array(excused, bool), rule)
    start_s = float(arc_length(route, ego[0, State.XY]))
    progress = float(arc_length(route, ego[-1, State.XY])) - start_s
    logged = float(arc_length(route, logged_ego[-1, State.XY])) - start_s
    verdict = rule.progress_verdict(progress, logged)
    collided = step >= 0
    failure = "collision" if collided else (verdict or "")
    off = offroad_steps(ego, features, rule.max_lane_distance)
    infeasible = kinematic_infeasible(ego)
    comfort = comfort_metrics(ego)
    return ScenarioOutcome(
        scenario_id=scenario_id, kind=kind, planner=planner, agents=agents, alpha=float(alpha), steps=steps,
        seconds=round(steps * STEP_SECONDS, 3), end=end, failed=bool(failure), failure=failure,
        collision=collided, collision_step=step, collision_track=int(others_ids[row]) if collided else -1,
        collision_kind=hit_kind, contacts_not_at_fault=len(contacts),
        progress=round(progress, 3), logged_progress=round(logged, 3), offroad=bool(off.any()),
        offroad_fraction=round(float(off.mean()), 4),
        kinematic_infeasible_fraction=round(float(infeasible.mean()) if infeasible.size else 0.0, 4),
        comfortable=comfort["comfortable"],
        **{k: round(v, 3) for k, v in comfort.items() if k != "comfortable"},
        **{k: round(v, 4) for k, v in asdict(open_loop).items()})


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (``(0, 1)`` for no trials)."""
    if trials == 0:
        return 0.0, 1.0
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    # At 0 or n successes the bound is exactly 0 or 1 (the formula leaves a rounding residue).
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def _failures(outcomes: list[ScenarioOutcome]) -> dict:
    """``{scenarios, failed, eta, collision, more_progress, less_progress}`` of ``outcomes``."""
    n, failed = len(outcomes), sum(o.failed for o in outcomes)
    return {"scenarios": n, "failed": failed, "eta": round(failed / n, 4) if n else None,
            **{kind: sum(o.failure == kind for o in outcomes) for kind in FAILURE_KINDS}}


def open_loop_summary(outcomes: list[ScenarioOutcome]) -> dict:
    """Means of the open-loop measures over the scenarios where each is defined (None where none
    is), ``scenarios`` with a plan measured, and ``ade_ratio``: the planner's mean ADE over
    constant velocity's on the scenarios where both are defined."""
    values = {name: np.array([getattr(o, name) for o in outcomes], np.float64) for name in OPEN_LOOP_FIELDS}

    def mean(x: np.ndarray) -> float | None:
        x = x[np.isfinite(x)]
        return round(float(x.mean()), 4) if x.size else None

    both = np.isfinite(values["open_loop_ade"]) & np.isfinite(values["cv_ade"])
    cv = mean(values["cv_ade"][both])
    return {"scenarios": int(np.isfinite(values["open_loop_ade"]).sum()),
            **{name: mean(x) for name, x in values.items()},
            "ade_ratio": round(mean(values["open_loop_ade"][both]) / cv, 4) if cv else None}


def eta_summary(outcomes: list[ScenarioOutcome], confidence: float = 0.95) -> dict:
    """``{scenarios, failed, eta, eta_ci, failures: {collision, more_progress, less_progress},
    metrics: {...}, by_kind: {kind: {scenarios, failed, eta, collision, more_progress,
    less_progress}}, open_loop: {...}}``: eta is the share of failed scenarios, ``eta_ci`` its
    Wilson interval; metrics are means over scenarios (rates for the booleans); ``by_kind`` has
    every :data:`~motionscale.closedloop.taxonomy.KINDS` label; ``open_loop`` is
    :func:`open_loop_summary`."""
    n = len(outcomes)
    total = _failures(outcomes)
    low, high = wilson_interval(total["failed"], n, confidence)

    def mean(name: str) -> float | None:
        return round(float(np.mean([float(getattr(o, name)) for o in outcomes])), 4) if n else None

    metrics = {name: mean(name) for name in (
        "collision", "contacts_not_at_fault", "offroad", "offroad_fraction", "kinematic_infeasible_fraction",
        "comfortable", "progress",
        "logged_progress", "seconds", "max_abs_lon_accel", "max_abs_lat_accel", "max_abs_jerk", "max_abs_yaw_rate")}
    return {"scenarios": n, "failed": total["failed"], "eta": total["eta"],
            "eta_ci": [round(low, 4), round(high, 4)], "confidence": confidence,
            "failures": {kind: total[kind] for kind in FAILURE_KINDS}, "metrics": metrics,
            "by_kind": {kind: _failures([o for o in outcomes if o.kind == kind]) for kind in KINDS},
            "open_loop": open_loop_summary(outcomes)}
