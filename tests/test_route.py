"""The planning route (data.route, the ``route`` modality) and the planner fine-tune (train --init):
routes of real WOMD, Argoverse 2 and SUMO scenes follow the logged driving, the fallback is named,
an attached route survives a rewritten ego track, and a fine-tune loads its init run's weights,
models the AV alone, records both budgets, resumes, and learns to read the route."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from motionscale.cli import main
from motionscale.data.route import RouteConfig, arc_length, route_of, scene_route, with_route
from motionscale.data.scene import LaneType, MapFeatures, MapFeatureType, ObjectType, Scene, State, Tracks
from motionscale.data.sources import read_scenes
from motionscale.data.tfrecord import write_records
from motionscale.data.womd import scene_to_scenario_bytes
from motionscale.errors import ConfigError
from motionscale.examples import MODALITIES, build_example, preset

LANE_WIDTH = 3.7  # m: a US lane; SUMO's default lane is 3.2 m


def _distance_to_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance of each of ``points [N, 2]`` to the polyline ``[P, 2]``."""
    a, chord = polyline[:-1], np.diff(polyline, axis=0)
    rel = points[:, None] - a[None]
    t = np.clip((rel * chord).sum(-1) / np.maximum((chord**2).sum(-1), 1e-12), 0, 1)
    return np.linalg.norm(rel - t[..., None] * chord, axis=-1).min(axis=1)


def _arc(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1))])


def _logged(scene: Scene) -> np.ndarray:
    av = scene.sdc_index
    return scene.tracks.xy[av][scene.tracks.valid[av]]


def _assert_follows_log(scene: Scene, width: float) -> None:
    """The route passes every logged AV position within half a lane (lane centres) and reaches the
    30 s horizon at the AV's top speed past its current position."""
    route = scene_route(scene)
    assert _distance_to_polyline(_logged(scene), route.points[:, :2]).max() < width / 2
    av = scene.sdc_index
    speed = np.linalg.norm(scene.tracks.state[av][scene.tracks.valid[av]][:, State.VELOCITY], axis=1).max()
    here = scene.tracks.xy[av, scene.current_index]
    arc = _arc(route.points)
    foot = arc[np.argmin(np.linalg.norm(route.points[:, :2] - here, axis=1))]
    assert arc[-1] - foot >= max(50.0, 30.0 * speed) - 1.0  # nearest vertex, not the foot point


@pytest.fixture(scope="module")
def womd_scenes(womd_scenario_path, womd_scenario_input_path):
    return {s.scenario_id: s for s in read_scenes([womd_scenario_path, womd_scenario_input_path])}


def test_arc_length_with_a_heading_takes_the_way_ahead_of_a_u_turn():
    # Out along +x for 20 m, a 4 m turn, back along -x 4 m to the left: the return leg is nearer a
    # point at y = 3 but heads the wrong way for an AV heading +x.
    u_turn = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 4.0], [0.0, 4.0]])
    point = np.array([10.0, 3.0])
    assert float(arc_length(u_turn, point)) == pytest.approx(34.0)  # nearest of all: the return leg
    assert float(arc_length(u_turn, point, heading=0.0)) == pytest.approx(10.0)
    assert float(arc_length(u_turn, point, heading=math.pi)) == pytest.approx(34.0)
    many = arc_length(u_turn, np.array([[[5.0, -1.0], [15.0, 0.5]]]), heading=0.0)
    assert many.shape == (1, 2) and many[0].tolist() == pytest.approx([5.0, 15.0])


def test_womd_route_follows_the_lanes_the_logged_av_drove(womd_scenes):
    scene = womd_scenes["ee519cf571686d19"]  # the AV drives 26 m through a right-hand curve
    route = scene_route(scene)
    assert route.source == "lanes" and route.lane_ids.size >= 2
    _assert_follows_log(scene, LANE_WIDTH)
    # The route's lanes are the map's lanes, chained by its exit links where one lane ends.
    mf = scene.map_features
    lanes = {int(i): k for k, i in enumerate(mf.ids)}
    assert all(mf.types[lanes[int(i)]] == MapFeatureType.LANE for i in route.lane_ids)
    linked = [int(b) in mf.lane_list("exit_lanes", lanes[int(a)]) for a, b in zip(route.lane_ids, route.lane_ids[1:])]
    assert np.mean(linked) >= 0.75, linked


