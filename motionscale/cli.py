"""The ``motionscale`` command line: one subcommand group per stage of the toolkit.

Each group lives beside the code it drives (``motionscale/<stage>/commands.py``) and exposes
``register(subparsers)``; heavy imports happen inside the command functions so ``--help`` is fast.
Any :class:`~motionscale.errors.MotionscaleError` is printed as one line and exits with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from motionscale import __version__
from motionscale.errors import MotionscaleError

COMMAND_GROUPS = (
    "motionscale.data.commands",
    "motionscale.model.commands",
    "motionscale.train.commands",
    "motionscale.tokens.commands",
    "motionscale.scaling.commands",
    "motionscale.evaluate.commands",
    "motionscale.demo",
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser, with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="motionscale",
        description="Train, evaluate and study the scaling of joint motion-forecasting and "
        "planning models for autonomous driving.",
    )
    parser.add_argument("--version", action="version", version=f"motionscale {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module_name in COMMAND_GROUPS:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``motionscale`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except MotionscaleError as exc:
        print(f"motionscale: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("motionscale: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
