"""``motionscale evaluate``: a trained run or a kinematic baseline on a validation split or on raw
scenario files — minADE / minFDE / wADE per agent group and the WOMD motion metrics."""

from __future__ import annotations

import argparse
import contextlib

HELP = {
    "checkpoint": "run directory of `motionscale train` (its last checkpoint and example config)",
    "baseline": "evaluate a kinematic baseline instead of a model (one mode, probability 1)",
    "data": "a prepared shard directory (its validation split, scenes re-read from the manifest's "
            "sources) or scenario files / folders of any source (every scene)",
    "rollouts": "joint rollouts R sampled per example; a list (8,16,...,1024) evaluates every R on the same "
                "examples from one sample of the largest (its first R rollouts), with per-R results in the JSON",
    "modes": "modes K for minADE / minFDE / wADE",
    "womd_modes": "modes K for the WOMD metrics (at most 6: the official config scores 6 predictions)",
    "top_p": "nucleus sampling mass",
    "temperature": "sampling temperature",
    "batch": "examples per batch",
    "memory_mb": "memory budget of one sampling call; rollouts are sampled in chunks that fit",
    "seed": "seed of the sampling generator (same seed, batch and memory budget: same numbers)",
    "max_examples": "stop after this many examples",
    "agents": "evaluated agents: every modeled agent, or only those in the scene's tracks_to_predict",
    "threshold": "NMS coverage radius of the endpoints (m)",
    "iterations": "k-means refinement rounds after NMS",
    "aggregation": "modes per agent (marginal, the report's metrics) or per joint future of all modeled agents",
    "mode_scores": "a mode's probability: the share of rollouts in it, or their summed likelihood under the model "
                   "(docs/diagnostics.md)",
    "score_temperature": "mode probabilities become mass^(1/T), renormalised (1: the plain shares; the default 0.5 "
                         "earned the best WOMD mAP on SUMO validation, docs/diagnostics.md)",
    "preset": "example preset for a baseline on scenario files (default womd; a model uses its run's config)",
    "device": "auto, cpu or cuda",
    "threads": "torch CPU threads (0: torch's default)",
    "json": "print the result as JSON instead of the table",
    "out": "also write the JSON result to this file (atomically)",
    "plots": "write bird's-eye views with the predicted modes and the ground truth to this folder",
    "plot_examples": "how many examples (the first ones) --plots draws",
    "no_progress": "no progress bar",
}


def _loss_only(args: argparse.Namespace) -> int:
    """``--loss``: the checkpoint's cross-entropy on the shards, per agent group and ablation."""
    import json

    from motionscale.errors import ConfigError, check_output_file
    from motionscale.io import write_json
    from motionscale.train.loss_eval import evaluate_loss
    from motionscale.train.runtime import pick_device

    if args.checkpoint is None or len(args.data) != 1:
        raise ConfigError("--loss needs --checkpoint RUN and one shard directory as --data")
    if args.out:
        check_output_file(args.out, "--out")
    with _torch_threads(args.threads):
        result = evaluate_loss(args.checkpoint, args.data[0], split=args.split,
                               ablations=[a for a in (args.ablate or "").split(",") if a],
                               batch_size=args.batch, device=str(pick_device(args.device)), av_flag=args.av_flag)
    report = {"checkpoint": str(args.checkpoint), "data": args.data[0], **result}
    if args.out:
        write_json(args.out, report)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    rows = [("", result["loss"]), *result["ablations"].items()]
    keys = [k for k in result["loss"]]
    print(f"loss per token on the {result['split']} split ({result['examples']} examples)")
    print(f"  {'inputs':<20}" + "".join(f"{k.removeprefix('val_loss').lstrip('_') or 'all':>12}" for k in keys))
    for name, losses in rows:
        label = "full scene" if not name else f"without {name}"
        print(f"  {label:<20}" + "".join(f"{losses[k]:>12.4f}" for k in keys))
    return 0


