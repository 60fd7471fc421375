"""``motionscale data ...``: look at driving logs (inspect, show), generate them (synth, stats) and
turn them into training shards (prepare)."""

from __future__ import annotations

import argparse
import json
import sys

from motionscale.cli import positive_float


def _add_read_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("paths", nargs="+", metavar="PATH",
                        help="scenario files: WOMD Scenario or tf.Example TFRecords (plain or GZIP; "
                             "globs, folders, sharded names NAME-00000-of-00004 or NAME@4), "
                             "Argoverse 2 scenario parquet files or folders")
    parser.add_argument("--skip-corrupt", action="store_true",
                        help="skip damaged or unparsable records, report how many, and go on")


def _report_skipped(stats) -> None:
    if stats.skipped:
        print(f"motionscale: skipped {stats.skipped} corrupt record(s):", file=sys.stderr)
        for reason in stats.skipped_reasons:
            print(f"  {reason}", file=sys.stderr)


def cmd_inspect(args: argparse.Namespace) -> int:
    """Print what the files hold: scenarios, steps, tracks by type, map features, signals."""
    from motionscale.data.sources import ReadStats, read_scenes
    from motionscale.data.summary import combine_summaries, format_summary, summarize_scene

    stats = ReadStats()
    summaries = [summarize_scene(s) for s in read_scenes(args.paths, skip_corrupt=args.skip_corrupt, stats=stats)]
    total = combine_summaries(summaries)
    total["skipped_records"] = stats.skipped
    if args.json:
        out = summaries if args.per_scenario else total
        print(json.dumps(out, indent=2))
    else:
        print(format_summary(total, summaries if args.per_scenario else None))
    _report_skipped(stats)
    if not summaries and not stats.skipped:
        print(f"motionscale: note: no scenario in {' '.join(args.paths)} (the files hold no records)", file=sys.stderr)
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    """Draw one scenario's bird's-eye view to an image file."""
    from motionscale.data.sources import ReadStats, read_scenes
    from motionscale.errors import DataError
    from motionscale.errors import check_output_file
    from motionscale.viz.scene_plot import save_scene_plot

    check_output_file(args.out, "--out")
    stats = ReadStats()
    chosen = None
    seen = []
    for scene in read_scenes(args.paths, skip_corrupt=args.skip_corrupt, stats=stats):
        if args.scenario is None or scene.scenario_id == args.scenario:
            chosen = scene
            break
        seen.append(scene.scenario_id)
    if chosen is None and args.scenario is None:
        raise DataError("the files hold no scenario (no records)", path=" ".join(args.paths))
    if chosen is None:
        listed = ", ".join(seen[:10]) + (" ..." if len(seen) > 10 else "")
        raise DataError(f"scenario {args.scenario!r} not found; the files hold: {listed or 'no scenarios'}",
                        path=" ".join(args.paths))
    if args.current_index is not None:
        if not 0 <= args.current_index < chosen.num_steps:
            raise DataError(f"--current-index {args.current_index} is outside 0..{chosen.num_steps - 1}",
                            path=chosen.scenario_id)
        import dataclasses
        chosen = dataclasses.replace(chosen, current_index=args.current_index)
    save_scene_plot(chosen, args.out, radius=args.radius)
    print(f"wrote {args.out} (scenario {chosen.scenario_id}, step {chosen.current_index})")
    _report_skipped(stats)
    return 0


def register(subparsers) -> None:
    """Add the ``data`` command group."""
    data = subparsers.add_parser("data", help="read, inspect and draw driving logs",
                                 description="Read, inspect and draw driving logs (WOMD, Argoverse 2, SUMO).")
    group = data.add_subparsers(dest="data_command", required=True, metavar="SUBCOMMAND")

    inspect = group.add_parser("inspect", help="summarise scenario files",
                               description="Print scenarios, steps, tracks by type, valid states, map "
                                           "features by type and traffic-light lanes of the given files.")
    _add_read_options(inspect)
    inspect.add_argument("--json", action="store_true", help="print JSON instead of a table")
    inspect.add_argument("--per-scenario", action="store_true",
                         help="one entry per scenario (with --json: a list with scenario_id, n_tracks, "
                              "n_steps, n_map_features, sdc_track_index, object_type_counts, tracks_to_predict, ...)")
    inspect.set_defaults(func=cmd_inspect)

    show = group.add_parser("show", help="draw a scenario's bird's-eye view",
                            description="Draw the map, agent boxes at the current step and their past "
                                        "(solid) and future (dashed) tracks coloured by type.")
    _add_read_options(show)
    show.add_argument("--scenario", metavar="ID", help="scenario id to draw (default: the first)")
    show.add_argument("--out", required=True, metavar="FILE", help="image file to write (.png, .pdf, .svg)")
    show.add_argument("--radius", type=positive_float, metavar="M", help="half-width of the view in metres, > 0 (default: fit)")
    show.add_argument("--current-index", type=int, metavar="T", help="draw at this step instead of the scene's current step")
    show.set_defaults(func=cmd_show)

    from motionscale.shards.commands import register_data_commands as register_shard_commands
    from motionscale.synth.commands import register_data_commands as register_synth_commands

    register_synth_commands(group)
    register_shard_commands(group)
