"""The closed-loop simulator: plan selection, outcome rules, eta, calibration, determinism, SUMO in the loop."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motionscale.closedloop.calibration import AlphaSearch, CalibrationPoint, calibrate_alpha, choose_alpha
from motionscale.closedloop.outcomes import (FailureRule, collision_kind, eta_summary, first_collision,
                                             kinematic_infeasible, offroad_steps, scenario_outcome, wilson_interval)
from motionscale.closedloop.route import extend_route, point_at
from motionscale.closedloop.selection import select_plan
from motionscale.closedloop.settings import SimSettings
from motionscale.closedloop.simulator import (ConstantVelocityPlanner, LogAgents, LogPlanner, ModelPlanner,
                                              run_scenario, scenario_seed, spline_states)
from motionscale.data.route import arc_length
from motionscale.data.scene import MapFeatures, MapFeatureType, Scene, State, Tracks
from motionscale.errors import ConfigError

from factories import straight_state

STRAIGHT = np.array([[0.0, 0.0], [500.0, 0.0]])


def _fan(ends: list[float], lateral: list[float] | None = None, steps: int = 16) -> np.ndarray:
    """Rollouts ``[R, steps, 2]`` going straight along +x to ``ends`` metres (at 2 Hz)."""
    lateral = lateral or [0.0] * len(ends)
    u = np.arange(1, steps + 1) / steps
    return np.stack([np.stack([end * u, np.full(steps, y)], -1) for end, y in zip(ends, lateral)])


# --- selection ----------------------------------------------------------------------------------

def test_consensus_wins_at_alpha_zero_and_progress_wins_at_large_alpha():
    # Five rollouts agree on ~40 m; one goes to 80 m, one stops at 10 m.
    rollouts = _fan([40.0, 41.0, 39.0, 40.5, 39.5, 80.0, 10.0])
    calm = select_plan(rollouts, STRAIGHT, alpha=0.0)
    assert calm.index == 0  # the medoid of the cluster: closest on average to all others
    np.testing.assert_allclose(calm.progress, [40, 41, 39, 40.5, 39.5, 80, 10])
    bold = select_plan(rollouts, STRAIGHT, alpha=5.0)
    assert bold.index == 5
    timid = select_plan(rollouts, STRAIGHT, alpha=-5.0)
    assert timid.index == 6


def test_selection_is_a_pure_function_of_its_inputs():
    rng = np.random.default_rng(3)
    rollouts = np.cumsum(rng.normal(1.0, 0.5, size=(32, 16, 2)), axis=1)
    first = select_plan(rollouts, STRAIGHT, 0.3)
    again = select_plan(rollouts.copy(), STRAIGHT.copy(), 0.3)
    assert first.index == again.index
    np.testing.assert_array_equal(first.score, again.score)
    # The consensus term is the mean ADE to all rollouts, itself included (zero to itself).
    i = 7
    expected = np.mean([np.linalg.norm(rollouts[i] - rollouts[j], axis=-1).mean() for j in range(32)])
    assert first.consensus[i] == pytest.approx(expected)


def test_route_progress_is_arc_length_along_a_bent_route():
    route = extend_route(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), extension=5.0)
    np.testing.assert_allclose(arc_length(route, np.array([[5.0, 1.0], [11.0, 4.0], [10.0, 13.0]])), [5.0, 14.0, 23.0])
    xy, heading = point_at(route, np.array(15.0))
    np.testing.assert_allclose(xy, [10.0, 5.0])
    assert heading == pytest.approx(np.pi / 2)


def test_arc_length_matches_the_nearest_point_of_a_densely_sampled_route():
    rng = np.random.default_rng(5)
    for _ in range(20):
        steps = np.stack([rng.uniform(1.0, 10.0, 30), rng.normal(0.0, 2.0, 30)], -1)  # heads along +x
        route = np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])
        chord = np.diff(route, axis=0)
        fine = np.concatenate([route[i] + np.linspace(0, 1, 400, endpoint=False)[:, None] * chord[i]
                               for i in range(len(chord))])
        fine_s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(fine, axis=0).T))])
        points = rng.uniform(route.min(0) - 20, route.max(0) + 20, size=(50, 2))
        dense = fine_s[np.argmin(((points[:, None] - fine[None]) ** 2).sum(-1), axis=1)]
        exact = arc_length(route, points)
        assert np.mean(np.abs(exact - dense) < 0.05) >= 0.95  # the rest: points equidistant from two bends


def test_spline_passes_the_plan_points_with_the_current_velocity_at_the_start():
    points = np.array([[5.0, 0.0], [10.0, 0.5], [15.0, 1.5]])
    xy, v = spline_states([0.0, 0.0], [10.0, 0.0], points, np.array([1e-9, 0.5, 1.0, 1.5, 2.0]))
    np.testing.assert_allclose(xy[1:4], points, atol=1e-9)
    np.testing.assert_allclose(v[0], [10.0, 0.0], atol=1e-6)
    # Past the last point: straight on at its tangent (the backward difference).
    np.testing.assert_allclose(xy[4], points[-1] + 0.5 * (points[-1] - points[-2]) / 0.5)


# --- outcomes -----------------------------------------------------------------------------------

def _track(at, heading, speed, steps=31, size=(4.5, 2.0, 1.6)):
    return straight_state(steps, 0, at, heading, speed, size=size)


def test_collision_found_at_the_first_overlapping_step():
    ego = _track((0.0, 0.0), 0.0, 10.0)  # 1 m per step along +x
    parked = _track((20.0, 0.0), 0.0, 0.0)  # centre 20 m ahead: boxes (4.5 m long) meet at x = 15.5
    beside = _track((20.0, 3.0), 0.0, 0.0)  # in the next lane: never overlaps
    others = np.stack([beside, parked])
    valid = np.ones(others.shape[:2], bool)
    step, row = first_collision(ego, others, valid)
    assert (step, row) == (16, 1)
    excused = np.zeros_like(valid)
    excused[1, 10:20] = True  # the logged AV overlapped it around then too
    assert first_collision(ego, others, valid, excused)[0] == 20
    assert first_collision(ego, others[:1], valid[:1]) == (-1, -1)


def _state(x, y, heading, speed, size=(4.5, 2.0, 1.6)):
    return _track((x, y), heading, speed, steps=1, size=size)[0]


def test_collision_kinds_follow_nuplan():
    ego = _state(0.0, 0.0, 0.0, 10.0)
    assert collision_kind(ego, _state(4.0, 0.0, 0.0, 5.0)) == "front"  # ego drives into a slower car ahead
    assert collision_kind(ego, _state(-4.0, 0.0, 0.0, 15.0)) == "rear"  # a faster car runs into the ego
    assert collision_kind(ego, _state(0.0, 2.0, -np.pi / 2, 5.0)) == "lateral"  # a crossing car hits its side
    # Side by side along its whole length it touches the front corner too: front, as nuPlan's bumper line.
    assert collision_kind(ego, _state(0.0, 1.8, 0.0, 9.0)) == "front"
    assert collision_kind(ego, _state(4.0, 0.0, 0.0, 0.0)) == "other_stopped"
    assert collision_kind(_state(0.0, 0.0, 0.0, 0.0), _state(-4.0, 0.0, 0.0, 8.0)) == "ego_stopped"
    # The bumpers turn with the ego: heading +y, a car at +y is in front.
    assert collision_kind(_state(0.0, 0.0, np.pi / 2, 10.0), _state(0.0, 4.0, np.pi / 2, 5.0)) == "front"


def _rear_ended(collisions: str, ego_speed: float = 3.0):
    """A slow ego (``ego_speed`` m/s) run into from behind by a log car at 10 m/s, 8 m back."""
    ego = _track((0.0, 0.0), 0.0, ego_speed)
    chaser = _track((-8.0, 0.0), 0.0, 10.0)[None]
    return scenario_outcome(scenario_id="s", planner="p", agents="log", alpha=0.0, ego=ego, others=chaser,
                            others_valid=np.ones(chaser.shape[:2], bool), others_ids=np.arange(1),
                            logged_ego=ego, excused=np.zeros(chaser.shape[:2], bool), route=extend_route(STRAIGHT),
                            features=_straight_map(), rule=FailureRule(collisions=collisions), end="completed")


def test_being_run_into_is_no_failure_unless_every_contact_counts():
    excused = _rear_ended("at-fault")
    assert not excused.failed and not excused.collision and excused.contacts_not_at_fault == 1
    counted = _rear_ended("any")
    assert counted.failed and counted.failure == "collision" and counted.collision_kind == "rear"
    # The same geometry with the ego faster than the car ahead: a front collision, at fault.
    ego = _track((0.0, 0.0), 0.0, 10.0)
    ahead = _track((8.0, 0.0), 0.0, 3.0)[None]
    hit = scenario_outcome(scenario_id="s", planner="p", agents="log", alpha=0.0, ego=ego, others=ahead,
                           others_valid=np.ones(ahead.shape[:2], bool), others_ids=np.arange(1), logged_ego=ego,
                           excused=np.zeros(ahead.shape[:2], bool), route=extend_route(STRAIGHT),
                           features=_straight_map(), rule=FailureRule(), end="completed")
    assert hit.failure == "collision" and hit.collision_kind == "front" and hit.contacts_not_at_fault == 0
    with pytest.raises(ConfigError, match="collision rule"):
        FailureRule(collisions="some")


def test_progress_failures_use_the_relative_and_absolute_thresholds():
    rule = FailureRule(relative=0.2, margin=5.0)
    assert rule.progress_verdict(100.0, 100.0) is None
    assert rule.progress_verdict(124.0, 100.0) is None  # within 20 % + 5 m
    assert rule.progress_verdict(126.0, 100.0) == "more_progress"
    assert rule.progress_verdict(74.0, 100.0) == "less_progress"
    assert rule.progress_verdict(4.0, 0.0) is None  # a stopped logged driver: creeping 4 m is no failure


def _straight_map(edges=True) -> MapFeatures:
    x = np.linspace(-50, 250, 61)
    lines = [np.stack([x, np.zeros_like(x)], -1)]
    types = [MapFeatureType.LANE]
    if edges:
        lines += [np.stack([x, np.full_like(x, -4.0)], -1), np.stack([x[::-1], np.full_like(x, 4.0)], -1)]
        types += [MapFeatureType.ROAD_EDGE, MapFeatureType.ROAD_EDGE]
    return MapFeatures.from_polylines(list(range(len(lines))), types, lines)


def test_offroad_when_a_corner_crosses_a_road_edge_or_no_lane_is_near():
    features = _straight_map()
    on_road = _track((0.0, 1.0), 0.0, 5.0, steps=5)
    over_edge = _track((0.0, 3.5), 0.0, 5.0, steps=5)  # left corners at y = 4.5, beyond the edge at 4
    np.testing.assert_array_equal(offroad_steps(on_road, features), False)
    np.testing.assert_array_equal(offroad_steps(over_edge, features), True)
    # Without road edges only the distance to the lanes tells: 20 m off the lane is off-road.
    far = _track((0.0, 20.0), 0.0, 5.0, steps=5)
    np.testing.assert_array_equal(offroad_steps(far, _straight_map(edges=False)), True)
    np.testing.assert_array_equal(offroad_steps(over_edge, _straight_map(edges=False)), False)


def test_kinematic_infeasibility_flags_an_impossible_speed_jump():
    ego = _track((0.0, 0.0), 0.0, 10.0, steps=6)
    assert not kinematic_infeasible(ego).any()
    ego[3, State.VELOCITY] = [13.0, 0.0]  # +3 m/s in 0.1 s: 30 m/s^2 > Waymax's 10.4
    assert kinematic_infeasible(ego).tolist() == [False, False, True, True, False]


def test_scenario_outcome_and_eta_summary():
    features = _straight_map()
    logged = _track((0.0, 0.0), 0.0, 10.0)
    none = np.zeros((0, 31, 9))

    def outcome(speed, others=none):
        return scenario_outcome(scenario_id=f"s{speed}", planner="p", agents="log", alpha=0.0,
                                ego=_track((0.0, 0.0), 0.0, speed), others=others,
                                others_valid=np.ones(others.shape[:2], bool), others_ids=np.arange(len(others)),
                                logged_ego=logged, excused=np.zeros(others.shape[:2], bool),
                                route=extend_route(STRAIGHT), features=features, rule=FailureRule(), end="completed")

    fast, slow, same = outcome(20.0), outcome(3.0), outcome(10.0)
    crash = outcome(10.0, others=_track((20.0, 0.0), 0.0, 0.0)[None])
    assert (fast.failure, slow.failure, same.failure, crash.failure) == ("more_progress", "less_progress", "",
                                                                       "collision")
    assert fast.progress == pytest.approx(60.0) and fast.logged_progress == pytest.approx(30.0)
    summary = eta_summary([fast, slow, same, crash])
    assert summary["failed"] == 3 and summary["eta"] == 0.75
    assert summary["failures"] == {"collision": 1, "more_progress": 1, "less_progress": 1}
    low, high = summary["eta_ci"]
    assert low < 0.75 < high


@pytest.mark.parametrize("failed,n", [(0, 10), (5, 10), (3, 40), (40, 40)])
def test_wilson_interval_contains_the_share(failed, n):
    low, high = wilson_interval(failed, n)
    assert 0.0 <= low <= failed / n <= high <= 1.0
    if failed == 5:  # the textbook value for 5 of 10 at 95 %
        assert (low, high) == pytest.approx((0.2366, 0.7634), abs=1e-4)


# --- calibration --------------------------------------------------------------------------------

def _policy_counts(bias: float):
    """evaluate_at(alpha) for a policy whose rollout fans sit ``bias`` metres off the logged
    progress: the selection rule picks from each scenario's fan, the failure rule judges it."""
    rng = np.random.default_rng(0)
    rule = FailureRule(relative=0.1, margin=2.0)
    scenarios = []
    for _ in range(30):
        logged = rng.uniform(30, 90)
        ends = logged + bias + rng.normal(0, 0.3 * logged, size=24)
        scenarios.append((logged, _fan(list(ends))))

    def evaluate_at(alpha: float) -> CalibrationPoint:
        verdicts = [rule.progress_verdict(float(fan[select_plan(fan, STRAIGHT, alpha).index, -1, 0]), logged)
                    for logged, fan in scenarios]
        return CalibrationPoint(alpha, verdicts.count("more_progress"), verdicts.count("less_progress"), len(verdicts))

    return evaluate_at


