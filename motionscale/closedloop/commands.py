"""``motionscale sim run | calibrate``: closed-loop simulation of a planner among log, SUMO or
learned agents, eta with its interval, and alpha calibration (docs/closedloop.md)."""

from __future__ import annotations

import argparse

HELP = {
    "planner": "the ego policy: a run directory of `motionscale train` (a model; multi-agent models plan with the "
               "AV's slot), or a baseline: log (expert replay), constant-velocity (the start speed along the route), "
               "sumo (SUMO's own driver, reactive expert; only with --agents sumo), log-tokens[:RUN] (the oracle: "
               "the logged future tokenized with RUN's tokenizer, default the womd planner examples, executed "
               "through the learned planner's path)",
    "data": "scenario files / folders of any source (a `data synth` folder for --agents sumo)",
    "out": "output folder: settings.json, scenarios.csv (one row per scenario), summary.json",
    "json": "print the summary as JSON ({scenarios, failed, eta, eta_ci, failures, metrics, by_kind, open_loop, "
            "...})",
    "alpha": "progress bonus of the plan selection (metres of consensus ADE per metre of progress)",
    "offset": "skip this many scenes first (with --limit: disjoint slices of one folder)",
    "limit": "simulate at most this many scenes",
    "gif": "also draw the first N scenarios: DIR/render/<id>.gif (animation) and <id>.png (key frames)",
    "no_progress": "no progress bar",
}


def _add_common(parser: argparse.ArgumentParser) -> None:
    from motionscale.cliargs import add_settings_arguments, non_negative_int
    from motionscale.closedloop.settings import SECTIONS, SimSettings

    parser.add_argument("--data", nargs="+", required=True, metavar="PATH", help=HELP["data"])
    parser.add_argument("--out", required=True, help=HELP["out"])
    parser.add_argument("--offset", type=non_negative_int, default=0, help=HELP["offset"])
    parser.add_argument("--limit", type=non_negative_int, default=None, help=HELP["limit"])
    parser.add_argument("--no-progress", action="store_true", help=HELP["no_progress"])
    add_settings_arguments(parser, SimSettings, sections=SECTIONS)


def _settings(args: argparse.Namespace):
    from motionscale.closedloop.settings import SimSettings
    from motionscale.settings import overrides

    return SimSettings(**overrides(SimSettings, vars(args)))


def _print_summary(summary: dict) -> None:
    low, high = summary["eta_ci"]
    eta = summary["eta"]
    print(f"{summary['scenarios']} scenarios, {summary['failed']} failed: eta = "
          f"{'-' if eta is None else f'{eta:.3f}'} (95% Wilson interval {low:.3f}-{high:.3f})")
    print("  failures: " + ", ".join(f"{k} {v}" for k, v in summary["failures"].items()))
    print("  metrics:  " + ", ".join(f"{k} {v}" for k, v in summary["metrics"].items()))
    print(f"  {'kind':<15} {'scenarios':>9} {'failed':>6} {'eta':>5} {'collision':>9} {'more':>4} {'less':>4}")
    for kind, row in summary["by_kind"].items():
        if row["scenarios"]:
            print(f"  {kind:<15} {row['scenarios']:>9} {row['failed']:>6} {row['eta']:>5.2f} {row['collision']:>9} "
                  f"{row['more_progress']:>4} {row['less_progress']:>4}")
    print("  open loop (start step, 8 s): " + ", ".join(f"{k} {v}" for k, v in summary["open_loop"].items()))
    print(f"  {summary['note']}")
    if summary["skipped"]:
        print(f"  skipped {len(summary['skipped'])} scene(s): " + "; ".join(
            f"{k}: {v}" for k, v in list(summary["skipped"].items())[:3]))


