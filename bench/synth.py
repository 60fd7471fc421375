"""Benchmark of the SUMO data engine; prints one JSON object.

1. End to end: ``generate_dataset`` for a preset (default urban, 32 scenarios of 30 s, one shard
   per worker): scenario-seconds written per wall second per worker and per CPU second (goal >=
   60 per core with >= 50 agents per scenario), simulated seconds per wall second, agents per scenario.
2. Read-out: the same recorded stretch of one run read with libsumo subscriptions vs per-object
   calls (``getPosition`` / ``getAngle`` / ``getSpeed`` for every vehicle and person), each from a
   fresh load with the same seed, minus the cost of stepping alone; the ratio is the baseline.

3. ``--levers``: the effect of each urban-preset lever. The default urban preset and one variant
   per lever (the lever turned off or down, everything else equal, the same seeds) each generate
   ``--lever-scenarios`` scenarios from runs of 4 (so many networks are drawn); for each, the
   statistics that lever should move: agent-type mix, vehicle speed quantiles, the behaviour
   buckets, the share of vehicle tracks that never move (parked), the share of at-rest states of
   vehicles that do move (queues), the share of lanes that bend by more than 1 m, and the
   distances to the real WOMD column of issue 20.

Run: ``.venv/bin/python bench/synth.py [--scenarios N] [--workers W] [--preset P] [--levers]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from motionscale.data.sources import read_scenes  # noqa: E402
from motionscale.synth.build import build_run_files  # noqa: E402
from motionscale.synth.engine import SynthConfig, generate_dataset  # noqa: E402
from motionscale.synth.presets import DEFAULT_PRESET, sample_run_params  # noqa: E402
from motionscale.synth.runtime import load_libsumo, sumo_binary, sumo_version  # noqa: E402

READ_STEPS = 300


def _cpu_seconds() -> float:
    """CPU time of this process and its finished children (netgenerate, randomTrips, workers): on
    a shared machine this, not wall time, says what one core does."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _readout_ms(files, params, mode: str) -> float:
    """Wall milliseconds per step of READ_STEPS recorded steps after warm-up, reading with ``mode``."""
    ls = load_libsumo()
    variables = (ls.constants.VAR_POSITION, ls.constants.VAR_ANGLE, ls.constants.VAR_SPEED)
    ls.start([str(sumo_binary("sumo")), "-n", str(files.network), "-r", ",".join(map(str, files.routes)),
              "-a", ",".join(map(str, (files.vehicle_types, *files.additional))), "--step-length", "0.1",
              "--seed", str(params.seed), "--ignore-route-errors",
              "--no-step-log", "--no-warnings", "--xml-validation", "never"])
    try:
        ls.simulationStep(params.warmup_seconds)
        domains = ((ls.vehicle, ls.simulation.getDepartedIDList), (ls.person, ls.simulation.getDepartedPersonIDList))
        if mode == "subscription":
            for domain, _ in domains:
                for name in domain.getIDList():
                    domain.subscribe(name, variables)
        sink = []
        start = time.perf_counter()
        for _ in range(READ_STEPS):
            ls.simulationStep()
            for domain, departed in domains:
                if mode == "subscription":
                    for name in departed():
                        domain.subscribe(name, variables)
                    for name, values in domain.getAllSubscriptionResults().items():
                        sink.append(values[variables[0]])
                elif mode == "per_object":
                    for name in domain.getIDList():
                        sink.append((domain.getPosition(name), domain.getAngle(name), domain.getSpeed(name)))
        return 1000.0 * (time.perf_counter() - start) / READ_STEPS
    finally:
        ls.close()


# The real WOMD column of issue 20 (92 scenes, tracks_to_predict, 8 s futures), the reference of
# the lever table; its straight_left + straight_right (7.4%) is compared as one bucket.
REAL_COLUMN = {
    "types": {"vehicle": 0.901, "pedestrian": 0.093, "cyclist": 0.006},
    "vehicle_speed": {"p50": 0.05, "p90": 8.4, "p99": 23.5},
    "buckets": {"stationary": 0.347, "straight": 0.431, "straight_sideways": 0.074, "left_u_turn": 0.013,
                "left_turn": 0.066, "right_u_turn": 0.0, "right_turn": 0.068},
}