def _rollout_counts(text: str) -> list[int]:
    """``--rollouts 64`` or ``--rollouts 8,16,32``: sorted distinct positive counts."""
    try:
        counts = sorted({int(part) for part in text.split(",") if part.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a count or a comma-separated list of counts, got {text!r}") from None
    if not counts or counts[0] < 1:
        raise argparse.ArgumentTypeError(f"rollout counts must be >= 1, got {text!r}")
    return counts


def _inference_flops(predictor, args) -> dict[str, dict[str, int]]:
    """Per R: the model's and the aggregation's FLOPs per example (docs/evaluate.md)."""
    from motionscale.model.accounting import inference_flops

    out = {}
    for r in args.rollouts:
        flops = inference_flops(predictor.model.cfg, r, args.womd_modes, iterations=args.iterations,
                                marginal=args.aggregation == "marginal")
        out[str(r)] = {"model": flops.model, "aggregation": flops.aggregation, "total": flops.total}
    return out


@contextlib.contextmanager
def _torch_threads(threads: int):
    """torch's CPU threads set to ``threads`` (0: unchanged) for the block, then restored, so an
    in-process caller keeps its own setting."""
    if not threads:
        yield
        return
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _load_model(args: argparse.Namespace):
    """(ModelPredictor, its example config, description) of ``--checkpoint``."""
    from motionscale.errors import ConfigError
    from motionscale.predict.predictors import ModelPredictor
    from motionscale.train.checkpoint import load_trained_model
    from motionscale.train.runtime import pick_device

    if args.preset:
        raise ConfigError("--preset is for baselines; a model is evaluated with its run's example config")
    device = str(pick_device(args.device))
    model, config = load_trained_model(args.checkpoint, device)
    predictor = ModelPredictor(model, config, rollouts=max(args.rollouts), top_p=args.top_p, temperature=args.temperature,
                               seed=args.seed, device=device, memory_mb=args.memory_mb, threshold=args.threshold,
                               iterations=args.iterations, aggregation=args.aggregation, mode_scores=args.mode_scores,
                               score_temperature=args.score_temperature)
    description = {"name": "model", "checkpoint": str(args.checkpoint), "layers": model.cfg.layers,
                   "width": model.cfg.width, "device": device}
    return predictor, config, description


def _write_plots(folder: str, plotted, config) -> list[str]:
    from pathlib import Path

    import numpy as np

    from motionscale.evaluate.frames import future_truth
    from motionscale.viz.modes import save_modes_plot

    written = []
    for n, (item, modes, b, evaluated) in enumerate(plotted):
        tracks = item.example.modeled.track_index[evaluated]
        keep = modes.valid[b][evaluated]
        truth_xy, truth_valid = future_truth(item.scene, item.example.current_index, tracks, config.future_steps,
                                             config.action_stride)
        path = Path(folder) / f"{n:03d}_{item.scene.scenario_id}_{item.example.current_index}.png"
        save_modes_plot(path, item.scene, item.example.current_index, tracks,
                        modes.trajectories[b][evaluated], np.where(keep, modes.probabilities[b][evaluated], np.nan),
                        truth_xy, truth_valid,
                        title=f"scenario {item.scene.scenario_id} · step {item.example.current_index} · "
                              f"{int(keep.any(axis=0).sum())} modes, {int(np.sum(evaluated))} agents")
        written.append(str(path))
    return written


def _check_womd_modes(womd_modes: int) -> None:
    """Refuse a K the WOMD metrics would not use: the official config scores at most
    ``max_predictions`` (6) trajectories per agent and drops the rest, so K = 8 would be reported
    while 6 were scored."""
    from motionscale.errors import ConfigError
    from motionscale.metrics import MotionMetricsConfig

    limit = MotionMetricsConfig().max_predictions
    if womd_modes > limit:
        raise ConfigError(f"--womd-modes {womd_modes}: the WOMD motion metrics score at most {limit} modes per agent "
                          f"(the official config's max_predictions); use --modes for K = {womd_modes} in "
                          "minADE / minFDE / wADE")


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Run the evaluation and print / write the result."""
    import json
    import sys
    import time

    from tqdm import tqdm

    from motionscale.errors import ConfigError, DataError, check_output_dir, check_output_file
    from motionscale.evaluate.evaluator import run_evaluation, summarize
    from motionscale.evaluate.results import EvaluationReport
    from motionscale.predict.predictors import BaselinePredictor
    from motionscale.evaluate.report import format_report
    from motionscale.evaluate.sources import open_eval_data
    from motionscale.examples import preset
    from motionscale.io import atomic_write

    if (args.checkpoint is None) == (args.baseline is None):
        raise ConfigError("give exactly one of --checkpoint RUN and --baseline NAME")
    if args.loss or args.ablate:
        return _loss_only(args)
    _check_womd_modes(args.womd_modes)
    # Checked before the work, so a finished evaluation is not lost to an unwritable path.
    if args.out:
        check_output_file(args.out, "--out")
    if args.plots:
        check_output_dir(args.plots, "--plots")
    if args.checkpoint is not None:
        predictor, config, description = _load_model(args)
        data = open_eval_data(args.data, config)
    else:  # a baseline follows --preset, else the shards' config, else the womd preset
        data = open_eval_data(args.data, preset(args.preset) if args.preset else None)
        predictor, description = BaselinePredictor(args.baseline, data.config), {"name": args.baseline}
    config = data.config
    is_model = description["name"] == "model"
    total = data.total if args.max_examples is None else min(data.total or args.max_examples, args.max_examples)
    start = time.perf_counter()
    with tqdm(total=total, unit="example", desc="evaluate", disable=args.no_progress, file=sys.stderr) as bar, \
            _torch_threads(args.threads if is_model else 0):
        result = run_evaluation(data.items(), predictor, config=config, modes=args.modes, womd_modes=args.womd_modes,
                                batch_size=args.batch, max_examples=args.max_examples, agents=args.agents,
                                keep_for_plots=args.plot_examples if args.plots else 0, progress=bar,
                                rollout_counts=args.rollouts if is_model and len(args.rollouts) > 1 else None)
    if result.examples == 0:
        skipped = ", ".join(f"{reason} {n}" for reason, n in sorted(data.skipped.items())) or "no scenes"
        raise DataError(f"no example to evaluate with the {config.name!r} preset (skipped: {skipped})", path=data.path)
    metrics = summarize(result, wall_s=time.perf_counter() - start)
    report = EvaluationReport(
        predictor=description,
        data={"path": data.path, "kind": data.kind, "split": "validation" if data.kind == "shards" else None},
        settings={
            "preset": config.name, "horizon_s": config.future_steps / config.tokens.steps_per_second,
            "agents": args.agents, "modes": args.modes if is_model else 1, "womd_modes": args.womd_modes if is_model else 1,
            "rollouts": max(args.rollouts) if is_model else None,
            "rollout_counts": args.rollouts if is_model and len(args.rollouts) > 1 else None,
            "inference_flops_per_example": _inference_flops(predictor, args) if is_model else None, "top_p": args.top_p if is_model else None,
            "temperature": args.temperature if is_model else None, "seed": args.seed if is_model else None,
            "threshold": args.threshold if is_model else None, "iterations": args.iterations if is_model else None,
            "aggregation": args.aggregation if is_model else None,
            "mode_scores": args.mode_scores if is_model else None,
            "score_temperature": args.score_temperature if is_model else None,
            "batch": args.batch, "memory_mb": args.memory_mb if is_model else None, "max_examples": args.max_examples,
        },
        skipped=dict(sorted(data.skipped.items())),
        metrics=metrics,
        plots=_write_plots(args.plots, result.plotted, config) if args.plots else [],
    )
    text = json.dumps(report.to_dict(), indent=2)
    if args.out:
        with atomic_write(args.out, "w") as handle:
            handle.write(text + "\n")
    print(text if args.json else format_report(report))
    return 0


def register(subparsers) -> None:
    """Add the ``evaluate`` command."""
    from motionscale.predict.aggregate import (DEFAULT_ITERATIONS, DEFAULT_THRESHOLD, EVALUATION_SCORE_TEMPERATURE,
                                               MODE_SCORES)
    from motionscale.evaluate.evaluator import AGENT_SETS
    from motionscale.predict.predictors import BASELINES

    parser = subparsers.add_parser(
        "evaluate", help="metrics of a trained model or a baseline (minADE/minFDE/wADE, WOMD metrics)",
        description="Evaluate a trained run (--checkpoint) or a kinematic baseline (--baseline) on the validation "
        "split of a shard directory or on scenario files: R sampled joint rollouts per example are decoded to the "
        "world frame, aggregated (NMS + k-means) into K modes, and scored — minADE, minFDE, wADE per agent group "
        "(K = --modes) and the WOMD motion metrics per type at 3/5/8 s (K = --womd-modes). See docs/evaluate.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    predictor = parser.add_argument_group("predictor (exactly one)")
    predictor.add_argument("--checkpoint", metavar="RUN", help=HELP["checkpoint"])
    predictor.add_argument("--baseline", choices=BASELINES, help=HELP["baseline"])
    parser.add_argument("--data", nargs="+", required=True, metavar="PATH", help=HELP["data"])
    parser.add_argument("--rollouts", type=_rollout_counts, default=[64], help=HELP["rollouts"])
    parser.add_argument("--modes", type=int, default=12, help=HELP["modes"])
    parser.add_argument("--womd-modes", type=int, default=6, help=HELP["womd_modes"])
    parser.add_argument("--top-p", type=float, default=0.95, help=HELP["top_p"])
    parser.add_argument("--temperature", type=float, default=1.0, help=HELP["temperature"])
    parser.add_argument("--batch", type=int, default=8, help=HELP["batch"])
    parser.add_argument("--memory-mb", type=float, default=1024.0, help=HELP["memory_mb"])
    parser.add_argument("--seed", type=int, default=0, help=HELP["seed"])
    parser.add_argument("--max-examples", type=int, default=None, help=HELP["max_examples"])
    parser.add_argument("--agents", choices=AGENT_SETS, default="modeled", help=HELP["agents"])
    parser.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD, help=HELP["threshold"])
    parser.add_argument("--iterations", type=int, default=DEFAULT_ITERATIONS, help=HELP["iterations"])
    parser.add_argument("--aggregation", choices=("marginal", "joint"), default="marginal", help=HELP["aggregation"])
    parser.add_argument("--mode-scores", choices=MODE_SCORES, default="shares", help=HELP["mode_scores"])
    parser.add_argument("--score-temperature", type=float, default=EVALUATION_SCORE_TEMPERATURE,
                        help=HELP["score_temperature"])
    loss = parser.add_argument_group("loss only (no sampling)")
    loss.add_argument("--loss", action="store_true",
                      help="the checkpoint's cross-entropy per agent group on --data shards, which may be built with "
                           "another example config than the run's (e.g. the AV modeled); what the model cannot read "
                           "(token grid, horizon, input sizes) is refused by field")
    loss.add_argument("--ablate", metavar="INPUT[,INPUT...]",
                      help="also the loss with these inputs hidden (validity off): scene, other_agents, roadgraph, "
                           "traffic_lights (implies --loss)")
    loss.add_argument("--split", choices=("validation", "train"), default="validation", help="shard split for --loss")
    loss.add_argument("--av-flag", choices=("auto", "data", "hidden"), default="auto",
                      help="the modeled AV's flag for --loss: as the data has it, or hidden (the AV read as an "
                           "ordinary vehicle); auto: hidden for a run trained without the AV in its targets, which "
                           "never trained the flag (default auto)")
    parser.add_argument("--preset", choices=("womd", "paper"), default=None, help=HELP["preset"])
    parser.add_argument("--device", default="auto", help=HELP["device"])
    parser.add_argument("--threads", type=int, default=0, help=HELP["threads"])
    parser.add_argument("--json", action="store_true", help=HELP["json"])
    parser.add_argument("--out", metavar="FILE.json", help=HELP["out"])
    parser.add_argument("--plots", metavar="DIR", help=HELP["plots"])
    parser.add_argument("--plot-examples", type=int, default=4, help=HELP["plot_examples"])
    parser.add_argument("--no-progress", action="store_true", help=HELP["no_progress"])
    parser.set_defaults(func=cmd_evaluate)
