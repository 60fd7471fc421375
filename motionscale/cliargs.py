"""Argument types and shared arguments of the command modules.

A leaf: it imports nothing of motionscale, so every stage's ``commands.py`` can use it without
importing the command tree (``cli.py``) or another stage.
"""

from __future__ import annotations

import argparse
import math
import sys


def positive_float(text: str) -> float:
    """argparse ``type``: a finite number > 0 (argparse reports anything else as a usage error)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def non_negative_int(text: str) -> int:
    """argparse ``type``: an integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def add_read_options(parser: argparse.ArgumentParser) -> None:
    """The scenario-file arguments of every command that reads logs: ``PATH...`` and ``--skip-corrupt``."""
    parser.add_argument("paths", nargs="+", metavar="PATH",
                        help="scenario files: WOMD Scenario or tf.Example TFRecords (plain or GZIP; "
                             "globs, folders, sharded names NAME-00000-of-00004 or NAME@4), "
                             "Argoverse 2 scenario parquet files or folders")
    parser.add_argument("--skip-corrupt", action="store_true",
                        help="skip damaged or unparsable records, report how many, and go on")


def report_skipped(stats) -> None:
    """Tell stderr which corrupt records a read skipped (``stats``: a ``data.sources.ReadStats``)."""
    if stats.skipped:
        print(f"motionscale: skipped {stats.skipped} corrupt record(s):", file=sys.stderr)
        for reason in stats.skipped_reasons:
            print(f"  {reason}", file=sys.stderr)