def test_a_standing_av_still_gets_a_lane_route_ahead(womd_scenes):
    scene = womd_scenes["637f20cafde22ff8"]  # the AV waits (7 mm of travel in 9 s)
    route = scene_route(scene)
    assert route.source == "lanes"
    here = scene.tracks.xy[scene.sdc_index, scene.current_index]
    assert np.linalg.norm(route.points[0, :2] - here) < 2.0  # starts at the AV, on its lane
    assert _arc(route.points)[-1] >= 50.0  # min_ahead_m: the horizon at zero speed


def test_argoverse_route_follows_the_log(av2_scenario_dir):
    (scene,) = read_scenes([av2_scenario_dir])
    assert scene_route(scene).source == "lanes"
    _assert_follows_log(scene, LANE_WIDTH)


def test_without_matching_lanes_the_logged_path_is_the_route_and_says_so(womd_scenes):
    scene = womd_scenes["ee519cf571686d19"]
    mf = scene.map_features
    moved = dataclasses.replace(mf, points=mf.points + np.array([0.0, 60.0, 0.0]))  # every lane 60 m off
    route = scene_route(dataclasses.replace(scene, map_features=moved))
    assert route.source == "path" and route.lane_ids.size == 0
    # The logged path itself, thinned to 1 m of travel: every logged position is on it.
    assert _distance_to_polyline(_logged(scene), route.points[:, :2]).max() < 0.05
    # Below min_matched, lanes are not used even if some positions match.
    assert scene_route(scene, RouteConfig(min_matched=1.0, max_lateral_m=0.2)).source == "path"


@pytest.fixture(scope="module")
def sumo_scenes(tmp_path_factory):
    pytest.importorskip("libsumo")
    from motionscale.synth.engine import SynthConfig, generate_dataset

    out = tmp_path_factory.mktemp("route_sumo")
    generate_dataset(SynthConfig(scenarios=2, seed=7, segment_seconds=9.1, shard_size=2, preset="city"), out,
                     show_progress=False)
    return list(read_scenes([out]))


def test_sumo_route_follows_the_sumo_lanes_the_ego_drove(sumo_scenes):
    for scene in sumo_scenes:
        route = scene_route(scene)
        assert route.source == "lanes", scene.scenario_id
        _assert_follows_log(scene, 3.2)
        lane_ids = set(scene.map_features.ids[scene.map_features.types == MapFeatureType.LANE].tolist())
        assert set(route.lane_ids.tolist()) <= lane_ids


def test_an_attached_route_stays_when_the_ego_track_is_rewritten(womd_scenes):
    scene = womd_scenes["ee519cf571686d19"]
    config = preset("womd").planner()
    c = scene.current_index
    before = build_example(with_route(scene), c, config).inputs["route"]

    # A simulator drives the ego straight on instead of through the curve.
    state = scene.tracks.state.copy()
    av = scene.sdc_index
    heading, speed = state[av, c, State.HEADING], np.linalg.norm(state[av, c, State.VELOCITY])
    t = (np.arange(scene.num_steps - c) * 0.1)[:, None]
    state[av, c:, State.XY] = state[av, c, State.XY] + speed * t * np.array([np.cos(heading), np.sin(heading)])
    state[av, c:, State.HEADING] = heading
    rewritten = dataclasses.replace(scene, tracks=dataclasses.replace(scene.tracks, state=state))

    kept = build_example(dataclasses.replace(rewritten, route=with_route(scene).route), c, config).inputs["route"]
    np.testing.assert_array_equal(kept.features, before.features)
    # Derived from the rewritten track instead, the route would differ: the attachment is what keeps it.
    derived = build_example(rewritten, c, config).inputs["route"]
    assert not np.allclose(derived.features, before.features)
    assert route_of(rewritten).points.shape != with_route(scene).route.points.shape or not np.allclose(
        route_of(rewritten).points, with_route(scene).route.points)


