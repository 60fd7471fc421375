"""``motionscale sim run | calibrate``: closed-loop simulation of a planner among log, SUMO or
learned agents, eta with its interval, and alpha calibration (docs/closedloop.md)."""

from __future__ import annotations

import argparse

PLANNERS = ("log", "constant-velocity", "sumo")
HELP = {
    "planner": "the ego policy: a run directory of `motionscale train` (a model; multi-agent models plan with the "
               "AV's slot), or a baseline: log (expert replay), constant-velocity (the start speed along the route), "
               "sumo (SUMO's own driver, reactive expert; only with --agents sumo)",
    "agents": "the other agents: log (playback), sumo (reactive SUMO traffic: --data must be a `data synth` folder; "
              "synthesise it with --segment-seconds 35 or more and --shard-size 4, docs/closedloop.md), "
              "model:RUN (learned sim agents from a multi-agent run, replanning at 2 Hz)",
    "data": "scenario files / folders of any source (a `data synth` folder for --agents sumo)",
    "out": "output folder: settings.json, scenarios.csv (one row per scenario), summary.json",
    "json": "print the summary as JSON ({scenarios, failed, eta, eta_ci, failures, metrics, ...})",
    "rollouts": "ego rollouts R sampled per replan",
    "replan_every": "simulated 0.1 s steps between ego replans (1: every step, as the report)",
    "seconds": "simulated seconds after the history window (shorter where the log ends: WOMD gives 8 s)",
    "alpha": "progress bonus of the plan selection (metres of consensus ADE per metre of progress)",
    "seed": "sampling seed (same seed, same results)",
    "offset": "skip this many scenes first (with --limit: disjoint slices of one folder)",
    "limit": "simulate at most this many scenes",
    "relative": "a progress differs significantly when it is off the logged driver's by more than this share ...",
    "margin": "... plus this many metres",
    "collisions": "which collisions fail a scenario: at-fault (those the ego causes, by nuPlan's collision types: "
                  "not when the ego is stopped or hit on its rear) or any (every contact, as Waymax)",
    "gif": "also draw the first N scenarios: DIR/render/<id>.gif (animation) and <id>.png (key frames)",
    "threads": "torch CPU threads (default 1)",
    "no_progress": "no progress bar",
}


def _add_common(parser: argparse.ArgumentParser) -> None:
    from motionscale.cliargs import non_negative_int
    from motionscale.closedloop.outcomes import COLLISION_RULES

    parser.add_argument("--agents", default="log", help=HELP["agents"])
    parser.add_argument("--data", nargs="+", required=True, metavar="PATH", help=HELP["data"])
    parser.add_argument("--out", required=True, help=HELP["out"])
    parser.add_argument("--rollouts", type=int, default=128, help=HELP["rollouts"] + " (default 128)")
    parser.add_argument("--replan-every", type=int, default=1, help=HELP["replan_every"] + " (default 1)")
    parser.add_argument("--seconds", type=float, default=30.0, help=HELP["seconds"] + " (default 30)")
    parser.add_argument("--seed", type=int, default=0, help=HELP["seed"] + " (default 0)")
    parser.add_argument("--offset", type=non_negative_int, default=0, help=HELP["offset"])
    parser.add_argument("--limit", type=non_negative_int, default=None, help=HELP["limit"])
    parser.add_argument("--relative", type=float, default=0.2, help=HELP["relative"] + " (default 0.2)")
    parser.add_argument("--margin", type=float, default=5.0, help=HELP["margin"] + " (default 5)")
    parser.add_argument("--collisions", choices=COLLISION_RULES, default="at-fault",
                        help=HELP["collisions"] + " (default at-fault)")
    parser.add_argument("--threads", type=int, default=1, help=HELP["threads"])
    parser.add_argument("--no-progress", action="store_true", help=HELP["no_progress"])


def _scenes(args: argparse.Namespace):
    import itertools

    from motionscale.data.sources import read_scenes

    return itertools.islice(read_scenes(args.data), args.offset, None)


def _config(args: argparse.Namespace, alpha: float):
    from motionscale.closedloop.outcomes import FailureRule
    from motionscale.closedloop.simulator import SimConfig

    return SimConfig(seconds=args.seconds, rollouts=args.rollouts, replan_every=args.replan_every, alpha=alpha,
                     seed=args.seed, rule=FailureRule(relative=args.relative, margin=args.margin,
                                                       collisions=args.collisions))


