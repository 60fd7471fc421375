"""The urban preset: each lever produces what it claims, generation is deterministic, and its
statistics land near real WOMD logs; ``data stats --compare``."""

from __future__ import annotations

import importlib.util
import json
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from motionscale.data.scene import MapFeatureType, ObjectType
from motionscale.data.sources import read_scenes
from motionscale.errors import ConfigError
from motionscale.metrics.trajectory_types import TRAJECTORY_TYPE_NAMES, classify_tracks
from motionscale.synth.build import build_run_files
from motionscale.synth.demand import UNTIL_NEVER, write_freeway_trips
from motionscale.data.sources import synth_shard_path as shard_path
from motionscale.synth.engine import SynthConfig, generate_dataset
from motionscale.synth.network import FREEWAY_THROUGH, NetworkPlan, reshape_plain_network
from motionscale.synth.presets import DEFAULT_PRESET, parse_lever, sample_run_params, urban_levers
from motionscale.synth.scenes import build_tracks, smooth_parking
from motionscale.synth.simulate import Recording, simulate
from motionscale.synth.stats import compare_stats, dataset_stats

needs_sumo = pytest.mark.skipif(
    importlib.util.find_spec("libsumo") is None or importlib.util.find_spec("sumo") is None,
    reason="SUMO wheels (eclipse-sumo, libsumo) are not installed",
)

# The real column of issues 20 / 31: 92 WOMD scenes (tracks_to_predict, 8 s futures), as a
# `data stats --json` file (its NOTE says where the numbers come from).
REAL_STATS = Path(__file__).parent / "data" / "womd_real_stats_92.json"

RECORD_STEPS = 300  # 30 s


def _sag(points: np.ndarray) -> float:
    """Largest distance of a polyline's points from the chord between its ends."""
    chord = (points[-1] - points[0]) / np.hypot(*(points[-1] - points[0]))
    rel = points - points[0]
    return float(np.abs(chord[0] * rel[:, 1] - chord[1] * rel[:, 0]).max())


def _record(seed: int, levers: tuple = ()) -> tuple[Recording, dict[str, float], object]:
    """30 s of one urban run: the recording, each parked car's leaving time, and the run parameters."""
    params = SynthConfig(scenarios=1, levers=levers).run_params(seed)
    with tempfile.TemporaryDirectory() as tmp:
        files = build_run_files(params, Path(tmp), params.warmup_seconds + RECORD_STEPS * 0.1 + 1)
        parked = Path(tmp) / "parked.rou.xml"
        until = {trip.get("id"): float(trip.find("stop").get("until"))
                 for trip in ET.parse(parked).getroot().iter("trip")} if parked.is_file() else {}
        recording = simulate(files, params, RECORD_STEPS, Path(tmp))
    return recording, until, params


@pytest.fixture(scope="module")
def urban_run():
    return _record(3)


def _u_turn_windows(recording: Recording) -> int:
    """Vehicle track windows of 9.1 s (stride 2 s) that WOMD's classifier calls a U-turn."""
    table = build_tracks(smooth_parking(recording), 6.0)
    count = 0
    codes_u = {TRAJECTORY_TYPE_NAMES.index("left_u_turn"), TRAJECTORY_TYPE_NAMES.index("right_u_turn")}
    for k in np.flatnonzero(recording.object_type[table.track_agent] == ObjectType.VEHICLE):
        state = table.state[table.track == k]
        for start in range(0, state.shape[0] - 91 + 1, 20):
            w = state[start:start + 91]
            codes, ok = classify_tracks(w[None, :, :2], w[None, :, 6], w[None, :, 7:9], np.ones((1, 91), bool), 10)
            count += int(ok[0] and int(codes[0]) in codes_u)
    return count


# --- levers without simulation ------------------------------------------------------------------

