"""``motionscale data inspect``: what scenario files hold. The other ``data`` subcommands live beside
the stages they drive (``synth``, ``viz``, ``shards``); ``cli.py`` assembles the group."""

from __future__ import annotations

import argparse
import sys

from motionscale.cliargs import add_read_options, report_skipped
from motionscale.io import dumps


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
        print(dumps(out))
    else:
        print(format_summary(total, summaries if args.per_scenario else None))
    report_skipped(stats)
    if not summaries and not stats.skipped:
        print(f"motionscale: note: no scenario in {' '.join(args.paths)} (the files hold no records)", file=sys.stderr)
    return 0


def register_data_commands(data_subparsers) -> None:
    """Add ``inspect`` to the ``motionscale data`` group (``data_subparsers``: its add_subparsers object)."""
    inspect = data_subparsers.add_parser("inspect", help="summarise scenario files",
                                         description="Print scenarios, steps, tracks by type, valid states, map "
                                                     "features by type and traffic-light lanes of the given files.")
    add_read_options(inspect)
    inspect.add_argument("--json", action="store_true", help="print JSON instead of a table")
    inspect.add_argument("--per-scenario", action="store_true",
                         help="one entry per scenario (with --json: a list with scenario_id, n_tracks, "
                              "n_steps, n_map_features, sdc_track_index, object_type_counts, tracks_to_predict, ...)")
    inspect.set_defaults(func=cmd_inspect)
