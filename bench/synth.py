"""Benchmark of the SUMO data engine; prints one JSON object.

1. End to end: ``generate_dataset`` for a city preset (default 32 scenarios of 30 s, one shard per
   worker): scenario-seconds written per wall second per worker (goal >= 60 with >= 50 agents
   per scenario), simulated seconds per wall second, agents per scenario.
2. Read-out: the same recorded stretch of one run read with libsumo subscriptions vs per-object
   calls (``getPosition`` / ``getAngle`` / ``getSpeed`` for every vehicle and person), each from a
   fresh load with the same seed, minus the cost of stepping alone; the ratio is the baseline.

Run: ``.venv/bin/python bench/synth.py [--scenarios N] [--workers W] [--preset P]``.
"""

from __future__ import annotations

import argparse
import json
import os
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


def _readout_ms(files, params, mode: str) -> float:
    """Wall milliseconds per step of READ_STEPS recorded steps after warm-up, reading with ``mode``."""
    ls = load_libsumo()
    variables = (ls.constants.VAR_POSITION, ls.constants.VAR_ANGLE, ls.constants.VAR_SPEED)
    ls.start([str(sumo_binary("sumo")), "-n", str(files.network), "-r", ",".join(map(str, files.routes)),
              "-a", str(files.vehicle_types), "--step-length", "0.1", "--seed", str(params.seed),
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=32)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--preset", default=DEFAULT_PRESET)
    parser.add_argument("--segment-seconds", type=float, default=30.0)
    args = parser.parse_args()

    config = SynthConfig(scenarios=args.scenarios, seed=12345, preset=args.preset,
                         segment_seconds=args.segment_seconds,
                         shard_size=max(1, -(-args.scenarios // args.workers)))
    out = Path(tempfile.mkdtemp(prefix="bench-synth-"))
    try:
        start = time.perf_counter()
        manifest = generate_dataset(config, out, workers=args.workers, show_progress=False)
        wall = time.perf_counter() - start
        agents = np.array([s.num_tracks for s in read_scenes([out])])
        size = sum(p.stat().st_size for p in out.glob("synth.tfrecord-*"))
    finally:
        shutil.rmtree(out, ignore_errors=True)

    params = sample_run_params("city", 777)
    with tempfile.TemporaryDirectory(prefix="bench-synth-read-") as tmp:
        files = build_run_files(params, Path(tmp), params.warmup_seconds + READ_STEPS * 0.1 + 1)
        bare, subscription, per_object = (_readout_ms(files, params, m) for m in ("bare", "subscription", "per_object"))

    scenario_seconds = manifest["totals"]["scenarios"] * args.segment_seconds
    result = {
        "benchmark": "synth",
        "sumo_version": sumo_version(),
        "preset": args.preset,
        "scenarios": manifest["totals"]["scenarios"],
        "segment_seconds": args.segment_seconds,
        "workers": args.workers,
        "cpu_count": os.cpu_count(),
        "wall_seconds": round(wall, 2),
        "scenario_seconds_per_second_per_worker": round(scenario_seconds / wall / args.workers, 1),
        "simulated_seconds_per_second_per_worker": round(manifest["totals"]["simulated_seconds"] / wall / args.workers, 1),
        "goal_scenario_seconds_per_second_per_core": 60.0,
        "agents_per_scenario": {"mean": round(float(agents.mean()), 1), "min": int(agents.min()), "max": int(agents.max())},
        "runs": manifest["totals"]["runs"],
        "failed_runs": manifest["totals"]["failed_runs"],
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