def test_route_modality_is_chords_in_path_order_from_the_av(womd_scenes):
    scene = womd_scenes["ee519cf571686d19"]
    config = preset("womd").planner()
    example = build_example(scene, scene.current_index, config)
    route = example.inputs["route"]
    names = MODALITIES["route"].feature_names
    col = {n: i for i, n in enumerate(names)}
    assert route.features.shape == (config.max_route_segments, 1, len(names)) and route.valid.shape == (32, 1)
    f, valid = route.features[:, 0], route.valid[:, 0]
    assert valid[0] and np.all(np.diff(valid.astype(int)) <= 0)  # valid rows first, then padding
    ok = f[valid]
    assert np.hypot(ok[0, col["start_x"]], ok[0, col["start_y"]]) < 2.0  # row 0 starts at the AV's foot point
    start, end = ok[:, [col["start_x"], col["start_y"]]], ok[:, [col["end_x"], col["end_y"]]]
    np.testing.assert_allclose(start[1:], end[:-1], atol=1e-4)  # consecutive chords, in path order
    np.testing.assert_allclose(ok[:-1, col["length"]], 5.0, atol=1e-4)
    assert np.all(f[~valid] == 0)
    # In the example frame: the AV heads along +x, and the curve ahead bends right (y < 0).
    assert ok[0, col["dir_x"]] > 0.9 and ok[5, col["end_y"]] < -5.0
    # The planner's examples: the AV is the one modeled agent.
    assert example.modeled.tokens.shape[0] == 1 and example.modeled.is_av.tolist() == [True]


# --- the planner fine-tune --------------------------------------------------------------------

FORK_RADIUS = 25.0


