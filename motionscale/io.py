"""Atomic file writes (readers never see a half-written file, an interrupted write leaves none),
JSON read/write on top of them (strict JSON: a non-finite number is written as ``null``), the one
rule by which a name that comes from data becomes a path component (:func:`safe_name`,
:func:`plain_name`), and folder locks."""

from __future__ import annotations

import contextlib
import os
import re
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


def json_safe(value):
    """A copy of ``value`` that strict JSON holds: NaN and infinities become None (``null``),
    numpy scalars and arrays Python numbers and lists, tuples lists; anything else is kept (and
    refused by the JSON encoder if it cannot be written)."""
    import math

    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):  # numpy scalar or array
        return json_safe(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dumps(value, *, indent: int | None = 2) -> str:
    """``value`` as strict JSON text (:func:`json_safe`, then ``allow_nan=False``, so no output
    ever holds the literal ``NaN`` that most JSON parsers refuse)."""
    import json

    return json.dumps(json_safe(value), indent=indent, allow_nan=False)


def write_json(path: str | os.PathLike, value) -> None:
    """Write ``value`` as indented strict JSON (:func:`dumps`, with a final newline), atomically."""
    text = dumps(value) + "\n"
    with atomic_write(path, "w") as handle:
        handle.write(text)


def read_json(path: str | os.PathLike, what: str):
    """The JSON value in ``path``, or a :class:`~motionscale.errors.DataError` naming the file
    and what it should have been (``what``, e.g. "the run's config")."""
    import json

    from motionscale.errors import DataError

    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"cannot read {what}: {getattr(exc, 'strerror', None) or exc}", path=path) from None


PLAIN_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,99}")
"""A name from data that is used as it is as one path component: letters, digits, ``.``, ``_``
and ``-``, at most 100 of them, not starting with ``.`` (so no separator, no ``..``, no absolute
path, no NUL, never empty, never a hidden or lock file)."""


def safe_name(text: str) -> str:
    """``text``, a name from data (a scenario id, a label), as one file name that stays in the
    folder it is joined to: ``text`` itself when plain (:data:`PLAIN_NAME`), else its readable
    characters (each run of others as ``_``, no leading ``.``, at most 64) followed by ``-`` and
    8 hex digits of its SHA-256, so that distinct names stay distinct. For names a picture or a
    report is filed under; an id that must be used as written goes through :func:`plain_name`."""
    import hashlib

    if PLAIN_NAME.fullmatch(text):
        return text
    readable = re.sub(r"[^A-Za-z0-9._-]+", "_", text).lstrip(".")[:64]
    digest = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    return f"{readable}-{digest}" if readable else digest


def plain_name(text, what: str, *, path: str | os.PathLike | None = None) -> str:
    """``text`` when it is a plain name (:data:`PLAIN_NAME`: safe as one path component as it
    is), else a :class:`~motionscale.errors.DataError` naming it, ``what`` it is (e.g. "run id")
    and the file it came from (``path``). For ids that name a folder's own entries (run ids in a
    plan, files in a manifest), which a tampered file must not point elsewhere."""
    from motionscale.errors import DataError

    if isinstance(text, str) and PLAIN_NAME.fullmatch(text):
        return text
    raise DataError(f"{what} {text!r} is not a plain name (1-100 letters, digits, '.', '_' or '-', not starting "
                    "with '.')", path=path)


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


_HELD_LOCKS: set[int] = set()
"""File descriptors of the locks this process holds (:func:`exclusive_lock`)."""


def _release_inherited_locks() -> None:
    """In a child made by fork, drop the parent's lock descriptors: a flock belongs to the open
    file, which fork shares, so a child (a DataLoader worker, a pool process) would otherwise keep
    the lock after its parent is killed. Each descriptor is pointed at /dev/null, not closed, so
    that the inherited file object closing it later cannot close a reused number."""
    if not _HELD_LOCKS:
        return
    null = os.open(os.devnull, os.O_RDONLY)
    for fd in _HELD_LOCKS:
        os.dup2(null, fd, inheritable=False)
    os.close(null)
    _HELD_LOCKS.clear()


os.register_at_fork(after_in_child=_release_inherited_locks)


@contextlib.contextmanager
def exclusive_lock(folder: str | os.PathLike, what: str) -> Iterator[None]:
    """Hold an exclusive lock on ``folder`` (a ``.lock`` file in it, flock'd) while the block
    runs, so that two processes cannot write one run, study or data folder at once. A second
    process gets a :class:`~motionscale.errors.LockedError` naming the holder's pid and command.
    The lock goes with the process: a killed holder leaves no stale lock, and processes it started
    do not hold it (the descriptor is close-on-exec, and forked children drop it at once:
    :func:`_release_inherited_locks`)."""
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
    fd = handle.fileno()
    _HELD_LOCKS.add(fd)
    try:
        yield
    finally:
        _HELD_LOCKS.discard(fd)
        handle.close()  # releases the flock