def test_levers_parse_and_reject_bad_values():
    assert parse_lever("curvature=0.1") == ("curvature", 0.1)
    assert parse_lever("parking-occupancy=0.2,0.5") == ("parking_occupancy", (0.2, 0.5))
    assert parse_lever("uturns=false") == ("uturns", False)
    assert parse_lever("via_edges=3") == ("via_edges", 3)
    for bad, match in (("curvy=1", "NAME one of"), ("curvature", "NAME one of"), ("curvature=x", "not a float"),
                       ("parking_occupancy=0.5", "LOW,HIGH"), ("parking_occupancy=0.9,0.1", "LOW,HIGH"),
                       ("uturns=maybe", "bool")):
        with pytest.raises(ConfigError, match=match):
            parse_lever(bad)
    for bad, match in ((("curvature", -1.0), "negative"), (("signal_share", 1.5), "at most 1"),
                       (("parking_occupancy", (0.5, 1.2)), "at most 1"), (("curvy", 1.0), "unknown lever")):
        with pytest.raises(ConfigError, match=match):
            SynthConfig(scenarios=1, levers=(bad,))
    assert urban_levers((("curvature", 0.2),)).curvature == 0.2
    with pytest.raises(ConfigError, match="urban preset only"):
        SynthConfig(scenarios=1, preset="city", levers=(("curvature", 0.2),))
    assert DEFAULT_PRESET == "urban" and SynthConfig(scenarios=1).preset == "urban"


def test_run_parameters_follow_the_levers():
    base = sample_run_params("urban", 11)
    assert base.urban is not None and base.urban.plan.curvature == urban_levers().curvature
    no_bikes = sample_run_params("urban", 11, urban_levers((("bicycle_share", 0.0),)))
    assert "bicycle" not in {t.vclass for t in no_bikes.vehicle_types}
    assert "bicycle" in {t.vclass for t in base.vehicle_types}
    assert sample_run_params("city", 11).urban is None
    probabilities = [t.probability for t in base.vehicle_types]
    assert sum(probabilities) == pytest.approx(1.0)


def _freeway_params(seed: int = 0, levers: tuple = ()):
    """The parameters of the first urban run from ``seed`` on whose network has a freeway."""
    while True:
        params = SynthConfig(scenarios=1, levers=levers).run_params(seed)
        if params.urban.plan.freeway_speed > 0:
            return params
        seed += 1


def test_freeway_through_trips_follow_the_drawn_flow(tmp_path):
    params = _freeway_params()
    flow, hours = params.urban.freeway_flow, 2.0
    assert 600.0 <= flow <= 1500.0
    count = write_freeway_trips(params, 3600.0 * hours, tmp_path / "fw.xml", np.random.default_rng(0))
    trips = list(ET.parse(tmp_path / "fw.xml").getroot().iter("trip"))
    assert len(trips) == count
    departs = [float(t.get("depart")) for t in trips]
    assert departs == sorted(departs) and 0.0 <= departs[0] and departs[-1] < 3600.0 * hours
    vclass = {t.type_id: t.vclass for t in params.vehicle_types}
    assert "bicycle" not in {vclass[t.get("type")] for t in trips}  # no bicycle on the freeway
    for first, last in FREEWAY_THROUGH:  # each carriageway end to end, a Poisson count of flow x hours
        n = sum(t.get("from") == first and t.get("to") == last for t in trips)
        assert abs(n - flow * hours) < 4.0 * np.sqrt(flow * hours), (first, n)
    assert sum(n for n in (sum(t.get("from") == f for t in trips) for f, _ in FREEWAY_THROUGH)) == count
    assert SynthConfig(scenarios=1, levers=(("freeway_share", 0.0),)).run_params(0).urban.freeway_flow == 0.0


