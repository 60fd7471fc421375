"""``motionscale demo``: the whole pipeline on freshly simulated data, small enough for a laptop.

SUMO scenarios -> data stats and a picture -> training shards -> a compute-budgeted training run
-> evaluation of the model and the constant-velocity baseline on the validation split, with a
side-by-side table and pictures of the predicted modes.
Each stage is the library function behind its command (``generate_dataset``, ``prepare``,
``train``, ``evaluate``), so the demo doubles as a worked example of the stage APIs; a re-run with
the same --out picks up where an interrupted one stopped.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from motionscale.io import dumps

DEMO_INPUTS = {"max_agents": 32, "max_roadgraph_segments": 128, "max_traffic_lights": 8}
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
    """Run every stage, printing each one's output."""
    from motionscale.data.sources import read_scenes
    from motionscale.evaluate import EvaluationSettings, evaluate
    from motionscale.evaluate.report import format_report
    from motionscale.shards import PrepareSettings, prepare
    from motionscale.synth.engine import SynthConfig, generate_dataset
    from motionscale.synth.stats import dataset_stats, format_stats
    from motionscale.train.checkpoint import load_run_config
    from motionscale.train.config import TrainConfig
    from motionscale.train.run_paths import RunPaths
    from motionscale.train.trainer import train
    from motionscale.viz.scene_plot import save_scene_plot

    out = Path(args.out)
    sumo, shards, run = out / "sumo", out / "shards", RunPaths(out / "run")
    progress = not args.quiet

    _stage(f"simulate {args.scenarios} SUMO scenarios of {args.segment_seconds:g} s (urban preset)")
    synth = SynthConfig(scenarios=args.scenarios, seed=args.seed, preset="urban", segment_seconds=args.segment_seconds)
    print(generate_dataset(synth, sumo, show_progress=progress).describe())

    _stage("what the data holds")
    print(format_stats(dataset_stats(read_scenes([sumo]))))

    _stage("one scene")
    scene = next(iter(read_scenes([sumo])))
    save_scene_plot(scene, out / "scene.png", radius=70.0)
    print(f"wrote {out / 'scene.png'} (scenario {scene.scenario_id}, step {scene.current_index})")

    _stage("training examples (womd preset, 0.5 s window stride, CPU-sized inputs)")
    examples = PrepareSettings(sources=(str(sumo),), preset="womd", window_stride=0.5, val_fraction=0.15, **DEMO_INPUTS)
    print(prepare(examples, shards, progress=progress).describe())

    if run.summary.exists():
        print(f"\n(training already finished: {run.summary})")
    else:
        resume = run.checkpoint.exists()
        _stage("resume training" if resume else f"train L={args.layers} d={args.width} under {args.budget_flops:.1e} FLOPs")
        config = load_run_config(run.root).replace(out=str(run.root)) if resume else TrainConfig(
            data=str(shards), out=str(run.root), layers=args.layers, width=args.width, batch=16,
            budget_flops=args.budget_flops, seed=args.seed)
        print(dumps(train(config, resume=resume, progress=progress)))

    evaluations = out / "evaluation"
    reports = {}
    _stage(f"evaluate the model ({args.rollouts} rollouts per example)")
    reports["model"] = evaluate(EvaluationSettings(
        checkpoint=str(run.root), data=(str(shards),), rollouts=(args.rollouts,), seed=args.seed,
        out=str(evaluations / "model.json"), plots=str(evaluations / "plots"), plot_examples=2), progress=progress)
    print(format_report(reports["model"]))
    _stage("evaluate the constant-velocity baseline")
    reports["constant velocity"] = evaluate(EvaluationSettings(
        baseline="constant-velocity", data=(str(shards),), out=str(evaluations / "constant_velocity.json")),
        progress=progress)
    print(format_report(reports["constant velocity"]))

    _stage("model vs constant velocity (validation split)")
    print(comparison_table(reports))
    print(f"\ndone: {out}/scene.png, {evaluations}/plots/, run directory {run.root} (summary.json, metrics.jsonl, tb/)")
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
