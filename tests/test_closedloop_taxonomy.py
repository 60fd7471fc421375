"""The scenario taxonomy, the open-loop measures of a plan and the mined calibration scenes: each
kind built on purpose is recognised (and not changed by the order of the other agents), a plan
equal to the log has ADE 0 while constant velocity's on a circle is the hand-computed chord gap,
and mining covers every interesting kind with disjoint calibration and evaluation sets."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from motionscale.closedloop.openloop import open_loop_measures
from motionscale.closedloop.outcomes import FailureRule, eta_summary, scenario_outcome
from motionscale.closedloop.route import extend_route, scene_route
from motionscale.closedloop.settings import SimSettings
from motionscale.closedloop.simulator import LogAgents, LogPlanner, PlanRecord, run_scenario
from motionscale.closedloop.taxonomy import INTERESTING, KINDS, mine_scenes, scenario_kind
from motionscale.data.scene import MapFeatures, MapFeatureType, Scene, State, Tracks
from motionscale.errors import DataError

from factories import straight_state

STEPS, CURRENT, HORIZON = 120, 10, 100  # 12 s logs, 10 s simulated after a 1 s history


def _map(junction: bool = False) -> MapFeatures:
    """A straight two-lane road along +x (lanes at y = 0 and 3.5); with ``junction`` the stretch
    x in [40, 60] of the y = 0 lane is a junction connector (``interpolating``)."""
    x = np.linspace(-100.0, 400.0, 101)
    if junction:
        pieces = [(-100.0, 40.0), (40.0, 60.0), (60.0, 400.0)]
        lines = [np.stack([np.linspace(a, b, 30), np.zeros(30)], -1) for a, b in pieces]
        exits = [[1], [2], []]
    else:
        lines, exits = [np.stack([x, np.zeros_like(x)], -1)], [[]]
    lines.append(np.stack([x, np.full_like(x, 3.5)], -1))
    exits.append([])
    interpolating = [False, True, False, False] if junction else [False, False]
    return MapFeatures.from_polylines(list(range(len(lines))), [MapFeatureType.LANE] * len(lines), lines,
                                      interpolating=interpolating, exit_lanes=exits)


def _accelerating(accel: float) -> np.ndarray:
    """``[STEPS, 9]``: standing at the origin heading +x until the current step, then ``accel`` m/s^2."""
    state = straight_state(STEPS, CURRENT, (0.0, 0.0), 0.0, 0.0)
    t = np.clip((np.arange(STEPS) - CURRENT) * 0.1, 0.0, None)
    state[:, 0] = 0.5 * accel * t ** 2
    state[:, 7] = accel * t
    return state


def _circle(radius: float, speed: float) -> np.ndarray:
    """``[STEPS, 9]``: driving counter-clockwise at ``speed`` on a circle of ``radius`` centred at
    (0, radius), through the origin heading +x at the current step (exact velocities)."""
    theta = speed * (np.arange(STEPS) - CURRENT) * 0.1 / radius
    state = straight_state(STEPS, CURRENT, (0.0, 0.0), 0.0, speed)
    state[:, 0], state[:, 1] = radius * np.sin(theta), radius * (1.0 - np.cos(theta))
    state[:, State.HEADING] = theta
    state[:, 7], state[:, 8] = speed * np.cos(theta), speed * np.sin(theta)
    return state


def _scene(av: np.ndarray, others: list[np.ndarray], *, junction: bool = False, name: str = "a") -> Scene:
    """The AV (row 0) and ``others`` on :func:`_map`, plus a parked car far off the road."""
    parked = straight_state(STEPS, CURRENT, (200.0, 40.0), 1.0, 0.0)
    states = np.stack([av, *others, parked])
    n = len(states)
    tracks = Tracks(states, np.ones((n, STEPS), bool), np.arange(1, n + 1), np.ones(n, np.int8))
    return Scene(name.rjust(16, "0"), np.arange(STEPS) * 0.1, CURRENT, tracks, 0, np.array([0]),
                 map_features=_map(junction), source="test")


def _kind(scene: Scene) -> str:
    return scenario_kind(scene, scene_route(scene), HORIZON)


def _scenes() -> dict[str, Scene]:
    """One scene built for each kind, and the near misses each rule must not take."""
    cruise = straight_state(STEPS, CURRENT, (0.0, 0.0), 0.0, 8.0)
    # Braking from 8 m/s at 2 m/s^2 from the current step on, down to 2 m/s.
    braking = cruise.copy()
    t = np.clip((np.arange(STEPS) - CURRENT) * 0.1, 0.0, 3.0)
    braking[:, 0] = np.where(np.arange(STEPS) < CURRENT, braking[:, 0], 8.0 * t - t ** 2)
    late = np.arange(STEPS) - CURRENT > 30
    braking[late, 0] = braking[CURRENT + 30, 0] + 2.0 * (np.arange(STEPS)[late] - CURRENT - 30) * 0.1
    braking[:, 7] = np.where(np.arange(STEPS) < CURRENT, 8.0, np.where(late, 2.0, 8.0 - 2 * t))
    slow_ahead = straight_state(STEPS, CURRENT, (20.0, 0.0), 0.0, 7.5)
    fast_ahead = straight_state(STEPS, CURRENT, (20.0, 0.0), 0.0, 14.0)
    slow_beside = straight_state(STEPS, CURRENT, (15.0, 3.5), 0.0, 3.0)
    slow_far = straight_state(STEPS, CURRENT, (45.0, 0.0), 0.0, 3.0)
    slow_behind = straight_state(STEPS, CURRENT, (-6.0, 0.0), 0.0, 3.0)
    return {
        "standing_start": _scene(_accelerating(1.5), [slow_beside], name="1"),
        "creeping_in_place": _scene(_accelerating(0.04), [], name="2"),  # 2 m in 10 s: still standing
        "turn": _scene(_circle(30.0, 8.0), [], name="3"),
        "through_junction": _scene(cruise, [], junction=True, name="4"),
        "follows": _scene(cruise, [slow_ahead, slow_beside], name="5"),
        "brakes": _scene(braking, [fast_ahead], name="6"),
        # Faster ahead, slow beside, slow beyond 30 m, slow behind: none limits it.
        "pulling_away": _scene(cruise, [fast_ahead, slow_beside, slow_far, slow_behind], name="7"),
        "stopped": _scene(straight_state(STEPS, CURRENT, (0.0, 0.0), 0.0, 0.0), [slow_beside], name="8"),
    }


EXPECTED = {"standing_start": "standing_start", "creeping_in_place": "other", "turn": "junction_turn",
            "through_junction": "junction_turn", "follows": "lead_vehicle", "brakes": "lead_vehicle",
            "pulling_away": "lane_keeping", "stopped": "other"}


def test_each_kind_built_on_purpose_is_recognised():
    kinds = {name: _kind(scene) for name, scene in _scenes().items()}
    assert kinds == EXPECTED
    assert set(kinds.values()) == set(KINDS)
    # The same straight drive off the junction map is plain lane keeping: the connector made it a junction.
    cruise = _scenes()["through_junction"]
    assert _kind(_scene(cruise.tracks.state[0], [])) == "lane_keeping"


def test_kinds_read_the_simulated_horizon_only():
    # The turn: 8 m/s on a 30 m circle turns 30 degrees after 30 / 8 * pi / 6 = 1.96 s.
    turn = _scenes()["turn"]
    assert scenario_kind(turn, scene_route(turn), 15) == "lane_keeping"
    assert scenario_kind(turn, scene_route(turn), 25) == "junction_turn"


def test_the_order_of_the_other_agents_does_not_change_the_kind():
    rng = np.random.default_rng(0)
    for name, scene in _scenes().items():
        for _ in range(3):
            order = rng.permutation(scene.num_tracks)
            tracks = Tracks(scene.tracks.state[order], scene.tracks.valid[order], scene.tracks.ids[order],
                            scene.tracks.object_type[order])
            av = int(np.flatnonzero(order == 0)[0])
            shuffled = Scene(scene.scenario_id, scene.timestamps, CURRENT, tracks, av, np.array([av]),
                             map_features=scene.map_features, source="test")
            assert _kind(shuffled) == EXPECTED[name], name


def _logged_plan(scene: Scene) -> np.ndarray:
    """The logged AV at the current step + 5 i, i = 1..16: ``[16, 2]``."""
    return scene.tracks.state[0, CURRENT + 5 * np.arange(1, 17), :2]


def test_a_plan_equal_to_the_log_has_no_error_and_constant_velocity_misses_the_circle():
    # A quarter circle in 8 s: at 8 s the log heads +y, so a shift along x is lateral there.
    speed = 8.0
    radius = speed * 8.0 / (math.pi / 2)
    scene = _scene(_circle(radius, speed), [])
    logged = _logged_plan(scene)
    rollouts = np.stack([logged, logged + [3.0, 0.0], logged + [0.0, 3.0]]).astype(np.float32)
    exact = open_loop_measures(scene, PlanRecord(CURRENT, rollouts, 0))
    assert exact.open_loop_ade == pytest.approx(0.0, abs=1e-5) and exact.open_loop_miss == 0.0
    lateral = open_loop_measures(scene, PlanRecord(CURRENT, rollouts, 1))
    longitudinal = open_loop_measures(scene, PlanRecord(CURRENT, rollouts, 2))
    assert lateral.open_loop_ade == pytest.approx(3.0, abs=1e-5) and lateral.open_loop_min_ade == pytest.approx(
        0.0, abs=1e-5)
    # The 8 s thresholds, 3 m lateral and 6 m longitudinal, scale by 0.5 + 0.5 (8 - 1.4) / (11 - 1.4)
    # = 0.84 at 8 m/s: 3 m across misses (> 2.53 m), 3 m along does not (< 5.06 m).
    assert (lateral.open_loop_miss, longitudinal.open_loop_miss) == (1.0, 0.0)
    # Constant velocity: straight along +x at 8 m/s, against the circle, at t = 0.5 .. 8 s.
    t = np.arange(1, 17) * 0.5
    angle = speed * t / radius
    gap = np.hypot(speed * t - radius * np.sin(angle), radius * (1 - np.cos(angle)))
    assert exact.cv_ade == pytest.approx(gap.mean(), rel=1e-9)
    assert exact.cv_miss == 1.0  # a quarter circle ends 47 m off the straight line
    # No plan (a baseline planner): only constant velocity is measured.
    none = open_loop_measures(scene, None)
    assert math.isnan(none.open_loop_ade) and math.isnan(none.open_loop_miss) and none.cv_ade == exact.cv_ade


def test_open_loop_measures_skip_the_logged_steps_that_are_not_valid():
    scene = _scene(_circle(30.0, 8.0), [])
    valid = scene.tracks.valid.copy()
    valid[0, CURRENT + 41:] = False  # the log stops after 4 s: no 8 s step
    cut = Scene(scene.scenario_id, scene.timestamps, CURRENT, Tracks(scene.tracks.state, valid, scene.tracks.ids,
                                                                       scene.tracks.object_type), 0, np.array([0]),
                map_features=scene.map_features, source="test")
    logged = _logged_plan(scene)
    wrong_later = logged.copy()
    wrong_later[8:] += 50.0  # wrong only where the log is not valid
    measures = open_loop_measures(cut, PlanRecord(CURRENT, wrong_later[None].astype(np.float32), 0))
    assert measures.open_loop_ade == pytest.approx(0.0, abs=1e-5)
    assert math.isnan(measures.open_loop_miss) and math.isnan(measures.cv_miss)


def test_the_simulation_records_the_kind_and_the_summary_breaks_eta_down_by_kind():
    scenes = _scenes()
    outcome, _ = run_scenario(scenes["follows"], LogPlanner(), LogAgents(), SimSettings(seconds=HORIZON / 10))
    assert outcome.kind == "lead_vehicle" and not outcome.failed
    assert math.isnan(outcome.open_loop_ade) and outcome.cv_ade == pytest.approx(0.0, abs=1e-6)  # CV is the log here
    route = extend_route(np.array([[0.0, 0.0], [500.0, 0.0]]))
    features = _map()

    def judged(kind: str, speed: float):
        ego = straight_state(31, 0, (0.0, 0.0), 0.0, speed)
        return scenario_outcome(scenario_id=f"{kind}{speed}", planner="p", agents="log", alpha=0.0, ego=ego,
                                others=np.zeros((0, 31, 9)), others_valid=np.zeros((0, 31), bool),
                                others_ids=np.zeros(0, np.int64),
                                logged_ego=straight_state(31, 0, (0.0, 0.0), 0.0, 10.0),
                                excused=np.zeros((0, 31), bool), route=route, features=features, rule=FailureRule(),
                                end="completed", kind=kind)

    outcomes = [judged("standing_start", 3.0), judged("standing_start", 10.0), judged("junction_turn", 20.0), outcome]
    summary = eta_summary(outcomes)
    assert list(summary["by_kind"]) == list(KINDS)
    assert summary["by_kind"]["standing_start"] == {"scenarios": 2, "failed": 1, "eta": 0.5, "collision": 0,
                                                    "more_progress": 0, "less_progress": 1}
    assert summary["by_kind"]["junction_turn"]["more_progress"] == 1
    assert summary["by_kind"]["lead_vehicle"]["eta"] == 0.0 and summary["by_kind"]["other"]["eta"] is None
    assert sum(row["failed"] for row in summary["by_kind"].values()) == summary["failed"]
    assert summary["open_loop"]["scenarios"] == 0 and summary["open_loop"]["open_loop_ade"] is None


def test_mining_covers_the_interesting_kinds_first_with_distinct_scenes():
    kinds = ["lane_keeping"] * 5 + ["junction_turn"] * 3 + ["standing_start", "other", "lead_vehicle"]
    assert mine_scenes(kinds, 4) == [5, 6, 8, 10]  # one of each interesting kind, then round robin
    assert mine_scenes(kinds, 7) == [0, 5, 6, 7, 8, 9, 10]  # then the rest, round robin
    assert mine_scenes(kinds, 50) == list(range(len(kinds)))
    rng = np.random.default_rng(1)
    for _ in range(200):
        labels = list(rng.choice(KINDS, size=int(rng.integers(1, 30)), p=[0.1, 0.3, 0.1, 0.4, 0.1]))
        count = int(rng.integers(1, 35))
        chosen = mine_scenes(labels, count)
        assert len(set(chosen)) == len(chosen) == min(count, len(labels)) and chosen == sorted(chosen)
        present = {k for k in labels if k in INTERESTING}
        picked = {labels[i] for i in chosen}
        if count >= len(present):
            assert present <= picked
        interesting = sum(k in INTERESTING for k in labels)
        assert sum(labels[i] in INTERESTING for i in chosen) == min(count, interesting)


def test_the_study_calibrates_on_mined_scenes_and_evaluates_on_the_others(tmp_path):
    from motionscale.closedloop.evaluation import read_slice
    from motionscale.data.sources import write_scenes
    from motionscale.study.analyses.closedloop import ClosedLoopSettings, scene_sets

    scenes = _scenes()
    # Plain cruising first, so the first scenes in order are not the interesting ones.
    order = ["pulling_away", "stopped", "creeping_in_place", "follows", "turn", "through_junction", "standing_start",
             "brakes"]
    path = tmp_path / "scenes.tfrecord"
    write_scenes(path, [scenes[name] for name in order])
    ids = {name: scenes[name].scenario_id for name in order}
    settings = ClosedLoopSettings(scenes=(str(path),), calibration=3, evaluation=4,
                                  sim=SimSettings(seconds=HORIZON / 10))
    calibration, evaluation = scene_sets([str(path)], settings)
    assert not set(calibration) & set(evaluation)
    assert calibration == [ids["follows"], ids["turn"], ids["standing_start"]]  # in the data's order
    assert evaluation == [ids[name] for name in ("pulling_away", "stopped", "creeping_in_place", "through_junction")]
    # The simulation reads exactly those scenes, in the data's order; an id not there is refused.
    assert [s.scenario_id for s in read_slice([str(path)], scenario_ids=evaluation[::-1])] == evaluation
    with pytest.raises(DataError, match="not in the data"):
        list(read_slice([str(path)], scenario_ids=["ffffffffffffffff"]))


def test_a_table_of_an_older_format_is_refused_by_name(tmp_path, capsys, womd_scenario_path):
    from motionscale.cli import main

    out = tmp_path / "cv"
    argv = ["sim", "run", "--planner", "constant-velocity", "--data", str(womd_scenario_path), "--out", str(out),
            "--seconds", "2", "--no-progress"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "kind" in printed and "open loop" in printed  # the per-kind table and the open-loop line
    table = out / "scenarios.csv"
    with open(table, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert rows[0]["kind"] in KINDS
    with open(table, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[k for k in rows[0] if k != "kind"], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "scenarios.csv" in err and "lacks the column(s) kind" in err