def _recording_with_jump(front_y: np.ndarray, x: np.ndarray, events: list) -> Recording:
    n = front_y.size
    return Recording(
        num_steps=n, step=np.arange(n, dtype=np.int32), agent=np.zeros(n, np.int64), x=x, y=front_y,
        angle=np.zeros(n), speed=np.r_[np.abs(np.diff(front_y)) / 0.1, 0.0],
        object_type=np.array([ObjectType.VEHICLE], np.int8), vclass=("passenger",),
        extent=np.array([[4.5, 1.8, 1.5]]), signal_chars=np.zeros((n, 0), np.uint8), road_map=None,
        parking_events=np.asarray(events, np.int64).reshape(-1, 3),
    )


def test_parking_manoeuvre_replaces_the_sideways_jump():
    # A car drives north at 5 m/s, stops at y = 50 and SUMO moves it 3 m east into its space.
    y = np.r_[np.arange(0.0, 50.0, 0.5), np.full(60, 50.0)]
    x = np.r_[np.zeros(101), np.full(59, 3.0)]
    smooth = smooth_parking(_recording_with_jump(y, x, [(101, 0, 1)]))
    moves = np.hypot(np.diff(smooth.x), np.diff(smooth.y))
    assert moves.max() < 0.6  # no jump left: at most the driving step plus a sideways share
    assert smooth.x[-1] == 3.0 and smooth.y[-1] == 50.0  # ends in the space
    assert np.all(smooth.x[y < 50 - 4.5 - 8.0] == 0.0)  # on the lane until the swing starts
    assert np.all(np.diff(smooth.x) >= -1e-12)  # swings one way only
    # Parallel to the kerb for the last car length: it stands straight once parked.
    assert np.all(smooth.x[(y >= 50 - 4.5)] == 3.0)
    # Pulling out mirrors it: starts in the space, back on the lane after 8 m.
    y2, x2 = y[::-1].copy() * -1 + 100, x[::-1].copy()
    out = smooth_parking(_recording_with_jump(y2, x2, [(59, 0, -1)]))
    assert np.hypot(np.diff(out.x), np.diff(out.y)).max() < 0.6
    assert out.x[0] == 3.0 and out.x[-1] == 0.0


@needs_sumo
def test_curvature_lever_bends_streets_and_zero_keeps_them_straight(tmp_path):
    from motionscale.synth.build import _finish, _start
    from motionscale.synth.runtime import sumo_binary

    prefix = tmp_path / "plain"
    _finish(_start([str(sumo_binary("netgenerate")), "--grid", "--grid.number", "4", "--grid.length", "120",
                    "--no-warnings", "--plain-output-prefix", str(prefix)], tmp_path), "netgenerate",
            Path(f"{prefix}.edg.xml"))

    def sags(curvature: float, roundabouts: int = 0) -> tuple[list[float], ET.Element]:
        plan = NetworkPlan(kind="grid", netgenerate_args=(), node_jitter=0.0, curvature=curvature,
                           junction_types=(("priority", 1.0),), roundabouts=roundabouts, roundabout_radius=15.0,
                           arterial_speed=0.0, arterial_lanes=2, freeway_speed=0.0, kerb_parking_share=0.5,
                           netconvert_args=())
        _, edges = reshape_plain_network(plan, prefix, seed=5)
        root = ET.parse(edges).getroot()
        out = []
        for edge in root.iter("edge"):
            shape = edge.get("shape")
            if not shape:
                out.append(0.0)
                continue
            out.append(_sag(np.array([[float(v) for v in pt.split(",")] for pt in shape.split()])))
        return out, root

    straight, _ = sags(0.0)
    assert max(straight) == 0.0
    curved, _ = sags(0.1)
    assert np.mean(np.array(curved) > 1.0) > 0.5 and max(curved) <= 0.1 * 120 + 1e-6
    _, root = sags(0.0, roundabouts=1)
    ring = [e for e in root.iter("edge") if "_ring" in e.get("id")]
    assert len(ring) == 4 and all(len(e.get("shape").split()) > 2 for e in ring)