def _fork_lanes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An 80 m approach along +x to a fork at the origin, then a quarter circle of radius 25 m
    left (+y) or right (-y), continuing straight for 100 m."""
    approach = np.stack([np.linspace(-80.0, 0.0, 41), np.zeros(41)], axis=1)
    angle = np.linspace(0.0, np.pi / 2, 40)[1:]
    tail = np.linspace(2.5, 100.0, 40)

    def branch(sign: float) -> np.ndarray:
        arc = np.stack([FORK_RADIUS * np.sin(angle), sign * FORK_RADIUS * (1 - np.cos(angle))], axis=1)
        straight = np.stack([np.full(tail.size, FORK_RADIUS), sign * (FORK_RADIUS + tail)], axis=1)
        return np.concatenate([[[0.0, 0.0]], arc, straight])

    return approach, branch(1.0), branch(-1.0)


def _along(polyline: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    arc = _arc(polyline)
    xy = np.stack([np.interp(s, arc, polyline[:, 0]), np.interp(s, arc, polyline[:, 1])], axis=1)
    ahead = np.stack([np.interp(s + 0.5, arc, polyline[:, 0]), np.interp(s + 0.5, arc, polyline[:, 1])], axis=1)
    d = ahead - xy
    return xy, np.arctan2(d[:, 1], d[:, 0])


def fork_scene(k: int, left: bool) -> Scene:
    """The AV reaches the fork 0.5 s after the current step and takes the left or the right branch;
    a second car follows 25 m behind it. Up to the current step both cases look the same: only
    the route (and the future) tells the branch."""
    approach, to_left, to_right = _fork_lanes()
    path = np.concatenate([approach, (to_left if left else to_right)[1:]])
    t = (np.arange(91) - 10) * 0.1
    speed = 8.0 + 0.25 * (k % 4)
    state = np.zeros((2, 91, 9))
    for agent, behind in ((0, 0.0), (1, 25.0)):
        s = 80.0 - 0.5 * speed - behind + speed * t
        xy, heading = _along(path, s)
        state[agent, :, State.XY] = xy
        state[agent, :, State.HEADING] = heading
        state[agent, :, State.VELOCITY] = speed * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        state[agent, :, State.BOX] = (4.5, 2.0, 1.6)
    lanes = MapFeatures.from_polylines(
        [1, 2, 3], [MapFeatureType.LANE] * 3, [approach, to_left, to_right], subtypes=[LaneType.SURFACE_STREET] * 3,
        exit_lanes=[[2, 3], [], []], entry_lanes=[[], [1], [1]])
    tracks = Tracks(state, np.ones((2, 91), bool), np.array([7, 8]), np.full(2, ObjectType.VEHICLE))
    return Scene(scenario_id=f"fork-{k:03d}", timestamps=np.arange(91) * 0.1, current_index=10, tracks=tracks,
                 sdc_index=0, tracks_to_predict=np.array([0, 1]), map_features=lanes)


SMALL_INPUTS = ["--max-agents", "8", "--max-roadgraph-segments", "24", "--max-traffic-lights", "1"]


@pytest.fixture(scope="module")
def fork_data(tmp_path_factory):
    """Fork scenes (left and right alternating), as multi-agent shards and as planner shards."""
    root = tmp_path_factory.mktemp("fork")
    write_records(root / "fork.tfrecord", [scene_to_scenario_bytes(fork_scene(k, left=k % 2 == 0)) for k in range(96)])
    common = ["data", "prepare", str(root / "fork.tfrecord"), "--preset", "womd", *SMALL_INPUTS,
              "--val-fraction", "0.25", "--no-progress"]
    assert main([*common, "--out", str(root / "multi")]) == 0
    assert main([*common, "--planner", "--out", str(root / "planner")]) == 0
    return root


def test_fork_route_shows_the_branch_taken():
    for left in (True, False):
        route = scene_route(fork_scene(0, left))
        assert route.source == "lanes" and route.lane_ids.tolist() == [1, 2 if left else 3]
        assert np.sign(route.points[-1, 1]) == (1 if left else -1)


TINY = ["--layers", "1", "--width", "32", "--batch", "16", "--peak-lr", "3e-3", "--min-lr", "3e-4",
        "--warmup-steps", "5", "--log-every", "5", "--threads", "1", "--quiet"]


@pytest.fixture(scope="module")
def pretrained(fork_data):
    """A finished multi-agent run on the fork scenes (the init run)."""
    run = fork_data / "pretrained"
    assert main(["train", "--data", str(fork_data / "multi"), "--out", str(run), "--budget-flops", "1e15",
                 "--max-steps", "8", "--eval-every", "1000", "--checkpoint-every", "1000", *TINY]) == 0
    return run


def _finetune(fork_data, pretrained, out, *extra):
    return main(["train", "--init", str(pretrained), "--data", str(fork_data / "planner"), "--out", str(out),
                 "--peak-lr", "3e-3", "--min-lr", "3e-4", "--warmup-steps", "5", "--log-every", "5",
                 "--threads", "1", "--quiet", *extra])


def test_init_loads_every_old_weight_and_only_the_route_is_new(fork_data, pretrained):
    from motionscale.model.inputs import model_config_for
    from motionscale.model.motionlm import MotionLM
    from motionscale.shards import open_shards
    from motionscale.train.checkpoint import RunDirectory, load_run
    from motionscale.train.finetune import load_init_weights

    old = load_run(pretrained).model
    shards = open_shards(fork_data / "planner")
    cfg = model_config_for(shards.get(0), vocab_size=old.cfg.vocab_size, layers=1, width=32)
    assert cfg.num_agents == 1 and list(cfg.modalities) == ["agents", "roadgraph", "traffic_lights", "route"]
    torch.manual_seed(0)
    model = MotionLM(cfg)
    state = RunDirectory(pretrained).load_checkpoint()["model"]
    report = load_init_weights(model, state, list(old.cfg.modalities), list(cfg.modalities))
    assert report.new == ["input_proj.route.weight", "input_proj.route.bias"] and report.dropped == []
    assert set(report.partial) == {"modality_type"}
    mine = model.state_dict()
    for name in report.loaded:
        assert torch.equal(mine[name], state[name]), name
    assert "encoder.0.attn.query.weight" in report.loaded and "head.weight" in report.loaded
    assert torch.equal(mine["modality_type"][:3], state["modality_type"])
    assert torch.equal(mine["modality_type"][3], torch.zeros(32))  # the route's type row starts at zero
    assert mine["input_proj.route.weight"].std() > 0  # initialised as any new run's projection


def test_finetune_models_the_av_records_both_budgets_and_resumes(fork_data, pretrained, tmp_path, monkeypatch,
                                                                 capsys):
    from motionscale.train import trainer

    reference = tmp_path / "reference"
    assert _finetune(fork_data, pretrained, reference, "--budget-flops", "1e15", "--max-steps", "12",
                     "--checkpoint-every", "4", "--eval-every", "6") == 0
    err = capsys.readouterr().err
    assert "new: input_proj.route.weight, input_proj.route.bias" in err and "dropped: none" in err
    summary = json.loads((reference / "summary.json").read_text())
    pre = json.loads((pretrained / "summary.json").read_text())
    assert summary["init_run"] == str(pretrained.resolve())
    assert summary["pretrain_flops"] == pre["flops_spent"] and summary["pretrain_budget_flops"] == pre["budget_flops"]
    assert summary["finetune_flops"] == summary["flops_spent"] == 12 * 16 * summary["train_flops_per_example"]
    assert summary["finetune_budget_flops"] == 1e15
    assert (summary["layers"], summary["width"], summary["batch"]) == (1, 32, 16)  # the init run's, not the defaults
    assert summary["decoder_tokens"] == 16  # M = 1 agent x 16 steps
    assert math.isfinite(summary["val_loss_av"]) and summary["val_loss_vehicle"] is None  # the AV alone (JSON null)
    assert math.isfinite(summary["val_loss_av_at_start"])  # the init weights, before any step
    first = json.loads((reference / "metrics.jsonl").read_text().splitlines()[0])
    assert first["step"] == 0 and first["val_loss"] == summary["val_loss_at_start"]

    # Interrupted after the checkpoint of step 8, then resumed: the same metrics as without a break.
    calls = {"n": 0}
    real_step = trainer.train_step

    def crash_at_ten(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 10:
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    broken = tmp_path / "broken"
    monkeypatch.setattr(trainer, "train_step", crash_at_ten)
    assert _finetune(fork_data, pretrained, broken, "--budget-flops", "1e15", "--max-steps", "12",
                     "--checkpoint-every", "4", "--eval-every", "6") == 130  # the CLI's "interrupted"
    monkeypatch.setattr(trainer, "train_step", real_step)
    assert main(["train", "--resume", str(broken), "--quiet"]) == 0

    def lines(run):
        return [{k: v for k, v in json.loads(line).items() if k != "examples_per_s"}
                for line in (run / "metrics.jsonl").read_text().splitlines()]

    assert lines(broken) == lines(reference)
    resumed = json.loads((broken / "summary.json").read_text())
    assert {k: resumed[k] for k in ("val_loss", "val_loss_at_start", "pretrain_flops", "init_parameters")} == {
        k: summary[k] for k in ("val_loss", "val_loss_at_start", "pretrain_flops", "init_parameters")}


def test_finetune_defaults_to_the_cpu_budget_and_refuses_multi_agent_shards(fork_data, pretrained, tmp_path, capsys):
    from motionscale.train.finetune import FINETUNE_BUDGETS

    assert _finetune(fork_data, pretrained, tmp_path / "cpu", "--max-steps", "1") == 0
    assert json.loads((tmp_path / "cpu" / "summary.json").read_text())["budget_flops"] == FINETUNE_BUDGETS["cpu"]
    capsys.readouterr()
    assert main(["train", "--init", str(pretrained), "--data", str(fork_data / "multi"), "--out",
                 str(tmp_path / "multi"), "--quiet"]) == 2
    assert "data prepare --planner" in capsys.readouterr().err
    assert _finetune(fork_data, pretrained, tmp_path / "wide", "--width", "64") == 2
    assert "train.width" in capsys.readouterr().err


def test_finetuned_planner_drives_where_the_route_says(fork_data, pretrained, tmp_path):
    """Up to the current step a left and a right fork scene are mirror images: only the route tells
    the branch. After fine-tuning, the planner's AV loss with the true route is far below its loss
    with the other branch's route (the route mirrored across the approach) — by more than the
    1 bit per example a coin flip between the branches would cost — and hiding the route costs too."""
    from motionscale.shards import open_shards
    from motionscale.shards.loader import ShardLoader
    from motionscale.train.checkpoint import load_run
    from motionscale.evaluate.loss import ablate
    from motionscale.train.runtime import Distributed
    from motionscale.train.step import validation_loss

    run = tmp_path / "planner"
    assert _finetune(fork_data, pretrained, run, "--budget-flops", "1e15", "--max-steps", "100",
                     "--eval-every", "1000", "--checkpoint-every", "1000") == 0
    model = load_run(run).model
    loader = ShardLoader(open_shards(fork_data / "planner"), split="validation", batch_size=32, seed=0, shuffle=False,
                         remainder="pad")
    names = MODALITIES["route"].feature_names
    flip = torch.ones(len(names))
    flip[[names.index(n) for n in ("start_y", "end_y", "dir_y")]] = -1.0

    def other_branch(batch):
        features, valid = batch.scene["route"]
        return dataclasses.replace(batch, scene={**batch.scene, "route": (features * flip, valid)})

    def av_loss(transform=None) -> float:
        return validation_loss(model, loader, list(model.cfg.modalities), precision="fp32", max_batches=0,
                               dist_info=Distributed(0, 1, torch.device("cpu")), transform=transform)["val_loss_av"]

    true, mirrored, hidden = av_loss(), av_loss(other_branch), av_loss(lambda batch: ablate(batch, ["route"]))
    tokens = 16  # valid AV tokens per example
    assert tokens * (mirrored - true) > math.log(2), (true, mirrored)
    assert hidden > true, (true, hidden)
