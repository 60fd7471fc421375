"""Forecast quality at a fixed data set and budget: validation loss per agent group and
minADE / minFDE / miss rate / mAP of a trained model against constant velocity, on the SUMO
validation split and on real WOMD scenes. Prints one JSON object.

    python bench/forecast_quality.py --work DIR [--scenarios 48] [--preset urban] [--budget-flops 1.2e13]
        [--layers 2] [--width 64] [--real tests/data/womd]

Every stage is the ordinary CLI (``python -m motionscale.cli``), so the same script measures
any commit: put that commit's source first on ``PYTHONPATH`` and give it its own ``--work``.
The SUMO scenarios are simulated once into ``--sumo`` (default ``DIR/sumo``) and reused, so two
commits can be compared on the very same scenes. The real scenes in ``tests/data/womd`` are three
(two Scenario records and one tf.Example scene): a smoke test of sim-to-real, not a benchmark.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

INPUTS = ["--max-agents", "32", "--max-roadgraph-segments", "128", "--max-traffic-lights", "8"]


def cli(*argv: str) -> None:
    """Run one motionscale command; stop with its output when it fails."""
    done = subprocess.run([sys.executable, "-m", "motionscale.cli", *argv], capture_output=True, text=True)
    if done.returncode:
        sys.exit(f"motionscale {' '.join(argv)} failed ({done.returncode}):\n{done.stdout[-2000:]}{done.stderr[-2000:]}")


def metrics_row(report: dict) -> dict:
    """The numbers compared: displacement per group and WOMD 8 s metrics per type."""
    metrics = report["metrics"]
    row = {f"{group}_{name}": values[name] for group, values in metrics["displacement"].items()
           for name in ("min_ade", "min_fde") if values["agents"]}
    for kind, horizons in metrics["womd"]["by_type"].items():
        row[f"{kind}_8s_miss_rate"] = horizons["8s"]["miss_rate"]
        row[f"{kind}_8s_map"] = horizons["8s"]["mean_average_precision"]
    return row


def main() -> None:
    """Simulate (once), prepare, train, evaluate; print the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", required=True, type=Path)
    parser.add_argument("--sumo", type=Path, help="scenario folder to reuse or create (default WORK/sumo)")
    parser.add_argument("--scenarios", type=int, default=48)
    parser.add_argument("--preset", help="SUMO preset of the simulated scenarios (default: data synth's)")
    parser.add_argument("--budget-flops", type=float, default=1.2e13)
    parser.add_argument("--layers", type=int, default=2)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--rollouts", type=int, default=32)
    parser.add_argument("--real", type=Path, default=Path("tests/data/womd"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    work = args.work
    sumo = args.sumo or work / "sumo"
    started = time.perf_counter()
    if not (sumo / "manifest.json").exists():
        cli("data", "synth", "--out", str(sumo), "--scenarios", str(args.scenarios), "--seed", str(args.seed),
            "--segment-seconds", "20", "--quiet", *(["--preset", args.preset] if args.preset else []))
    shards, run, evals = work / "shards", work / "run", work / "eval"
    if not (shards / "manifest.json").exists():
        cli("data", "prepare", str(sumo), "--preset", "womd", "--window-stride", "0.5", *INPUTS,
            "--val-fraction", "0.15", "--out", str(shards), "--no-progress")
    if not (run / "summary.json").exists():
        cli("train", "--data", str(shards), "--layers", str(args.layers), "--width", str(args.width),
            "--batch", str(args.batch), "--budget-flops", str(args.budget_flops), "--seed", str(args.seed),
            "--out", str(run), "--quiet")
    results: dict[str, dict] = {}
    for data_name, data in (("sumo_validation", shards), ("real_womd", args.real)):
        for predictor, flags in (("model", ["--checkpoint", str(run), "--rollouts", str(args.rollouts)]),
                                 ("constant_velocity", ["--baseline", "constant-velocity"])):
            out = evals / f"{data_name}_{predictor}.json"
            if not out.exists():
                cli("evaluate", *flags, "--data", str(data), "--seed", str(args.seed), "--out", str(out),
                    "--no-progress")
            results.setdefault(data_name, {})[predictor] = metrics_row(json.loads(out.read_text()))
    summary = json.loads((run / "summary.json").read_text())
    print(json.dumps({
        "benchmark": "forecast_quality",
        "run": {k: summary[k] for k in ("layers", "width", "budget_flops", "steps", "examples_seen",
                                         "train_flops_per_example", "wall_time_s") if k in summary},
        "validation_loss": {k: v for k, v in summary.items() if k.startswith("val_loss")},
        "metrics": results,
        "wall_s": time.perf_counter() - started,
    }, indent=2))


if __name__ == "__main__":
    main()
