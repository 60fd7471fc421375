"""``motionscale evaluate``: a trained run or a kinematic baseline on a validation split or on raw
scenario files — minADE / minFDE / wADE per agent group and the WOMD motion metrics; or, with
``--loss``, a checkpoint's cross-entropy on any shards."""

from __future__ import annotations

import argparse


def _loss_only(args: argparse.Namespace, settings) -> int:
    """``--loss``: the checkpoint's cross-entropy on the shards, per agent group and ablation."""
    from motionscale.errors import ConfigError, check_output_file
    from motionscale.evaluate.loss import evaluate_loss
    from motionscale.model.threads import torch_threads
    from motionscale.io import dumps, write_json
    from motionscale.train.runtime import pick_device

    if settings.checkpoint is None or len(settings.data) != 1:
        raise ConfigError("--loss needs --checkpoint RUN and one shard directory as --data")
    if settings.out:
        check_output_file(settings.out, "--out")
    with torch_threads(settings.threads):
        result = evaluate_loss(settings.checkpoint, settings.data[0], split=args.split,
                               ablations=[a for a in (args.ablate or "").split(",") if a],
                               batch_size=settings.batch, device=str(pick_device(settings.device)),
                               av_flag=args.av_flag)
    report = {"checkpoint": settings.checkpoint, "data": settings.data[0], **result}
    if settings.out:
        write_json(settings.out, report)
    if args.json:
        print(dumps(report))
        return 0
    rows = [("", result["loss"]), *result["ablations"].items()]
    keys = [k for k in result["loss"]]
    print(f"loss per token on the {result['split']} split ({result['examples']} examples)")
    print(f"  {'inputs':<20}" + "".join(f"{k.removeprefix('val_loss').lstrip('_') or 'all':>12}" for k in keys))
    for name, losses in rows:
        label = "full scene" if not name else f"without {name}"
        print(f"  {label:<20}" + "".join(f"{losses[k]:>12.4f}" for k in keys))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Run the evaluation (or the loss evaluation) and print the table or the JSON."""
    from motionscale.evaluate.report import format_report
    from motionscale.evaluate.run import evaluate
    from motionscale.evaluate.settings import EvaluationSettings
    from motionscale.io import dumps
    from motionscale.settings import overrides

    settings = EvaluationSettings(**overrides(EvaluationSettings, vars(args)))
    if args.loss or args.ablate:
        return _loss_only(args, settings)
    report = evaluate(settings, progress=not args.no_progress)
    print(dumps(report.to_dict()) if args.json else format_report(report))
    return 0


def register(subparsers) -> None:
    """Add the ``evaluate`` command."""
    import dataclasses

    from motionscale.cliargs import add_settings_arguments
    from motionscale.evaluate.settings import SECTIONS, EvaluationSettings
    from motionscale.settings import help_of

    parser = subparsers.add_parser(
        "evaluate", help="metrics of a trained model or a baseline (minADE/minFDE/wADE, WOMD metrics)",
        description="Evaluate a trained run (--checkpoint) or a kinematic baseline (--baseline) on the validation "
        "split of a shard directory or on scenario files: R sampled joint rollouts per example are decoded to the "
        "world frame, aggregated (NMS + k-means) into K modes, and scored — minADE, minFDE, wADE per agent group "
        "(K = --modes) and the WOMD motion metrics per type at 3/5/8 s (K = --womd-modes). See docs/evaluate.md.",
    )
    data = next(f for f in dataclasses.fields(EvaluationSettings) if f.name == "data")
    parser.add_argument("--data", nargs="+", required=True, metavar="PATH", help=help_of(data))
    parser.add_argument("--json", action="store_true", help="print the result as JSON instead of the table")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_settings_arguments(parser, EvaluationSettings, sections=SECTIONS, skip=("data",))
    loss = parser.add_argument_group("loss only (no sampling)")
    loss.add_argument("--loss", action="store_true",
                      help="the checkpoint's cross-entropy per agent group on --data shards, which may be built with "
                           "another example config than the run's (e.g. the AV modeled); what the model cannot read "
                           "(token grid, horizon, input sizes) is refused by field")
    loss.add_argument("--ablate", metavar="INPUT[,INPUT...]",
                      help="also the loss with these inputs hidden (validity off): scene, other_agents, roadgraph, "
                           "traffic_lights (implies --loss)")
    loss.add_argument("--split", choices=("validation", "train"), default="validation",
                      help="shard split for --loss (default validation)")
    loss.add_argument("--av-flag", choices=("auto", "data", "hidden"), default="auto",
                      help="the modeled AV's flag for --loss: as the data has it, or hidden (the AV read as an "
                           "ordinary vehicle); auto: hidden for a run trained without the AV in its targets, which "
                           "never trained the flag (default auto)")
    parser.set_defaults(func=cmd_evaluate)