@needs_sumo
def test_a_planned_freeway_is_built_beside_any_network(tmp_path):
    from motionscale.synth.build import _finish, _start
    from motionscale.synth.runtime import sumo_binary

    shapes = {"grid": ("--grid", "--grid.number", "3", "--grid.length", "120", "--grid.attach-length", "80"),
              "rand": ("--rand", "--rand.iterations", "25", "--seed", "3")}
    for kind, shape in shapes.items():
        prefix = tmp_path / kind
        _finish(_start([str(sumo_binary("netgenerate")), *shape, "--no-warnings", "--plain-output-prefix",
                        str(prefix)], tmp_path), "netgenerate", Path(f"{prefix}.edg.xml"))
        streets = ET.parse(f"{prefix}.nod.xml").getroot()
        lowest = min(float(n.get("y")) for n in streets.iter("node"))
        for seed in range(4):
            # Every 3 x 3 grid junction has 4 arms (the attached stubs), so each could become a
            # roundabout; two of them are drawn, yet the ramps still meet a bottom-row junction.
            plan = NetworkPlan(kind=kind, netgenerate_args=(), node_jitter=2.0, curvature=0.02,
                               junction_types=(("priority", 1.0),), roundabouts=2, roundabout_radius=15.0,
                               arterial_speed=0.0, arterial_lanes=2, freeway_speed=27.0, kerb_parking_share=0.5,
                               netconvert_args=())
            nodes_file, edges_file = reshape_plain_network(plan, prefix, seed)
            edges = {e.get("id"): e for e in ET.parse(edges_file).getroot().iter("edge")}
            nodes = {n.get("id"): n for n in ET.parse(nodes_file).getroot().iter("node")}
            assert all(float(edges[e].get("speed")) == 27.0 for e in np.ravel(FREEWAY_THROUGH))
            link = edges["rampEoff"].get("to")
            assert link == edges["rampEon"].get("from") == edges["rampWoff"].get("to") == edges["rampWon"].get("from")
            if kind == "grid":
                assert link == "B0"  # the interior bottom-row junction of a 3-wide grid
            else:  # the southernmost junction of two or more streets
                arms: dict[str, set] = {}
                for e in edges.values():
                    if not e.get("id").startswith(("fw", "ramp")):
                        arms.setdefault(e.get("from"), set()).add(e.get("to"))
                        arms.setdefault(e.get("to"), set()).add(e.get("from"))
                junctions = [n for n, near in arms.items() if len(near) >= 2]
                assert link == min(junctions, key=lambda n: float(nodes[n].get("y")))
            assert float(nodes["fwE1"].get("y")) < lowest - 40.0  # south of every street


# --- levers in simulation -----------------------------------------------------------------------

@needs_sumo
def test_parked_cars_stay_parked(urban_run):
    recording, until, params = urban_run
    record_end = params.warmup_seconds + RECORD_STEPS * 0.1
    stayers = {i for i, name in enumerate(recording.names) if until.get(name) == UNTIL_NEVER}
    assert len(stayers) >= 20
    events = recording.parking_events
    parked_late = 0
    for agent in stayers:
        mine = events[events[:, 1] == agent]
        assert np.all(mine[:, 2] > 0)  # a car parked for good never pulls out
        # Parked from the start of the recording, or from the step it got into its space (a
        # few are still on their way when recording starts).
        since = int(mine[:, 0].max()) if mine.size else 0
        parked_late += bool(mine.size)
        rows = (recording.agent == agent) & (recording.step >= since)
        assert rows.sum() == RECORD_STEPS - since  # and in the simulation to the last step
        assert np.ptp(recording.x[rows]) == 0.0 and np.ptp(recording.y[rows]) == 0.0
        assert np.all(recording.speed[rows] == 0.0)
    assert parked_late <= 0.2 * len(stayers)
    leavers = {i for i, name in enumerate(recording.names) if name in until and until[name] < record_end}
    pulled_out = {int(a) for a, kind in recording.parking_events[:, 1:] if kind < 0}
    assert leavers and pulled_out and pulled_out <= leavers


