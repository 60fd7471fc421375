"""Atomic file writes (readers never see a half-written file, an interrupted write leaves none),
JSON read/write on top of them, and folder locks."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success fsync and rename it onto ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write supports modes 'wb' and 'w', not {mode!r}")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    # mkstemp creates 0600; give the file the permissions a plain open() would (0666 & ~umask).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str | os.PathLike, value) -> None:
    """Write ``value`` as indented JSON (with a final newline), atomically."""
    import json

    with atomic_write(path, "w") as handle:
        json.dump(value, handle, indent=2)
        handle.write("\n")


def read_json(path: str | os.PathLike, what: str):
    """The JSON value in ``path``, or a :class:`~motionscale.errors.DataError` naming the file
    and what it should have been (``what``, e.g. "the run's config")."""
    import json

    from motionscale.errors import DataError

    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"cannot read {what}: {getattr(exc, 'strerror', None) or exc}", path=path) from None


def differing_keys(saved: dict, wanted: dict) -> list[str]:
    """The keys, sorted, whose values differ between two settings dicts (missing on one side counts)."""
    return sorted(k for k in set(saved) | set(wanted) if saved.get(k) != wanted.get(k))


def keep_settings(path: str | os.PathLike, settings: dict, what: str, remedy: str) -> None:
    """Record ``settings`` in the JSON file ``path`` if it does not exist yet; otherwise refuse,
    with a :class:`~motionscale.errors.ConfigError` naming the keys that differ, settings other
    than the recorded ones (``what``: what the folder holds; ``remedy``: what the user can do)."""
    from motionscale.errors import ConfigError

    path = Path(path)
    if not path.is_file():
        write_json(path, settings)
        return
    differing = differing_keys(read_json(path, f"the settings of {what}"), settings)
    if differing:
        raise ConfigError(f"{path.parent} holds {what} made with other settings ({', '.join(differing)}); {remedy}")


@contextlib.contextmanager
def exclusive_lock(folder: str | os.PathLike, what: str) -> Iterator[None]:
    """Hold an exclusive lock on ``folder`` (a ``.lock`` file in it, flock'd) while the block
    runs, so that two processes cannot write one run, study or data folder at once. A second
    process gets a :class:`~motionscale.errors.LockedError` naming the holder's pid and command.
    The lock goes with the process: a killed holder leaves no stale lock."""
    import fcntl
    import sys

    from motionscale.errors import LockedError

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / ".lock"
    handle = open(path, "a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "another process"
        handle.close()
        raise LockedError(f"{what} {folder} is in use by {holder}; wait for it or use another folder") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"pid {os.getpid()} ({' '.join(sys.argv)[:200]})\n")
    handle.flush()
    try:
        yield
    finally:
        handle.close()  # releases the flock