def _agents(args: argparse.Namespace):
    """The agents of ``--agents`` and the padding their examples need."""
    from motionscale.closedloop.simulator import LogAgents
    from motionscale.errors import ConfigError

    if args.agents == "log":
        return LogAgents(), 1
    if args.agents == "sumo":
        from motionscale.closedloop.sumo import SumoAgents, SynthIndex

        if len(args.data) != 1:
            raise ConfigError("--agents sumo takes one `data synth` folder as --data")
        return SumoAgents(SynthIndex(args.data[0])), 1
    if args.agents.startswith("model:"):
        from motionscale.closedloop.learned import ModelAgents
        from motionscale.train.checkpoint import load_run

        run = load_run(args.agents.removeprefix("model:"))
        return ModelAgents(run.model, run.examples, seed=args.seed, name=args.agents), run.examples.future_span + 1
    raise ConfigError(f"--agents must be log, sumo or model:RUN, got {args.agents!r}")


def _planner(name: str, args: argparse.Namespace, alpha: float, timer=None):
    """The planner of ``--planner`` and the padding its examples need."""
    from motionscale.closedloop import simulator

    baselines = {"log": simulator.LogPlanner, "constant-velocity": simulator.ConstantVelocityPlanner,
                 "sumo": simulator.SumoPlanner}
    if name in baselines:
        return baselines[name](), 1
    from motionscale.train.checkpoint import load_run

    run = load_run(name)
    planner = simulator.ModelPlanner(run.model, run.examples, rollouts=args.rollouts, alpha=alpha,
                                     replan_every=args.replan_every, seed=args.seed, name=str(name), timer=timer)
    return planner, run.examples.future_span + 1


def _settings(args: argparse.Namespace, planner: str, alpha: float) -> dict:
    return {"planner": planner, "agents": args.agents, "data": [str(p) for p in args.data], "offset": args.offset,
            "limit": args.limit, "rollouts": args.rollouts, "replan_every": args.replan_every,
            "seconds": args.seconds, "alpha": alpha, "seed": args.seed, "relative": args.relative,
            "margin": args.margin, "collisions": args.collisions}


def _print_summary(summary: dict) -> None:
    low, high = summary["eta_ci"]
    eta = summary["eta"]
    print(f"{summary['scenarios']} scenarios, {summary['failed']} failed: eta = "
          f"{'-' if eta is None else f'{eta:.3f}'} (95% Wilson interval {low:.3f}-{high:.3f})")
    print("  failures: " + ", ".join(f"{k} {v}" for k, v in summary["failures"].items()))
    print("  metrics:  " + ", ".join(f"{k} {v}" for k, v in summary["metrics"].items()))
    print(f"  {summary['note']}")
    if summary["skipped"]:
        print(f"  skipped {len(summary['skipped'])} scene(s): " + "; ".join(
            f"{k}: {v}" for k, v in list(summary["skipped"].items())[:3]))


def cmd_run(args: argparse.Namespace) -> int:
    """``sim run``: simulate every scene, write the folder, print the summary."""
    import json
    from pathlib import Path

    import torch

    from motionscale.closedloop.evaluation import evaluate_closed_loop
    from motionscale.errors import ConfigError, check_output_dir

    torch.set_num_threads(max(args.threads, 1))
    out = check_output_dir(args.out, "--out")
    planner, pad_planner = _planner(args.planner, args, args.alpha)
    if args.planner == "sumo" and args.agents != "sumo":
        raise ConfigError("--planner sumo needs --agents sumo (SUMO drives that ego)")
    agents, pad_agents = _agents(args)
    cfg = _config(args, args.alpha)
    on_scenario = None
    if args.gif:
        from motionscale.closedloop.render import save_animation, save_strip

        drawn = [0]

        def on_scenario(world, outcome):
            if drawn[0] >= args.gif:
                return
            drawn[0] += 1
            folder = Path(out) / "render"
            folder.mkdir(parents=True, exist_ok=True)
            gif = save_animation(world, folder / f"{outcome.scenario_id}.gif")
            save_strip(world, folder / f"{outcome.scenario_id}.png")
            if not args.json:
                print(f"wrote {gif} and its key frames {gif.with_suffix('.png')}")

    summary = evaluate_closed_loop(_scenes(args), planner, agents, cfg, out, _settings(args, args.planner, args.alpha),
                                   pad=max(pad_planner, pad_agents), limit=args.limit,
                                   progress=not args.no_progress, on_scenario=on_scenario,
                                   record_plans=bool(args.gif))
    if args.json:
        print(json.dumps({k: summary[k] for k in ("scenarios", "failed", "eta", "eta_ci", "failures", "metrics",
                                                   "note", "skipped")}, indent=2))
    else:
        _print_summary(summary)
        print(f"wrote {Path(out) / 'scenarios.csv'} and {Path(out) / 'summary.json'}")
    return 0