# (label, lever overrides): each variant turns one lever (or a pair that acts together) off.
LEVER_VARIANTS = (
    ("default", ()),
    ("no kerb parking", (("kerb_parking_share", 0.0),)),
    ("no parking turnover/arrivals", (("parking_turnover", 0.0), ("parking_arrivals", 0.0))),
    ("straight streets (curvature 0, jitter 0)", (("curvature", 0.0), ("node_jitter", 0.0))),
    ("no roundabouts", (("roundabout_share", 0.0),)),
    ("no freeway/corridor, arterial at street speed", (("freeway_share", 0.0), ("corridor_share", 0.0),
                                                        ("arterial_speed", (11.1, 15.6)))),
    ("shortest-path routes (no via edges, factor 1)", (("via_edges", 0), ("route_random_factor", 1.0))),
    ("no U-turns", (("uturns", False),)),
    ("no signals", (("signal_share", 0.0),)),
    ("fixed-time signals only, no left phase", (("actuated_share", 0.0), ("left_green_seconds", (0.0, 0.0)))),
    ("timid lane changes (lcSpeedGain 0-0.5)", (("lc_speed_gain", (0.0, 0.5)),)),
    ("city type mix (13% bicycles, 3x pedestrians)", (("bicycle_share", 0.13), ("passenger_share", 0.75),
                                                      ("pedestrian_density", (180.0, 450.0)))),
    ("parked cars allowed in tracks_to_predict", (("predict_parked_max", 8),)),
)


def _lever_measures(out: Path) -> dict:
    from motionscale.data.scene import MapFeatureType, ObjectType
    from motionscale.synth.stats import dataset_stats

    scenes = list(read_scenes([out]))
    stats = dataset_stats(scenes)
    vehicles = static = moving_states = rest_states = bent = lanes = 0
    for scene in scenes:
        t = scene.tracks
        vehicle = t.object_type == ObjectType.VEHICLE
        first = t.xy[np.arange(t.num_tracks), np.argmax(t.valid, axis=1)]
        away = np.where(t.valid, np.hypot(*(t.xy - first[:, None]).transpose(2, 0, 1)), 0.0).max(axis=1)
        vehicles += int(vehicle.sum())
        static += int((vehicle & (away < 1.0)).sum())
        movers = vehicle & (away >= 5.0)
        speed = np.hypot(t.state[..., 7], t.state[..., 8])
        moving_states += int(t.valid[movers].sum())
        rest_states += int((t.valid[movers] & (speed[movers] < 0.5)).sum())
        f = scene.map_features
        for i in np.flatnonzero((f.types == MapFeatureType.LANE) & ~f.interpolating):
            p = f.points[f.offsets[i]:f.offsets[i + 1], :2]
            span = np.hypot(*(p[-1] - p[0]))
            if p.shape[0] < 3 or span < 30:
                continue
            chord = (p[-1] - p[0]) / span
            rel = p - p[0]
            lanes += 1
            bent += int(np.abs(chord[0] * rel[:, 1] - chord[1] * rel[:, 0]).max() > 1.0)
    buckets = stats["tracks_to_predict"]["buckets"]
    merged = {k: v for k, v in buckets.items() if k not in ("straight_left", "straight_right")}
    merged["straight_sideways"] = buckets["straight_left"] + buckets["straight_right"]
    types = {k: stats["agent_types"].get(k, {}).get("share", 0.0) for k in REAL_COLUMN["types"]}
    speed = {q: stats["speed_mps"]["vehicle"][q] for q in REAL_COLUMN["vehicle_speed"]}
    return {
        "types": types,
        "vehicle_speed": speed,
        "buckets": {k: round(v, 4) for k, v in merged.items()},
        "static_vehicle_tracks": round(static / max(1, vehicles), 4),
        "at_rest_share_of_moving_vehicles": round(rest_states / max(1, moving_states), 4),
        "bent_lane_share": round(bent / max(1, lanes), 4),
        "to_real": {
            "type_mix_points": round(100 * max(abs(types[k] - v) for k, v in REAL_COLUMN["types"].items()), 2),
            "bucket_tv": round(0.5 * sum(abs(merged[k] - v) for k, v in REAL_COLUMN["buckets"].items()), 4),
            "vehicle_speed_rel": round(max(abs(speed[q] - v) / v for q, v in REAL_COLUMN["vehicle_speed"].items()), 3),
        },
    }


