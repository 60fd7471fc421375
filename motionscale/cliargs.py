"""Argument types and shared arguments of the command modules.

A leaf: it imports nothing of motionscale but the leaf :mod:`motionscale.settings`, so every
stage's ``commands.py`` can use it without importing the command tree (``cli.py``) or another stage.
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


def _element_type(annotation: str):
    """The argparse ``type`` of a settings field's annotation (``"int"``, ``"float | None"``, ...)."""
    name = annotation.replace(" | None", "").strip()
    return {"int": int, "float": float, "str": str}[name]


def comma_list(kind):
    """argparse ``type``: a comma-separated list of ``kind`` values as a tuple (``8,16,32``)."""
    def parse(text: str) -> tuple:
        try:
            return tuple(kind(part) for part in text.split(",") if part.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}") from None
    parse.__name__ = f"list of {kind.__name__}"
    return parse


def add_settings_arguments(parser: argparse.ArgumentParser, cls: type, *, sections: dict[str, str] | None = None,
                           skip: tuple[str, ...] = ()) -> None:
    """One flag per field of the settings dataclass ``cls`` (``--field-name``), its help and
    choices from the field's metadata (:func:`motionscale.settings.setting`), its default shown but
    left None in the namespace, so :func:`motionscale.settings.overrides` sees only what was given.
    Fields of a section in ``sections`` go into an argument group titled by it; ``bool`` fields
    are switches that turn the setting on; ``tuple[...]`` fields take comma-separated values."""
    import dataclasses

    from motionscale.settings import help_of

    groups = {name: parser.add_argument_group(f"{name} settings", about) for name, about in (sections or {}).items()}
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.metadata.get("flag", True):
            continue
        target = groups.get(f.metadata.get("section", ""), parser)
        flag = "--" + f.name.replace("_", "-")
        text = help_of(f)
        if f.type == "bool":
            target.add_argument(flag, dest=f.name, action="store_const", const=True, default=None, help=text)
            continue
        if f.type.startswith("tuple["):
            kind = comma_list(_element_type(f.type.removeprefix("tuple[").split(",")[0]))
            shown = ",".join(str(v) for v in f.default)
        else:
            kind = _element_type(f.type)
            shown = f.default
        if shown not in ("", None, ()):
            text += f" (default {shown})"
        target.add_argument(flag, dest=f.name, type=kind, default=None, choices=f.metadata.get("choices"), help=text)
