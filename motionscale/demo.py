"""``motionscale demo``: the whole pipeline on freshly simulated data, small enough for a laptop.

SUMO scenarios -> data stats and a picture -> training shards -> a compute-budgeted training run
-> evaluation of the model and the constant-velocity baseline on the validation split, with a
side-by-side table and pictures of the predicted modes.
Each stage is the ordinary CLI command, so the demo doubles as a worked example of them; a re-run
with the same --out picks up where an interrupted one stopped.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEMO_INPUTS = ["--max-agents", "32", "--max-roadgraph-segments", "128", "--max-traffic-lights", "8"]
"""Smaller scene inputs than the womd preset (E = 169 scene tokens instead of 593), for CPU training."""


def _stage(title: str) -> None:
    print(f"\n== {title} ==", flush=True)


def comparison_table(reports: dict) -> str:
    """Side-by-side minADE / minFDE / wADE per agent group and 8 s WOMD metrics of
    :class:`~motionscale.evaluate.results.EvaluationReport` s."""
    names = list(reports)
    lines = [f"{'':<22}" + "".join(f"{n:>20}" for n in names)]
    for group in reports[names[0]].metrics.displacement:
        for metric in ("min_ade", "min_fde", "wade"):
            values = [getattr(reports[n].metrics.displacement[group], metric) for n in names]
            lines.append(f"{group + ' ' + metric:<22}" + "".join(f"{v:>20.3f}" if v is not None else f"{'-':>20}" for v in values))
    for kind in ("vehicle", "pedestrian", "cyclist"):
        for metric in ("miss_rate", "mean_average_precision"):
            values = [getattr(reports[n].metrics.womd[kind]["8s"], metric) for n in names]
            lines.append(f"{kind + ' 8s ' + metric.replace('mean_average_precision', 'mAP'):<22}"
                         + "".join(f"{v:>20.3f}" for v in values))
    return "\n".join(lines)


def cmd_demo(args: argparse.Namespace) -> int:
    """Run every stage, printing each one's output; return the first non-zero status."""
    from motionscale.cli import main

    out = Path(args.out)
    sumo, shards, run = out / "sumo", out / "shards", out / "run"
    quiet = ["--quiet"] if args.quiet else []
    stages = [
        (f"simulate {args.scenarios} SUMO scenarios of {args.segment_seconds:g} s (urban preset)",
         ["data", "synth", "--out", str(sumo), "--preset", "urban", "--scenarios", str(args.scenarios),
          "--seed", str(args.seed), "--segment-seconds", str(args.segment_seconds), *quiet]),
        ("what the data holds", ["data", "stats", str(sumo)]),
        ("one scene", ["data", "show", str(sumo), "--out", str(out / "scene.png"), "--radius", "70"]),
        ("training examples (womd preset, 0.5 s window stride, CPU-sized inputs)",
         ["data", "prepare", str(sumo), "--preset", "womd", "--window-stride", "0.5", *DEMO_INPUTS,
          "--val-fraction", "0.15", "--out", str(shards), *(["--no-progress"] if args.quiet else [])]),
    ]
    if (run / "summary.json").exists():
        print(f"\n(training already finished: {run / 'summary.json'})")
    elif (run / "checkpoint.pt").exists():
        stages.append(("resume training", ["train", "--resume", str(run), *quiet]))
    else:
        stages.append((f"train L={args.layers} d={args.width} under {args.budget_flops:.1e} FLOPs",
                       ["train", "--data", str(shards), "--layers", str(args.layers), "--width", str(args.width),
                        "--batch", "16", "--budget-flops", str(args.budget_flops), "--seed", str(args.seed),
                        "--out", str(run), *quiet]))
    evaluations = out / "evaluation"
    progress = ["--no-progress"] if args.quiet else []
    stages += [
        (f"evaluate the model ({args.rollouts} rollouts per example)",
         ["evaluate", "--checkpoint", str(run), "--data", str(shards), "--rollouts", str(args.rollouts),
          "--seed", str(args.seed), "--out", str(evaluations / "model.json"), "--plots", str(evaluations / "plots"),
          "--plot-examples", "2", *progress]),
        ("evaluate the constant-velocity baseline",
         ["evaluate", "--baseline", "constant-velocity", "--data", str(shards),
          "--out", str(evaluations / "constant_velocity.json"), *progress]),
    ]
    for title, argv in stages:
        _stage(title)
        status = main(argv)
        if status:
            return status
    _stage("model vs constant velocity (validation split)")
    from motionscale.evaluate.results import EvaluationReport

    reports = {name: EvaluationReport.read(evaluations / f"{file}.json")
               for name, file in (("model", "model"), ("constant velocity", "constant_velocity"))}
    print(comparison_table(reports))
    print(f"\ndone: {out}/scene.png, {evaluations}/plots/, run directory {run} (summary.json, metrics.jsonl, tb/)")
    return 0


def register(subparsers) -> None:
    """Add the ``demo`` command."""
    demo = subparsers.add_parser(
        "demo", help="simulate data, train and evaluate a small model",
        description="The whole pipeline on freshly simulated SUMO data: synth -> stats -> show -> prepare -> "
                    "train under a small FLOP budget -> evaluate the model and the constant-velocity baseline. A few "
                    "minutes on 2 CPU cores; re-running with the same --out resumes.")
    demo.add_argument("--out", default="demo", help="output folder (default ./demo)")
    demo.add_argument("--scenarios", type=int, default=48, help="SUMO scenarios to simulate (default 48)")
    demo.add_argument("--segment-seconds", type=float, default=20.0, help="scenario length (default 20 s)")
    demo.add_argument("--layers", type=int, default=2, help="layers per stack (default 2)")
    demo.add_argument("--width", type=int, default=64, help="model width (default 64)")
    # 5e12 FLOPs: ~1000 steps of batch 16 at E = 169, ~19 epochs of the 836 training windows of
    # the default data, where the validation loss of the L2 d64 model is near its best.
    demo.add_argument("--budget-flops", type=float, default=5e12, help="training compute budget (default 5e12)")
    demo.add_argument("--rollouts", type=int, default=32, help="rollouts per example in the evaluation (default 32)")
    demo.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    demo.add_argument("--quiet", action="store_true", help="no progress bars")
    demo.set_defaults(func=cmd_demo)