def lever_table(scenarios: int, seed: int, only: tuple[str, ...] = ()) -> list[dict]:
    """One row per :data:`LEVER_VARIANTS` entry (see the module docstring); ``only``: labels to run
    (all when empty). Each row is also printed to stderr as it is done."""
    rows = []
    for label, overrides in LEVER_VARIANTS:
        if only and label not in only:
            continue
        config = SynthConfig(scenarios=scenarios, seed=seed, shard_size=4, levers=overrides)
        out = Path(tempfile.mkdtemp(prefix="bench-synth-levers-"))
        try:
            start = time.perf_counter()
            generate_dataset(config, out, show_progress=False)
            wall = time.perf_counter() - start
            rows.append({"variant": label, "levers": [list(o) for o in overrides], "wall_seconds": round(wall, 1),
                         **_lever_measures(out)})
        finally:
            shutil.rmtree(out, ignore_errors=True)
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=32)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--preset", default=DEFAULT_PRESET)
    parser.add_argument("--segment-seconds", type=float, default=30.0)
    parser.add_argument("--levers", action="store_true", help="measure each urban lever's effect instead")
    parser.add_argument("--lever-scenarios", type=int, default=64)
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--variant", action="append", default=[], metavar="LABEL",
                        help="with --levers: run only this variant (repeatable; labels as in LEVER_VARIANTS)")
    args = parser.parse_args()
    if args.levers:
        print(json.dumps({"benchmark": "synth-levers", "sumo_version": sumo_version(),
                          "scenarios": args.lever_scenarios, "seed": args.seed, "real_column": REAL_COLUMN,
                          "variants": lever_table(args.lever_scenarios, args.seed, tuple(args.variant))}, indent=2))
        return 0

    config = SynthConfig(scenarios=args.scenarios, seed=args.seed, preset=args.preset,
                         segment_seconds=args.segment_seconds,
                         shard_size=max(1, -(-args.scenarios // args.workers)))
    out = Path(tempfile.mkdtemp(prefix="bench-synth-"))
    try:
        cpu_start = _cpu_seconds()
        start = time.perf_counter()
        synth = generate_dataset(config, out, workers=args.workers, show_progress=False)
        wall = time.perf_counter() - start
        cpu = _cpu_seconds() - cpu_start
        agents = np.array([s.num_tracks for s in read_scenes([out])])
        size = sum(p.stat().st_size for p in out.glob("synth.tfrecord-*"))
    finally:
        shutil.rmtree(out, ignore_errors=True)

    params = sample_run_params(args.preset, 777)
    with tempfile.TemporaryDirectory(prefix="bench-synth-read-") as tmp:
        files = build_run_files(params, Path(tmp), params.warmup_seconds + READ_STEPS * 0.1 + 1)
        bare, subscription, per_object = (_readout_ms(files, params, m) for m in ("bare", "subscription", "per_object"))

    scenario_seconds = synth.scenarios * args.segment_seconds
    result = {
        "benchmark": "synth",
        "sumo_version": sumo_version(),
        "preset": args.preset,
        "scenarios": synth.scenarios,
        "segment_seconds": args.segment_seconds,
        "workers": args.workers,
        "cpu_count": os.cpu_count(),
        "wall_seconds": round(wall, 2),
        "scenario_seconds_per_second_per_worker": round(scenario_seconds / wall / args.workers, 1),
        "cpu_seconds": round(cpu, 2),
        "scenario_seconds_per_cpu_second": round(scenario_seconds / cpu, 1),
        "simulated_seconds_per_second_per_worker": round(synth.simulated_seconds / wall / args.workers, 1),
        "goal_scenario_seconds_per_second_per_core": 60.0,
        "agents_per_scenario": {"mean": round(float(agents.mean()), 1), "min": int(agents.min()), "max": int(agents.max())},
        "runs": synth.runs,
        "failed_runs": synth.failed_runs,
        "megabytes_per_scenario": round(size / 1e6 / max(len(agents), 1), 3),
        "readout_ms_per_step": {
            "step_only": round(bare, 3),
            "subscription": round(subscription, 3),
            "per_object": round(per_object, 3),
            "per_object_over_subscription_readout": round((per_object - bare) / max(subscription - bare, 1e-6), 2),
        },
        "note": "shared machine: numbers are noisy; scenario-seconds count every AV choice "
                f"({config.avs_per_segment} per simulated segment, kept apart by {config.radius:.0f} m)",
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