@needs_sumo
def test_recorded_map_has_curved_lanes(urban_run):
    recording, _, _ = urban_run
    features = recording.road_map.features
    bent = []
    for i in np.flatnonzero((features.types == MapFeatureType.LANE) & ~features.interpolating):
        p = features.points[features.offsets[i]:features.offsets[i + 1], :2]
        if p.shape[0] < 3 or np.hypot(*(p[-1] - p[0])) < 30:
            continue
        bent.append(_sag(p))
    # Sags are drawn up to 2.5% of a street's length (plus junction jitter): most lanes bend by
    # decimetres, long ones by metres; netgenerate's own lanes deviate by nothing (~1e-14 m).
    bent = np.array(bent)
    assert len(bent) > 20 and np.mean(bent > 0.3) > 0.3 and bent.max() > 1.5


@needs_sumo
def test_freeway_through_traffic_drives_at_freeway_speeds():
    params = _freeway_params(levers=(("corridor_share", 0.0),))
    seed = params.seed

    def fast_rows(levers: tuple) -> np.ndarray:
        recording, _, run = _record(seed, (("corridor_share", 0.0), *levers))
        assert run.urban.plan == params.urban.plan  # the same network either way
        speed = recording.speed[recording.object_type[recording.agent] == ObjectType.VEHICLE]
        return speed[speed >= 20.0]

    through = fast_rows(())
    without = fast_rows((("freeway_flow", (0.0, 0.0)),))
    # Trips across the network mostly leave the freeway at its one off-ramp; the through
    # traffic is what fills it with vehicles at 20-30 m/s, around its speed limit (25-30.6 m/s;
    # each driver keeps his own speed factor of it).
    assert through.size > 1000 and through.size > 3 * without.size
    assert 0.8 <= np.median(through) / params.urban.plan.freeway_speed <= 1.2


@needs_sumo
def test_u_turns_occur_and_the_lever_removes_most(urban_run):
    recording, _, _ = urban_run
    with_turnarounds = _u_turn_windows(recording)
    assert with_turnarounds >= 3
    without, _, _ = _record(3, (("uturns", False), ("roundabout_share", 0.0)))
    assert _u_turn_windows(without) < with_turnarounds


# --- generation ---------------------------------------------------------------------------------

URBAN_SMALL = SynthConfig(scenarios=4, seed=2, segment_seconds=9.1, shard_size=4)