def test_calibration_gives_a_timid_policy_a_larger_alpha():
    alphas = [0.0, 0.05, 0.1, 0.2, 0.4, 0.8, 1.6]
    timid, points = choose_alpha(_policy_counts(-15.0), alphas)
    bold, _ = choose_alpha(_policy_counts(+5.0), alphas)
    assert timid > bold
    # More progress bonus: never fewer more-progress failures.
    more = [p.more for p in points]
    assert more == sorted(more)
    with pytest.raises(ConfigError):
        choose_alpha(_policy_counts(0.0), alphas, target=0.0)


# --- the simulator ------------------------------------------------------------------------------

def _road_scene(steps=60, current=10) -> Scene:
    """An AV at 8 m/s on a straight road, a car 40 m ahead at 8 m/s and a parked car beside."""
    states = np.stack([straight_state(steps, current, (0.0, 0.0), 0.0, 8.0),
                       straight_state(steps, current, (40.0, 0.0), 0.0, 8.0),
                       straight_state(steps, current, (30.0, 6.0), 0.0, 0.0)])
    tracks = Tracks(states, np.ones(states.shape[:2], bool), np.array([1, 2, 3]), np.ones(3, np.int8))
    return Scene("00000000000000aa", np.arange(steps) * 0.1, current, tracks, 0, np.array([0, 1]),
                 map_features=_straight_map(), source="test")


