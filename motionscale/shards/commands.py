"""``motionscale data prepare``: scenario files -> a prepared shard directory of training examples."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from motionscale.io import dumps


def cmd_prepare(args: argparse.Namespace) -> int:
    """Build the examples of every scene in the sources into shards, then print the counts."""
    from motionscale.settings import overrides
    from motionscale.shards.prepare import PrepareSettings, prepare

    result = prepare(PrepareSettings(**overrides(PrepareSettings, vars(args))), args.out,
                     progress=not args.no_progress)
    print(dumps(dataclasses.asdict(result)) if args.json else result.describe())
    if result.skipped.get("corrupt_record"):
        print(f"motionscale: skipped {result.skipped['corrupt_record']} corrupt record(s); "
              f"details in {args.out}/manifest.json", file=sys.stderr)
    return 0


def register_data_commands(data_subparsers) -> None:
    """Add ``prepare`` to the ``motionscale data`` group (``data_subparsers``: its add_subparsers object)."""
    from motionscale.cliargs import add_settings_arguments
    from motionscale.settings import help_of
    from motionscale.shards.prepare import SECTIONS, PrepareSettings

    fields = {f.name: f for f in dataclasses.fields(PrepareSettings)}
    prepare = data_subparsers.add_parser(
        "prepare", help="build training examples into memory-mapped shards",
        description="Build training examples (scene context + target motion tokens) from scenario files of "
                    "any source into a sharded, memory-mappable directory with an index and a manifest. "
                    "Re-running with the same arguments completes an interrupted run.")
    prepare.add_argument("sources", nargs="+", metavar="SRC", help=help_of(fields["sources"]))
    prepare.add_argument("--preset", required=True, metavar="NAME", help=help_of(fields["preset"]))
    prepare.add_argument("--out", required=True, metavar="DIR", help="output directory (created; resumed if present)")
    prepare.add_argument("--json", action="store_true", help="print the summary as JSON")
    prepare.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_settings_arguments(prepare, PrepareSettings, sections=SECTIONS, skip=("sources", "preset"))
    prepare.set_defaults(func=cmd_prepare)