def cmd_run(args: argparse.Namespace) -> int:
    """``sim run``: simulate every scene, write the folder, print the summary."""
    from pathlib import Path

    from motionscale.closedloop.evaluation import simulate
    from motionscale.io import dumps
    from motionscale.train.checkpoint import load_trained_model

    result = simulate(args.planner, args.data, args.out, _settings(args), load_model=load_trained_model,
                      alpha=args.alpha, offset=args.offset, limit=args.limit, gif=args.gif,
                      progress=not args.no_progress)
    summary = result.summary
    if args.json:
        print(dumps({k: summary[k] for k in ("scenarios", "failed", "eta", "eta_ci", "failures", "metrics", "by_kind",
                                             "open_loop", "note", "skipped")}))
    else:
        for gif in result.pictures:
            print(f"wrote {gif} and its key frames {gif.with_suffix('.png')}")
        _print_summary(summary)
        print(f"wrote {Path(args.out) / 'scenarios.csv'} and {Path(args.out) / 'summary.json'}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``sim calibrate``: per planner, the alpha whose more/less-progress ratio is nearest the target."""
    from pathlib import Path

    from motionscale.closedloop.calibration import CALIBRATION_NAME, AlphaSearch, calibrate_alpha
    from motionscale.io import dumps
    from motionscale.settings import overrides
    from motionscale.train.checkpoint import load_trained_model

    result = calibrate_alpha(args.planner, args.data, args.out, _settings(args), load_model=load_trained_model,
                             search=AlphaSearch(**overrides(AlphaSearch, vars(args))), offset=args.offset,
                             limit=args.limit, exclude=args.exclude or (), progress=not args.no_progress)
    if args.json:
        print(dumps(result.to_dict()))
        return 0
    for name, calibration in result.planners.items():
        for point, summary in zip(calibration.points, calibration.summaries):
            print(f"{name} alpha {point.alpha:g}: more {point.more}, less {point.less}, ratio {point.ratio:.3g}, "
                  f"eta {summary['eta']}")
        chosen = calibration.chosen
        print(f"{name}: alpha = {chosen.alpha:g} (more {chosen.more}, less {chosen.less}, ratio {chosen.ratio:.3g}; "
              f"target {result.search.target:g})")
    print(f"wrote {Path(args.out) / CALIBRATION_NAME}")
    return 0


def register(subparsers) -> None:
    """Add the ``sim`` command group."""
    from motionscale.cliargs import add_settings_arguments
    from motionscale.closedloop import calibration

    sim = subparsers.add_parser("sim", help="closed-loop simulation of a planner, eta, alpha calibration",
                                description="Closed-loop planning evaluation (the report §5.2): 10 Hz simulation of "
                                            "an ego policy among log, SUMO or learned agents.")
    group = sim.add_subparsers(dest="sim_command", required=True, metavar="SUBCOMMAND")
    run = group.add_parser(
        "run", help="simulate a planner on scenes; eta with its interval and a per-scenario table",
        description="Simulate each scene for --seconds at 10 Hz after its history window: the planner acts every "
                    "0.1 s (a model samples --rollouts plans every --replan-every steps and executes the consensus "
                    "plan with a progress bonus --alpha), the other agents follow --agents. A scenario fails when "
                    "the ego collides or progresses significantly more or less than the logged driver; eta is the "
                    "share of failed scenarios. Re-running into the same --out resumes.")
    run.add_argument("--planner", required=True, help=HELP["planner"])
    run.add_argument("--alpha", type=float, default=0.0, help=HELP["alpha"] + " (default 0)")
    run.add_argument("--json", action="store_true", help=HELP["json"])
    run.add_argument("--gif", type=int, default=0, metavar="N", help=HELP["gif"])
    _add_common(run)
    run.set_defaults(func=cmd_run)
    cal = group.add_parser(
        "calibrate", help="choose alpha per planner so the more/less-progress failure ratio meets a target",
        description="For each --planner, find the alpha whose ratio of more-progress to less-progress failures "
                    "on the calibration scenes is nearest --target (in log space, counts +0.5), so that all "
                    "planners are equally assertive: by bisection on [0, --alpha-max] in --alpha-evaluations "
                    "simulations of the scenes (the ratio grows with alpha), or at every --alphas value when "
                    "given. The calibration scenes must be disjoint from the evaluation scenes (--exclude checks "
                    "it). Writes OUT/calibration.json (per planner the alpha, the more / less counts and ratio "
                    "reached there, every point) and one `sim run` folder per planner and alpha (resumable).")
    cal.add_argument("--planner", nargs="+", required=True, help="run directories of the planners to calibrate")
    add_settings_arguments(cal, calibration.AlphaSearch, sections=calibration.SECTIONS)
    cal.add_argument("--exclude", nargs="+", metavar="PATH",
                     help="the evaluation scenes: refuse a calibration set that shares a scenario with them")
    cal.add_argument("--json", action="store_true", help="print calibration.json")
    _add_common(cal)
    cal.set_defaults(func=cmd_calibrate)