@needs_sumo
def test_urban_generation_is_deterministic_and_levers_change_it(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    generate_dataset(URBAN_SMALL, a, show_progress=False)
    generate_dataset(URBAN_SMALL, b, show_progress=False)
    assert shard_path(a, 0, 1).read_bytes() == shard_path(b, 0, 1).read_bytes()
    changed = SynthConfig(scenarios=4, seed=2, segment_seconds=9.1, shard_size=4, levers=(("curvature", 0.0),))
    generate_dataset(changed, c, show_progress=False)
    assert shard_path(c, 0, 1).read_bytes() != shard_path(a, 0, 1).read_bytes()
    manifest = json.loads((c / "manifest.json").read_text())
    assert manifest["settings"]["levers"] == [["curvature", 0.0]]
    generate_dataset(changed, c, show_progress=False)  # resuming with the same levers is accepted
    with pytest.raises(ConfigError, match="other settings"):
        generate_dataset(URBAN_SMALL, c, show_progress=False)

    scenes = list(read_scenes([a]))
    assert len(scenes) == 4
    for scene in scenes:  # parking manoeuvres and curves keep every track physically plausible
        state, valid = scene.tracks.state, scene.tracks.valid
        speed = np.hypot(state[..., 7], state[..., 8])
        both = valid[:, 1:] & valid[:, :-1]
        step = np.hypot(*(state[:, 1:, :2] - state[:, :-1, :2]).transpose(2, 0, 1))
        bound = np.maximum(speed[:, 1:], speed[:, :-1]) * 0.1 + 0.5
        assert np.all(step[both] <= bound[both]), scene.scenario_id
    stats = dataset_stats(scenes)
    assert stats["agent_types"]["vehicle"]["share"] > 0.75  # parked cars: vehicles dominate, as in WOMD
    assert stats["speed_mps"]["vehicle"]["p50"] == 0.05  # and most vehicle states are at rest


@needs_sumo
@pytest.mark.slow
def test_urban_stats_on_a_fixed_seed_are_near_the_real_column(tmp_path):
    # 128 WOMD-length scenarios from 32 runs (about a minute on one core): WOMD's own length,
    # so tracks_to_predict are, as there, the tracks valid for 9.1 s.
    generate_dataset(SynthConfig(scenarios=128, seed=1, segment_seconds=9.1, shard_size=4), tmp_path,
                     show_progress=False)
    distances = compare_stats(dataset_stats(read_scenes([tmp_path])), json.loads(REAL_STATS.read_text()))
    assert distances["type_mix_points"]["max"] <= 3.0, distances
    assert distances["bucket_tv"] <= 0.10, distances
    assert distances["vehicle_speed_rel"]["max"] <= 0.15, distances


# --- stats --compare ----------------------------------------------------------------------------

def _stats(types: dict, speeds: dict, buckets: dict) -> dict:
    return {"scenarios": 1, "agent_types": {k: {"tracks": 1, "share": v} for k, v in types.items()},
            "speed_mps": {"vehicle": speeds}, "tracks_to_predict": {"tracks": 10, "buckets": buckets}}


def test_compare_stats_distances():
    zero = dict.fromkeys(TRAJECTORY_TYPE_NAMES, 0.0)
    a = _stats({"vehicle": 0.8, "pedestrian": 0.2}, {"p50": 1.0, "p90": 10.0, "p99": 20.0},
               {**zero, "straight": 0.6, "stationary": 0.4})
    b = _stats({"vehicle": 0.9, "pedestrian": 0.05, "cyclist": 0.05}, {"p50": 2.0, "p90": 10.0, "p99": 25.0},
               {**zero, "straight": 0.5, "left_turn": 0.5})
    d = compare_stats(a, b)
    assert d["type_mix_points"]["by_type"] == {"vehicle": -10.0, "pedestrian": 15.0, "cyclist": -5.0}
    assert d["type_mix_points"]["max"] == 15.0
    assert d["bucket_tv"] == pytest.approx(0.5)  # 0.5 * (0.1 + 0.4 + 0.5)
    assert d["vehicle_speed_rel"]["by_quantile"] == {"p50": 0.5, "p90": 0.0, "p99": 0.2}
    assert compare_stats(a, a)["bucket_tv"] == 0.0


def test_stats_compare_command(tmp_path, capsys):
    from motionscale.cli import main

    womd = str(Path(__file__).parent / "data" / "womd")
    saved = tmp_path / "real.json"
    assert main(["data", "stats", womd, "--json"]) == 0
    saved.write_text(capsys.readouterr().out)
    assert main(["data", "stats", womd, str(saved), "--compare"]) == 0
    out = capsys.readouterr().out
    assert "total-variation distance 0.000" in out and "largest difference 0.0 points" in out
    assert main(["data", "stats", womd, str(saved), "--compare", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["distances"]["bucket_tv"] == 0.0
    assert main(["data", "stats", womd, "--compare"]) == 2
    assert "exactly two datasets" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"scenarios": 3}')
    assert main(["data", "stats", womd, str(bad), "--compare"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "agent_types" in err and len(err.strip().splitlines()) == 1


def test_synth_set_rejects_unknown_lever(tmp_path, capsys):
    from motionscale.cli import main

    assert main(["data", "synth", "--out", str(tmp_path / "x"), "--scenarios", "1", "--set", "curvy=1"]) == 2
    assert "--set 'curvy=1'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