def test_log_replay_and_constant_velocity_on_a_womd_scenario(womd_scenario_path):
    from motionscale.data.sources import read_scenes

    scene = next(iter(read_scenes([womd_scenario_path])))
    log, _ = run_scenario(scene, LogPlanner(), LogAgents(), SimSettings())
    assert log.steps == 80 and log.seconds == 8.0  # WOMD: 9.1 s logs, 8 s after the history
    assert not log.failed and log.progress == pytest.approx(log.logged_progress)
    cv, _ = run_scenario(scene, ConstantVelocityPlanner(), LogAgents(), SimSettings(seconds=3.0))
    assert cv.steps == 30


def _tiny_planner(agents=1):
    import torch

    from motionscale.examples import preset
    from motionscale.model.config import ModelConfig
    from motionscale.model.inputs import modalities_for
    from motionscale.model.motionlm import MotionLM
    from motionscale.tokens.tokenizer import VerletTokenizer

    config = preset("womd", num_modeled_agents=agents, max_agents=8, max_roadgraph_segments=16, max_traffic_lights=2)
    cfg = ModelConfig(vocab_size=VerletTokenizer(config.tokens).vocab_size, num_agents=agents,
                      num_steps=config.future_steps, modalities=modalities_for(config), layers=1, width=16)
    torch.manual_seed(0)
    return MotionLM(cfg).eval(), config


