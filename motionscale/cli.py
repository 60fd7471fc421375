"""The ``motionscale`` command line: one subcommand group per stage of the toolkit.

This module owns the command tree. Each group lives beside the code it drives
(``motionscale/<stage>/commands.py``) and exposes ``register(subparsers)``; the ``data`` group is
built here from the stages that add to it (``register_data_commands(group)``: inspect, show, synth,
stats, prepare), so no stage's commands import another's. Heavy imports happen inside the command
functions so ``--help`` is fast.
Any :class:`~motionscale.errors.MotionscaleError`, and any :class:`OSError` (a full disk, a
missing permission, an output path that is a file), is printed as one line and exits with status
2. SIGTERM ends a command like Ctrl-C does, through the ``finally`` blocks, so temporary files
and folders are removed (exit status 143); SIGINT interrupts a command also when it was started in
the background with SIGINT ignored.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
import threading

from motionscale import __version__
from motionscale.errors import MotionscaleError, describe_os_error

DATA_COMMANDS = (
    "motionscale.data.commands",
    "motionscale.viz.commands",
    "motionscale.synth.commands",
    "motionscale.shards.commands",
)
"""Modules adding subcommands to ``motionscale data`` (``register_data_commands(group)``), in help order."""

COMMAND_GROUPS = (
    "motionscale.model.commands",
    "motionscale.train.commands",
    "motionscale.tokens.commands",
    "motionscale.scaling.commands",
    "motionscale.evaluate.commands",
    "motionscale.closedloop.commands",
    "motionscale.study.commands",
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
    data = subparsers.add_parser("data", help="read, inspect, draw, simulate and prepare driving logs",
                                 description="Read, inspect and draw driving logs (WOMD, Argoverse 2, SUMO), "
                                             "simulate new ones with SUMO, and prepare training shards.")
    data_group = data.add_subparsers(dest="data_command", required=True, metavar="SUBCOMMAND")
    for module_name in DATA_COMMANDS:
        importlib.import_module(module_name).register_data_commands(data_group)
    for module_name in COMMAND_GROUPS:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``motionscale`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with _sigterm_unwinds():
            return int(args.func(args) or 0)
    except MotionscaleError as exc:
        print(f"motionscale: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader of stdout went away (`| head`): not an error of the command. Point stdout at
        # /dev/null so the interpreter's final flush does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except OSError as exc:
        print(f"motionscale: error: {describe_os_error(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("motionscale: interrupted", file=sys.stderr)
        return 130


class _Terminated(BaseException):
    """Raised by the SIGTERM handler; a BaseException so ``except Exception`` does not swallow it."""


@contextlib.contextmanager
def _sigterm_unwinds():
    # Python's default SIGTERM ends the process at once, skipping the cleanup of temporary
    # folders and files; raising instead runs it. A command may install its own handler.
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise _Terminated

    # A non-interactive shell starts a background command (`cmd &`) with SIGINT ignored, and
    # Python keeps it so: `kill -INT` would then be lost on a long study or synth.
    ignored_interrupt = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    if ignored_interrupt:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    except _Terminated:
        print("motionscale: terminated", file=sys.stderr)
        raise SystemExit(128 + signal.SIGTERM) from None
    finally:
        if previous is not None:  # None: a handler installed outside Python, which cannot be restored
            signal.signal(signal.SIGTERM, previous)
        if ignored_interrupt:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


if __name__ == "__main__":
    sys.exit(main())