def _alphas(text: str) -> list[float]:
    try:
        values = sorted({float(part) for part in text.split(",") if part.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one alpha")
    return values


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``sim calibrate``: per planner, the alpha whose more/less-progress ratio is nearest the target."""
    import json
    from pathlib import Path

    import torch

    from motionscale.closedloop.evaluation import CalibrationPoint, choose_alpha, evaluate_closed_loop
    from motionscale.data.sources import read_scenes
    from motionscale.errors import ConfigError, check_output_dir
    from motionscale.io import write_json

    torch.set_num_threads(max(args.threads, 1))
    out = Path(check_output_dir(args.out, "--out"))
    if args.exclude:
        held_out = {scene.scenario_id for scene in read_scenes(args.exclude)}
        import itertools

        calibration = {scene.scenario_id for scene in itertools.islice(read_scenes(args.data), args.offset,
                                                                       None if args.limit is None
                                                                       else args.offset + args.limit)}
        shared = sorted(held_out & calibration)
        if shared:
            raise ConfigError(f"the calibration set shares {len(shared)} scenario(s) with --exclude (first "
                              f"{shared[0]}); calibrate on scenes disjoint from the evaluation set")
    agents, pad_agents = _agents(args)
    result = {"target": args.target, "alphas": args.alphas, "planners": {}}
    for name in args.planner:
        def evaluate_at(alpha: float, name=name) -> CalibrationPoint:
            planner, pad = _planner(name, args, alpha)
            folder = out / Path(name).name / f"alpha_{alpha:g}"
            summary = evaluate_closed_loop(_scenes(args), planner, agents, _config(args, alpha), folder,
                                           _settings(args, name, alpha), pad=max(pad, pad_agents), limit=args.limit,
                                           progress=not args.no_progress)
            point = CalibrationPoint(alpha, summary["failures"]["more_progress"], summary["failures"]["less_progress"],
                                     summary["scenarios"])
            if not args.json:
                print(f"{name} alpha {alpha:g}: more {point.more}, less {point.less}, eta {summary['eta']}")
            return point

        alpha, points = choose_alpha(evaluate_at, args.alphas, args.target)
        result["planners"][name] = {"alpha": alpha, "points": [dict(vars(p)) for p in points]}
        if not args.json:
            print(f"{name}: alpha = {alpha:g}")
    write_json(out / "calibration.json", result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"wrote {out / 'calibration.json'}")
    return 0


def register(subparsers) -> None:
    """Add the ``sim`` command group."""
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
        description="For each --planner, simulate the calibration scenes at every --alphas value and choose the "
                    "alpha whose ratio of more-progress to less-progress failures is nearest --target (in log "
                    "space, counts +0.5), so that all planners are equally assertive. The calibration scenes must "
                    "be disjoint from the evaluation scenes (--exclude checks it). Writes OUT/calibration.json "
                    "and one `sim run` folder per planner and alpha.")
    cal.add_argument("--planner", nargs="+", required=True, help="run directories of the planners to calibrate")
    cal.add_argument("--alphas", type=_alphas, default=[0.0, 0.25, 0.5, 1.0, 2.0],
                     help="comma-separated alphas to try (default 0,0.25,0.5,1,2)")
    cal.add_argument("--target", type=float, default=1.0, help="more/less failure ratio to meet (default 1)")
    cal.add_argument("--exclude", nargs="+", metavar="PATH",
                     help="the evaluation scenes: refuse a calibration set that shares a scenario with them")
    cal.add_argument("--json", action="store_true", help="print calibration.json")
    _add_common(cal)
    cal.set_defaults(func=cmd_calibrate)