def test_model_planner_is_deterministic_for_a_seed():
    model, config = _tiny_planner()
    scene = _road_scene()

    def run(seed):
        planner = ModelPlanner(model, config, rollouts=8, alpha=0.0, replan_every=2)
        outcome, world = run_scenario(scene, planner, LogAgents(), SimSettings(seconds=1.0, rollouts=8, seed=seed),
                                      pad=config.future_span + 1, record_plans=True)
        return outcome, world.state[world.ego, world.start:world.step + 1].copy(), world

    first, path, world = run(4)
    again, path_again, _ = run(4)
    other, path_other, _ = run(5)
    np.testing.assert_array_equal(path, path_again)
    assert first == again
    assert not np.array_equal(path, path_other)
    assert first.steps == 10 and len(world.plans) == 5
    assert world.plans[0].rollouts.shape == (8, 16, 2)
    # The executed pose 0.1 s in lies on the chosen plan's spline, starting at the logged velocity.
    plan = world.plans[0]
    xy, _ = spline_states(scene.tracks.xy[0, 10], scene.tracks.velocity[0, 10], plan.rollouts[plan.chosen],
                          np.array([0.1]))
    np.testing.assert_allclose(path[1, :2], xy[0], atol=1e-4)


def test_learned_agents_take_over_the_modeled_agents():
    from motionscale.closedloop.learned import ModelAgents

    model, config = _tiny_planner(agents=3)
    scene = _road_scene()
    _, world = run_scenario(scene, LogPlanner(), ModelAgents(model, config), SimSettings(seconds=1.0),
                            pad=config.future_span + 1)
    window = slice(world.start + 1, world.step + 1)
    assert world.valid[1:, window].all()
    moved = np.abs(world.state[1:, window, :2] - scene.tracks.state[1:, window, :2]).max()
    assert moved > 0.01  # no longer the log
    with pytest.raises(ConfigError):
        ModelAgents(*_tiny_planner(agents=1))


