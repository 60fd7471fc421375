"""Finding the SUMO installation: binaries, tools and the in-process ``libsumo`` module.

SUMO comes from the PyPI wheels ``eclipse-sumo`` (binaries, tools, data; ``sumo.SUMO_HOME``)
and ``libsumo`` (the simulation as a Python extension). Nothing here needs ``SUMO_HOME`` to be
set by the user; a missing piece raises :class:`SumoUnavailableError` with a one-line hint.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
from pathlib import Path
from types import ModuleType

from motionscale.errors import MotionscaleError

INSTALL_HINT = "pip install eclipse-sumo==1.28.0 libsumo==1.28.0 (or pip install -e . in the motionscale checkout)"


class SumoUnavailableError(MotionscaleError):
    """SUMO (the ``eclipse-sumo`` / ``libsumo`` wheels) is not installed or is incomplete."""


@functools.cache
def sumo_home() -> Path:
    """The SUMO installation folder (``bin/``, ``tools/``, ``data/``) of the ``eclipse-sumo`` wheel.

    Falls back to the ``SUMO_HOME`` environment variable for a system installation.
    """
    try:
        import sumo
        home = getattr(sumo, "SUMO_HOME", None)
    except ImportError:
        home = None
    home = home or os.environ.get("SUMO_HOME")
    if not home or not Path(home, "bin").is_dir():
        raise SumoUnavailableError(f"SUMO is not installed: {INSTALL_HINT}")
    return Path(home)


def sumo_binary(name: str) -> Path:
    """Path of a SUMO executable (``netgenerate``, ``sumo``, ...)."""
    path = sumo_home() / "bin" / name
    if not path.is_file():
        raise SumoUnavailableError(f"SUMO executable {name!r} not found under {path.parent}: {INSTALL_HINT}")
    return path


def sumo_tool(relative: str) -> Path:
    """Path of a script under SUMO's ``tools/`` folder (e.g. ``randomTrips.py``)."""
    path = sumo_home() / "tools" / relative
    if not path.is_file():
        raise SumoUnavailableError(f"SUMO tool {relative!r} not found under {path.parent}: {INSTALL_HINT}")
    return path


@functools.cache
def load_libsumo() -> ModuleType:
    """Import ``libsumo`` (SUMO as an in-process library).

    Its import prints a warning about the installed pyarrow build to stdout; that note concerns
    SUMO's parquet output, which this package does not use, so it is swallowed.
    """
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import libsumo
    except ImportError as exc:
        raise SumoUnavailableError(f"libsumo cannot be imported ({exc}): {INSTALL_HINT}") from None
    return libsumo


@functools.cache
def sumo_version() -> str:
    """The SUMO version string, e.g. ``"1.28.0"``."""
    _, text = load_libsumo().getVersion()
    return text.removeprefix("SUMO ").strip()
