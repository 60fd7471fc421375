"""The SUMO data engine: mapping rules, generation read back through the WOMD reader, physical
plausibility, determinism, resume and failure handling."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.data.scene import LaneState, MapFeatures, MapFeatureType, ObjectType
from motionscale.data.sources import read_scenes
from motionscale.errors import ConfigError, MotionscaleError
from motionscale.settings import overrides
from motionscale.synth import engine, runtime
from motionscale.synth.build import SimulationError
from motionscale.data.sources import synth_shard_path as shard_path
from motionscale.synth.engine import SynthConfig, generate_dataset
from motionscale.synth.roadmap import RoadMap, offset_polyline, resample_polyline, select_features
from motionscale.synth.scenes import build_tracks, sumo_angle_to_heading
from motionscale.synth.simulate import Recording
from motionscale.synth.stats import dataset_stats

needs_sumo = pytest.mark.skipif(
    importlib.util.find_spec("libsumo") is None or importlib.util.find_spec("sumo") is None,
    reason="SUMO wheels (eclipse-sumo, libsumo) are not installed",
)

# Six 9.1 s city scenarios in three shards of two: one simulation run per shard. (The mapping
# rules are checked on the city preset; tests/test_synth_urban.py covers the urban preset.)
SMALL = SynthConfig(scenarios=6, seed=7, segment_seconds=9.1, shard_size=2, preset="city")


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    result = generate_dataset(SMALL, out, show_progress=False)
    return out, result


def _recording(agent, step, x, y, angle, speed, extent, vclass=("passenger",)) -> Recording:
    return Recording(
        num_steps=int(np.max(step)) + 1, step=np.asarray(step, np.int32), agent=np.asarray(agent, np.int64),
        x=np.asarray(x, float), y=np.asarray(y, float), angle=np.asarray(angle, float),
        speed=np.asarray(speed, float), object_type=np.full(len(vclass), ObjectType.VEHICLE, np.int8),
        vclass=tuple(vclass), extent=np.asarray(extent, float).reshape(-1, 3),
        signal_chars=np.zeros((int(np.max(step)) + 1, 0), np.uint8), road_map=None,
    )


# --- mapping rules ---------------------------------------------------------------------------

def test_sumo_angle_to_heading():
    # SUMO: 0 deg = north, 90 = east, clockwise; ours: radians counter-clockwise from +x.
    np.testing.assert_allclose(sumo_angle_to_heading(np.array([0.0, 90.0, 180.0, 45.0, 315.0])),
                               [np.pi / 2, 0.0, -np.pi / 2, np.pi / 4, 3 * np.pi / 4])
    assert sumo_angle_to_heading(np.array([270.0]))[0] == pytest.approx(-np.pi)


@settings(max_examples=40, deadline=None)
@given(direction=st.floats(-np.pi, np.pi), speed=st.floats(0.5, 30.0), length=st.floats(0.2, 15.0),
       start=st.floats(-500, 500))
def test_straight_motion_gives_box_centre_behind_front_and_heading_along_path(direction, speed, length, start):
    t = np.arange(30)
    u = np.array([np.cos(direction), np.sin(direction)])
    front = start + np.outer(speed * 0.1 * t, u)
    angle = np.full(t.size, 90.0 - np.degrees(direction))
    rec = _recording(np.zeros(t.size), t, front[:, 0], front[:, 1], angle, np.full(t.size, speed),
                     [length, 1.8, 1.5])
    table = build_tracks(rec, max_jump=6.0)
    np.testing.assert_allclose(table.state[:, :2], front - 0.5 * length * u, atol=1e-6)
    assert np.all(np.abs(np.angle(np.exp(1j * (table.state[:, 6] - direction)))) < 1e-6)
    np.testing.assert_allclose(table.state[:, 7:9], speed * np.tile(u, (t.size, 1)), atol=1e-6)
    np.testing.assert_allclose(table.state[:, 3:6], np.tile([length, 1.8, 1.5], (t.size, 1)))
    assert np.all(table.state[:, 2] == 0.0)


def test_heading_follows_the_path_through_a_turn_not_sumo_angle():
    # Front bumper on a quarter circle of radius 10 m (counter-clockwise from (10, 0));
    # SUMO's angle is deliberately stuck at "east" to show it is not what the heading uses.
    phi = np.linspace(0, np.pi / 2, 40)
    front = 10.0 * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    rec = _recording(np.zeros(40), np.arange(40), front[:, 0], front[:, 1], np.full(40, 90.0),
                     np.full(40, 3.9), [4.0, 1.8, 1.5])
    table = build_tracks(rec, max_jump=6.0)
    # Late in the turn the rear lies on the arc 4 m behind: the heading is the chord's direction.
    rear_phi = phi[-1] - 4.0 / 10.0
    chord = front[-1] - 10.0 * np.array([np.cos(rear_phi), np.sin(rear_phi)])
    assert table.state[-1, 6] == pytest.approx(np.arctan2(chord[1], chord[0]), abs=0.01)
    assert np.all(np.diff(table.state[:, 6]) >= -1e-9)  # turning left all the way


def test_tracks_split_at_teleports_and_gaps():
    steps = np.array([0, 1, 2, 3, 4, 6, 7, 0, 1])
    x = np.array([0.0, 1, 2, 50, 51, 52, 53, 0, 1])  # jump of 48 m at step 3, gap at step 5
    agent = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1])
    rec = _recording(agent, steps, x, np.zeros(9), np.full(9, 90.0), np.full(9, 10.0),
                     [[4.0, 1.8, 1.5], [4.0, 1.8, 1.5]], vclass=("passenger", "passenger"))
    table = build_tracks(rec, max_jump=6.0)
    assert table.track_ids.tolist() == [0, 1, 2, 1000]
    assert np.bincount(table.track).tolist() == [3, 2, 2, 2]


def test_signal_states_take_the_most_permissive_connection():
    # Lane 5 has two connections (red, green), lane 7 one, a crossing's signal has no lane (0).
    road_map = RoadMap(MapFeatures.empty(), ("J",), np.array([5, 5, 7, 0]),
                       np.array([[1.0, 2, 0], [1.0, 2, 0], [3.0, 4, 0], [0, 0, 0]]))
    chars = np.frombuffer(b"rGrG" b"ryyr" b"rrOr" b"uusG", np.uint8).reshape(4, 4)
    lanes, states, stops = road_map.lane_states(chars)
    assert lanes.tolist() == [5, 7]
    assert states.tolist() == [[LaneState.GO, LaneState.STOP], [LaneState.CAUTION, LaneState.CAUTION],
                               [LaneState.STOP, LaneState.UNKNOWN], [LaneState.STOP, LaneState.STOP]]
    np.testing.assert_allclose(stops, [[1, 2, 0], [3, 4, 0]])


def test_polyline_helpers():
    line = resample_polyline(np.array([[0.0, 0.0], [10.0, 0.0]]), 1.0)
    assert line.shape == (11, 2) and np.allclose(np.diff(line[:, 0]), 1.0)
    np.testing.assert_allclose(offset_polyline(line, 2.0)[:, 1], 2.0)  # left of travel = +y
    np.testing.assert_allclose(offset_polyline(line, -1.5)[:, 1], -1.5)


def test_select_features_drops_links_to_removed_lanes():
    features = MapFeatures.from_polylines(
        [1, 2, 3], [MapFeatureType.LANE, MapFeatureType.LANE, MapFeatureType.LANE],
        [np.zeros((2, 2)), np.ones((3, 2)), np.ones((1, 2))], exit_lanes=[[2, 3], [3], []],
        entry_lanes=[[], [1], [1, 2]])
    kept = select_features(features, np.array([True, False, True]))
    assert kept.ids.tolist() == [1, 3]
    assert kept.points.shape == (3, 3)
    assert kept.lane_list("exit_lanes", 0).tolist() == [3]
    assert kept.lane_list("entry_lanes", 1).tolist() == [1]


def test_config_rejects_bad_settings():
    with pytest.raises(ConfigError, match="preset"):
        SynthConfig(scenarios=1, preset="moon")
    with pytest.raises(ConfigError, match="segment_seconds"):
        SynthConfig(scenarios=1, segment_seconds=0.5)
    with pytest.raises(ConfigError, match="scenarios"):
        SynthConfig(scenarios=0)
    assert SynthConfig(scenarios=1, segment_seconds=9.1).num_steps == 91
    config = SynthConfig(scenarios=70, shard_size=32)
    assert config.num_shards == 3 and [config.shard_quota(k) for k in range(3)] == [24, 23, 23]


def _synth_parser() -> argparse.ArgumentParser:
    from motionscale.synth.commands import register_data_commands

    parser = argparse.ArgumentParser()
    register_data_commands(parser.add_subparsers())
    return parser


def _synth_config(args: argparse.Namespace) -> SynthConfig:
    """The config ``data synth`` builds from its flags (as cmd_synth does)."""
    from motionscale.synth.presets import parse_lever

    return SynthConfig(**overrides(SynthConfig, vars(args)), levers=tuple(sorted(map(parse_lever, args.set or ()))))


def test_synth_flags_default_to_the_config_defaults(capsys):
    parser = _synth_parser()
    args = parser.parse_args(["synth", "--out", "x", "--scenarios", "3"])
    assert _synth_config(args) == SynthConfig(scenarios=3) and (args.workers, args.quiet) == (1, False)
    args = parser.parse_args(["synth", "--out", "x", "--scenarios", "5", "--seed", "2", "--preset", "urban",
                              "--segment-seconds", "9.1", "--shard-size", "4", "--set", "curvature=0.1", "--workers",
                              "2"])
    assert _synth_config(args) == SynthConfig(scenarios=5, seed=2, segment_seconds=9.1, shard_size=4,
                                              levers=(("curvature", 0.1),))
    with pytest.raises(SystemExit):
        parser.parse_args(["synth", "--out", "x"])  # --scenarios is required
    with pytest.raises(SystemExit):
        parser.parse_args(["synth", "--out", "x", "--scenarios", "1", "--preset", "moon"])
    capsys.readouterr()
    with pytest.raises(SystemExit):
        parser.parse_args(["synth", "--help"])
    shown = " ".join(capsys.readouterr().out.split())
    for flag, default in (("seed", 0), ("segment-seconds", 30.0), ("shard-size", 32), ("preset", "urban")):
        assert f"--{flag}" in shown and f"(default {default})" in shown, flag


def test_missing_sumo_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "sumo", None)
    monkeypatch.setitem(sys.modules, "libsumo", None)
    monkeypatch.delenv("SUMO_HOME", raising=False)
    runtime.sumo_home.cache_clear()
    runtime.load_libsumo.cache_clear()
    try:
        with pytest.raises(runtime.SumoUnavailableError, match="pip install eclipse-sumo==1.28.0 libsumo==1.28.0"):
            runtime.sumo_home()
        with pytest.raises(MotionscaleError, match="pip install"):
            runtime.load_libsumo()
    finally:
        runtime.sumo_home.cache_clear()
        runtime.load_libsumo.cache_clear()


# --- generation --------------------------------------------------------------------------------

@needs_sumo
def test_generated_scenes_read_back_through_the_womd_reader(small_dataset):
    out, result = small_dataset
    scenes = list(read_scenes([out]))
    manifest = json.loads((out / "manifest.json").read_text())
    assert len(scenes) == 6 == result.scenarios == manifest["totals"]["scenarios"]
    assert result.complete and result.shards == 3 and manifest["sumo_version"] == "1.28.0"
    assert result.agents == manifest["totals"]["agents"] == sum(s.num_tracks for s in scenes)
    assert len({s.scenario_id for s in scenes}) == 6
    for scene in scenes:
        tracks = scene.tracks
        assert scene.num_steps == 91 and scene.current_index == 10
        np.testing.assert_allclose(scene.timestamps, np.arange(91) * 0.1, atol=1e-6)
        assert tracks.num_tracks >= SMALL.min_agents
        assert tracks.valid[scene.sdc_index].all()
        assert tracks.object_type[scene.sdc_index] == ObjectType.VEHICLE
        ttp = scene.tracks_to_predict
        assert 1 <= ttp.size <= 8 and ttp[0] == scene.sdc_index
        assert tracks.valid[ttp].all()
        sdc_now = tracks.xy[scene.sdc_index, 10]
        gaps = np.hypot(*(tracks.xy[ttp[1:], 10] - sdc_now).T)
        assert np.all(np.diff(gaps) >= 0)
        counts = scene.map_features.counts_by_type()
        assert counts["lane"] > 0 and counts["road_edge"] > 0
        lanes = scene.map_features.types == MapFeatureType.LANE
        assert np.all(scene.map_features.speed_limit_mph[lanes] > 5)
        lane_ids = set(scene.map_features.ids[lanes].tolist())
        assert set(scene.map_features.exit_lanes.tolist()) <= lane_ids
        assert set(scene.traffic_lights.lane_id.tolist()) <= lane_ids
        assert set(scene.traffic_lights.state.tolist()) <= {LaneState.STOP, LaneState.CAUTION, LaneState.GO}
    kinds = np.concatenate([s.tracks.object_type for s in scenes])
    assert {ObjectType.VEHICLE, ObjectType.PEDESTRIAN} <= set(kinds.tolist())
    assert sum(s.map_features.counts_by_type()["crosswalk"] for s in scenes) > 0


@needs_sumo
def test_every_track_is_physically_plausible(small_dataset):
    out, _ = small_dataset
    for scene in read_scenes([out]):
        state, valid = scene.tracks.state, scene.tracks.valid
        speed = np.hypot(state[..., 7], state[..., 8])
        assert speed[valid].max() < 40.0, scene.scenario_id  # m/s, no city agent is faster
        both = valid[:, 1:] & valid[:, :-1]
        step = np.hypot(*(state[:, 1:, :2] - state[:, :-1, :2]).transpose(2, 0, 1))
        bound = np.maximum(speed[:, 1:], speed[:, :-1]) * 0.1 + 0.5
        assert np.all(step[both] <= bound[both]), scene.scenario_id  # no teleports
        # Heading agrees with the direction of motion over 1 s wherever the agent moves > 5 m.
        k = 10
        moved = state[:, k:, :2] - state[:, :-k, :2]
        moving = valid[:, k:] & valid[:, :-k] & (np.hypot(moved[..., 0], moved[..., 1]) > 5.0)
        mid_heading = state[:, k // 2: k // 2 + moved.shape[1], 6]
        error = np.abs(np.angle(np.exp(1j * (np.arctan2(moved[..., 1], moved[..., 0]) - mid_heading))))
        assert moving.any() and error[moving].max() < np.radians(30), scene.scenario_id
        assert np.all(state[..., 3:6][valid] > 0)  # boxes positive
        assert np.all(state[..., 2][valid] == 0)


@needs_sumo
def test_same_seed_gives_identical_bytes_for_any_worker_count(small_dataset, tmp_path):
    out, _ = small_dataset
    generate_dataset(SMALL, tmp_path, workers=2, show_progress=False)
    for k in range(SMALL.num_shards):
        assert shard_path(tmp_path, k, 3).read_bytes() == shard_path(out, k, 3).read_bytes()


@needs_sumo
def test_resume_rewrites_only_the_missing_shard(small_dataset):
    out, _ = small_dataset
    paths = [shard_path(out, k, 3) for k in range(3)]
    before = [p.stat().st_mtime_ns for p in paths]
    original = paths[1].read_bytes()
    paths[1].unlink()
    result = generate_dataset(SMALL, out, show_progress=False)
    assert paths[1].read_bytes() == original
    assert [paths[0].stat().st_mtime_ns, paths[2].stat().st_mtime_ns] == [before[0], before[2]]
    assert result.complete and result.scenarios == 6
    with pytest.raises(ConfigError, match="other settings"):
        generate_dataset(SynthConfig(scenarios=6, seed=8, segment_seconds=9.1, shard_size=2, preset="city"), out,
                         show_progress=False)


@needs_sumo
def test_failed_runs_are_retried_with_the_next_seed_and_counted(tmp_path, monkeypatch):
    real = engine.simulate_scenes
    calls = []

    def flaky(config, run_seed, num_segments, id_of):
        calls.append(run_seed)
        if len(calls) == 1:
            raise SimulationError("netgenerate failed: injected")
        return real(config, run_seed, num_segments, id_of)

    monkeypatch.setattr(engine, "simulate_scenes", flaky)
    config = SynthConfig(scenarios=2, seed=3, segment_seconds=2.0, preset="city")
    result = generate_dataset(config, tmp_path, show_progress=False)
    assert result.failed_runs == 1 and result.scenarios == 2
    assert len(set(calls)) == 2  # the retry used another seed
    assert len(list(read_scenes([tmp_path]))) == 2


@needs_sumo
def test_synth_command_writes_and_prints_what_generate_dataset_does(tmp_path, capsys):
    config = SynthConfig(scenarios=2, seed=3, segment_seconds=2.0, preset="city")
    result = generate_dataset(config, tmp_path / "function", show_progress=False)
    args = _synth_parser().parse_args(["synth", "--out", str(tmp_path / "cli"), "--scenarios", "2", "--seed", "3",
                                       "--segment-seconds", "2.0", "--preset", "city", "--quiet"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out.strip()
    assert printed == result.describe().replace(str(tmp_path / "function"), str(tmp_path / "cli"))
    assert printed.startswith(f"wrote 2 scenarios ({result.agents} tracks) in 1 shard(s) to ")
    manifests = [json.loads((tmp_path / name / "manifest.json").read_text()) for name in ("function", "cli")]
    assert manifests[0]["settings"] == manifests[1]["settings"] and manifests[0]["totals"] == manifests[1]["totals"]
    assert shard_path(tmp_path / "cli", 0, 1).read_bytes() == shard_path(tmp_path / "function", 0, 1).read_bytes()


def test_a_shard_that_keeps_failing_is_never_written(tmp_path, monkeypatch):
    def broken(*args):
        raise SimulationError("sumo crashed: injected")

    monkeypatch.setattr(engine, "simulate_scenes", broken)
    monkeypatch.setattr(engine, "sumo_version", lambda: "test")
    with pytest.raises(MotionscaleError, match="3 simulation runs in a row failed"):
        generate_dataset(SynthConfig(scenarios=2, max_failed_runs=3), tmp_path, show_progress=False)
    assert not list(tmp_path.glob("synth.tfrecord*")) and not list(tmp_path.glob(".synth*"))


@needs_sumo
def test_stats_command_reports_types_speeds_and_buckets(small_dataset, capsys):
    from motionscale.synth.commands import register_data_commands

    out, _ = small_dataset
    parser = argparse.ArgumentParser()
    register_data_commands(parser.add_subparsers())
    args = parser.parse_args(["stats", str(out), "--json"])
    assert args.func(args) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["scenarios"] == 6
    assert sum(v["share"] for v in stats["agent_types"].values()) == pytest.approx(1.0, abs=1e-3)
    speeds = stats["speed_mps"]["vehicle"]
    assert 0 < speeds["p50"] <= speeds["p90"] <= speeds["p99"] < 40
    assert stats["speed_mps"]["pedestrian"]["p90"] < 3.0
    buckets = stats["tracks_to_predict"]["buckets"]
    assert sum(buckets.values()) == pytest.approx(1.0, abs=1e-3)


def test_stats_buckets_of_a_hand_made_scene():
    from motionscale.data.scene import Scene, Tracks

    t = np.arange(91) * 0.1
    state = np.zeros((2, 91, 9))
    state[:, :, 3:6] = [4.0, 1.8, 1.5]
    state[0, :, 0] = 10.0 * t  # straight east at 10 m/s
    state[0, :, 7] = 10.0
    state[1, :, 0] = 5.0  # parked
    scene = Scene("hand", t, 10, Tracks(state, np.ones((2, 91), bool), np.array([1, 2]),
                                        np.array([ObjectType.VEHICLE, ObjectType.VEHICLE])), 0, np.array([0, 1]))
    stats = dataset_stats([scene])
    assert stats["tracks_to_predict"]["buckets"]["straight"] == 0.5
    assert stats["tracks_to_predict"]["buckets"]["stationary"] == 0.5
    assert stats["speed_mps"]["vehicle"]["p90"] == pytest.approx(10.05)


def test_a_second_synth_on_the_same_folder_is_refused(tmp_path):
    from motionscale.errors import LockedError
    from motionscale.io import exclusive_lock

    out = tmp_path / "sumo"
    with exclusive_lock(out, "synth folder"), pytest.raises(LockedError, match="in use by pid"):
        generate_dataset(SynthConfig(scenarios=1, segment_seconds=9.1, seed=1), out, show_progress=False)
    assert not (out / "manifest.json").exists()