def test_gif_and_key_frames(tmp_path):
    from PIL import Image

    from motionscale.closedloop.render import save_animation, save_strip

    model, config = _tiny_planner()
    planner = ModelPlanner(model, config, rollouts=4, alpha=0.0, replan_every=5)
    _, world = run_scenario(_road_scene(), planner, LogAgents(), SimSettings(seconds=1.0), pad=config.future_span + 1,
                            record_plans=True)
    gif = save_animation(world, tmp_path / "loop.gif", every=5)
    with Image.open(gif) as image:
        assert image.n_frames == 3
    assert save_strip(world, tmp_path / "loop.png", frames=3).stat().st_size > 1000


def test_sim_run_cli_writes_the_table_resumes_and_refuses_other_settings(tmp_path, capsys, womd_scenario_path):
    from motionscale.cli import main

    out = tmp_path / "cv"
    argv = ["sim", "run", "--planner", "constant-velocity", "--data", str(womd_scenario_path), "--out", str(out),
            "--seconds", "2", "--no-progress", "--json"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["scenarios"] == 1 and set(summary["failures"]) == {"collision", "more_progress", "less_progress"}
    assert len((out / "scenarios.csv").read_text().splitlines()) == 2
    assert main(argv) == 0  # resumes: the scenario is in the table already
    assert json.loads(capsys.readouterr().out)["scenarios"] == 1
    assert main(argv[:-2] + ["--seconds", "3", "--no-progress"]) == 2
    assert "other settings (seconds)" in capsys.readouterr().err


class _Straight:
    """A planner of the protocol (none of the simulator's classes): on at 5 m/s along +x; records its calls."""

    name = "straight"

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def prepare(self, world, seed: int) -> None:
        self.calls.append(("prepare", world.log.scenario_id, seed))

    def act(self, world) -> np.ndarray:
        self.calls.append(("act", world.step))
        state = world.state[world.ego, world.step].copy()
        state[State.XY] += [0.5, 0.0]
        state[State.VELOCITY] = [5.0, 0.0]
        return state

    def close(self) -> None:
        self.calls.append(("close",))


class _Frozen:
    """Agents of the protocol: every other agent stands where it was at the start step."""

    name = "frozen"

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def prepare(self, world, seed: int) -> None:
        self.calls.append(("prepare", seed))
        world.take_over(world.others)

    def advance(self, world, ego_next) -> None:
        self.calls.append(("advance", world.step))
        for row in world.others:
            world.write(row, world.step + 1, world.state[row, world.step])

    def close(self) -> None:
        self.calls.append(("close",))


def test_run_scenario_takes_any_planner_and_agents_of_the_protocol():
    scene = _road_scene(steps=200)
    planner, agents = _Straight(), _Frozen()
    outcome, world = run_scenario(scene, planner, agents, SimSettings(seconds=1.0, seed=7), alpha=0.25)
    assert planner.calls[0] == ("prepare", scene.scenario_id, 7) and agents.calls[0] == ("prepare", 7)
    assert [c[1] for c in planner.calls[1:]] == list(range(10, 20)) == [c[1] for c in agents.calls[1:]]
    assert (outcome.planner, outcome.agents, outcome.alpha, outcome.steps) == ("straight", "frozen", 0.25, 10)
    np.testing.assert_allclose(world.state[0, 20, :2] - world.state[0, 10, :2], [5.0, 0.0])
    np.testing.assert_array_equal(world.state[1:, 20], world.state[1:, 10])  # frozen, not the log
    # The car 40 m ahead stands still: the ego drives into it (with its bumper: at fault), which ends the scenario.
    crash, world = run_scenario(scene, _Straight(), _Frozen(), SimSettings(seconds=15.0))
    assert crash.end == "collision" and crash.failure == "collision" and crash.collision_kind == "front"
    assert 60 < crash.steps < 80
    # run_scenario leaves closing to the owner: one planner and agents serve many scenarios.
    assert ("close",) not in planner.calls + agents.calls


def test_calibrate_alpha_gives_the_alphas_of_sim_calibrate(tmp_path, capsys, monkeypatch, womd_scenario_path):
    import motionscale.train.checkpoint as checkpoint
    from motionscale.cli import main

    tiny = _tiny_planner()
    monkeypatch.setattr(checkpoint, "load_trained_model", lambda run_dir, device="cpu": tiny)
    planner = str(tmp_path / "tiny")
    assert main(["sim", "calibrate", "--planner", planner, "--data", str(womd_scenario_path), "--out",
                 str(tmp_path / "cli"), "--alphas", "2,0", "--seconds", "1", "--rollouts", "4", "--replan-every", "5",
                 "--no-progress", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    result = calibrate_alpha([planner], [str(womd_scenario_path)], tmp_path / "function",
                             SimSettings(seconds=1.0, rollouts=4, replan_every=5), load_model=lambda name: tiny,
                             search=AlphaSearch(alphas=(0.0, 2.0)), progress=False)
    assert result.to_dict() == printed == json.loads((tmp_path / "cli" / "calibration.json").read_text())
    chosen = result.planners[planner]
    assert chosen.alpha == printed["planners"][planner]["alpha"] and [p.alpha for p in chosen.points] == [0.0, 2.0]
    for point, summary in zip(chosen.points, chosen.summaries):
        folder = f"tiny/alpha_{point.alpha:g}"
        assert summary["scenarios"] == point.scenarios == 1
        assert summary == json.loads((tmp_path / "cli" / folder / "summary.json").read_text())
        assert (tmp_path / "function" / folder / "scenarios.csv").read_text() == \
            (tmp_path / "cli" / folder / "scenarios.csv").read_text()


def test_simulate_gives_the_summary_of_sim_run_with_its_defaults(tmp_path, capsys, womd_scenario_path):
    from motionscale.cli import main
    from motionscale.closedloop.evaluation import simulate

    def no_model(name):
        raise AssertionError(f"a baseline loads no model ({name})")

    assert main(["sim", "run", "--planner", "constant-velocity", "--data", str(womd_scenario_path), "--out",
                 str(tmp_path / "cli"), "--seconds", "2", "--no-progress", "--json"]) == 0
    capsys.readouterr()
    result = simulate("constant-velocity", [str(womd_scenario_path)], tmp_path / "function", SimSettings(seconds=2.0),
                      load_model=no_model, progress=False)
    assert result.summary == json.loads((tmp_path / "cli" / "summary.json").read_text())
    assert result.pictures == ()
    # Flags left out are SimSettings' defaults: the report's R = 128, a replan every 0.1 s.
    recorded = result.summary["settings"]
    assert (recorded["rollouts"], recorded["replan_every"]) == (128, 1) == (SimSettings().rollouts,
                                                                           SimSettings().replan_every)


@pytest.mark.slow
def test_sumo_agents_replay_the_log_and_react(tmp_path):
    """A tiny synth run replayed in the loop: with the logged ego the SUMO agents retrace their
    log, and SUMO's own driver as the ego makes the logged progress."""
    pytest.importorskip("libsumo")
    from motionscale.closedloop.simulator import SumoPlanner
    from motionscale.closedloop.sumo import SumoAgents, SynthIndex
    from motionscale.data.sources import read_scenes
    from motionscale.synth.engine import SynthConfig, generate_dataset

    generate_dataset(SynthConfig(scenarios=2, seed=3, segment_seconds=8.0, shard_size=2, preset="city"), tmp_path,
                     show_progress=False)
    scene = next(iter(read_scenes([tmp_path])))
    agents = SumoAgents(SynthIndex(tmp_path))
    cfg = SimSettings(agents="sumo", seconds=4.0)
    log, world = run_scenario(scene, LogPlanner(), agents, cfg)
    window = slice(world.start, world.step + 1)
    both = world.valid[world.others, window] & scene.tracks.valid[world.others, window]
    vehicles = scene.tracks.object_type[world.others] == 1
    gap = np.hypot(*(world.state[world.others, window, :2] - scene.tracks.state[world.others, window, :2]).T).T
    assert np.median(gap[both & vehicles[:, None]]) < 0.05
    expert, _ = run_scenario(scene, SumoPlanner(), agents, cfg)
    assert expert.progress == pytest.approx(log.logged_progress, abs=0.5)
    agents.close()


def test_auto_agents_are_sumo_for_a_synth_folder_and_log_for_logged_scenes(tmp_path, womd_scenario_path):
    from motionscale.closedloop.evaluation import recorded_settings, resolve_agents

    (tmp_path / "manifest.json").write_text(json.dumps({"settings": {"format": "not-synth"}}))
    assert SimSettings().agents == "auto"
    assert resolve_agents("auto", [womd_scenario_path]) == "log"
    assert resolve_agents("auto", [str(tmp_path)]) == "log"  # a manifest of another kind
    assert resolve_agents("model:RUN", [womd_scenario_path]) == "model:RUN"
    assert recorded_settings("log", [womd_scenario_path], SimSettings(), 0.0, 0, None)["agents"] == "log"


def test_auto_agents_replay_sumo_on_synth_scenes(tmp_path):
    pytest.importorskip("libsumo")
    from motionscale.closedloop.evaluation import make_agents, resolve_agents
    from motionscale.closedloop.sumo import SumoAgents
    from motionscale.synth.engine import SynthConfig, generate_dataset

    generate_dataset(SynthConfig(scenarios=1, seed=3, segment_seconds=4.0, shard_size=1, preset="city"), tmp_path,
                     show_progress=False)
    assert resolve_agents("auto", [str(tmp_path)]) == "sumo"
    agents, _ = make_agents("auto", [str(tmp_path)], load_model=None)
    assert isinstance(agents, SumoAgents)
    agents.close()
