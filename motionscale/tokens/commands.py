"""``motionscale tokens ...``: inspect the motion tokenizer on real scenes."""

from __future__ import annotations

import argparse

from motionscale.io import dumps


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``tokens`` command group (``tokens check``)."""
    group = subparsers.add_parser("tokens", help="motion tokens (Verlet-wrapped deltas)",
                                  description="Inspect the MotionLM Verlet delta tokenizer.")
    commands = group.add_subparsers(dest="tokens_command", required=True, metavar="SUBCOMMAND")
    check = commands.add_parser(
        "check",
        help="reconstruction error and clipping of the tokens on scene files",
        description="Encode every agent valid at each scene's current step (with a valid future) "
        "into motion tokens, decode them and report the distance to the ground truth (mean, p99, "
        "max metres at 3/5/8 s and at each agent's last valid step) and the share of valid steps "
        "where one token could not reach the nearest grid index.",
    )
    check.add_argument("paths", nargs="+", metavar="PATH", help="scene files or folders (any format read_scenes reads)")
    check.add_argument("--preset", default="womd", help="examples preset giving the number of future tokens (womd, paper)")
    check.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    check.add_argument("--skip-corrupt", action="store_true", help="skip damaged records instead of failing")
    check.set_defaults(func=run_check)


def run_check(args: argparse.Namespace) -> int:
    """Run ``tokens check``: print the reconstruction report."""
    from motionscale.cliargs import report_skipped
    from motionscale.data.sources import ReadStats, read_scenes
    from motionscale.examples.config import preset
    from motionscale.tokens.check import check_scenes

    config = preset(args.preset)
    stats = ReadStats()
    scenes = read_scenes(args.paths, skip_corrupt=args.skip_corrupt, stats=stats)
    report = check_scenes(scenes, config.tokens, config.future_steps, config.scene_steps_per_second)
    report_skipped(stats)
    if args.json:
        print(dumps(report, indent=None))
        return 0
    print(f"{report['agents']} agents in {report['scenes']} scenes, {config.future_steps} tokens "
          f"at {config.tokens.steps_per_second:g} Hz (preset {config.name})")
    print(f"{'horizon':>8} {'n':>7} {'mean m':>9} {'p99 m':>9} {'max m':>9}")
    for name, stats in report["horizons"].items():
        cells = ["-" if stats[k] is None else f"{stats[k]:.4f}" for k in ("mean", "p99", "max")]
        print(f"{name:>8} {stats['n']:>7} {cells[0]:>9} {cells[1]:>9} {cells[2]:>9}")
    print(f"clipped steps: {100 * report['clipped_fraction']:.3f}%")
    if report["skipped_scenes"] or report["non_finite_agents"]:
        print(f"not measured: {report['skipped_scenes']} scenes without a usable window, "
              f"{report['non_finite_agents']} agents with non-finite states")
    return 0
