"""Typed exceptions, and the checks of output paths that raise them. The CLI prints any
:class:`MotionscaleError` as one line and exits with 2."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


class MotionscaleError(Exception):
    """Base class of every error the toolkit raises on purpose (bad input, bad config)."""


class DataError(MotionscaleError):
    """Bad input data, located as precisely as known: file, record index, byte offset, field."""

    def __init__(
        self,
        message: str,
        *,
        path: str | os.PathLike | None = None,
        record: int | None = None,
        offset: int | None = None,
        field: str | None = None,
    ) -> None:
        self.message = message
        self.path = None if path is None else os.fspath(path)
        self.record = record
        self.offset = offset
        self.field = field
        super().__init__(self._format())

    def _format(self) -> str:
        where = []
        if self.path is not None:
            where.append(self.path)
        if self.record is not None:
            where.append(f"record {self.record}")
        if self.offset is not None:
            where.append(f"byte offset {self.offset}")
        if self.field is not None:
            where.append(f"field '{self.field}'")
        return ": ".join([", ".join(where), self.message]) if where else self.message


class CorruptRecordError(DataError):
    """A container record is damaged: CRC mismatch, truncation, or a frame that is not TFRecord."""


class ParseError(DataError):
    """A record was framed correctly but its payload does not decode as the expected message."""


class SchemaError(DataError):
    """Data decodes but lacks a required field or column, or a field has the wrong shape/range."""


class ConfigError(MotionscaleError):
    """An unknown or out-of-range configuration setting; the message names the field."""


class LockedError(MotionscaleError):
    """A folder another live process is writing (its lock is held); names the holder."""


class OutputError(MotionscaleError):
    """An output path that cannot be written: a file where a folder is needed or the reverse, a
    path below a file, or a folder without write permission. Names the option and the path."""

    def __init__(self, message: str, *, path: str | os.PathLike, option: str | None = None) -> None:
        self.message = message
        self.path = os.fspath(path)
        self.option = option
        super().__init__(f"{option} {self.path}: {message}" if option else f"{self.path}: {message}")


def _check_writable_folder(folder: Path, target: Path, option: str | None) -> None:
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write in {folder} (no permission)", path=target, option=option)


def _check_creatable(target: Path, option: str | None) -> None:
    """``target`` does not exist: its first existing ancestor must be a folder we may write in."""
    probe = target.absolute().parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"{probe} is a file, not a folder", path=target, option=option)
    _check_writable_folder(probe, target, option)


def check_output_file(path: str | os.PathLike, option: str | None = None) -> Path:
    """Refuse (:class:`OutputError`) an output file path that cannot be written, before any work
    is done: an existing folder, a path below a file, an unwritable file or folder. Creates
    nothing; returns the path."""
    target = Path(path)
    if target.is_dir():
        raise OutputError("is a folder; give a file name", path=target, option=option)
    if target.exists():
        if not os.access(target, os.W_OK) or not os.access(target.absolute().parent, os.W_OK | os.X_OK):
            raise OutputError("cannot be replaced (no permission)", path=target, option=option)
    else:
        _check_creatable(target, option)
    return target


def check_output_dir(path: str | os.PathLike, option: str | None = None) -> Path:
    """Refuse (:class:`OutputError`) an output folder path that cannot be written, before any
    work is done: an existing file, a path below a file, an unwritable folder. Creates nothing;
    returns the path."""
    target = Path(path)
    if target.exists():
        if not target.is_dir():
            raise OutputError("is a file, not a folder", path=target, option=option)
        _check_writable_folder(target, target, option)
    else:
        _check_creatable(target, option)
    return target


@contextlib.contextmanager
def naming_file(path: str | os.PathLike) -> Iterator[None]:
    """Give an :class:`OSError` raised inside without a file name (numpy's short write on a full
    disk: "1 requested and 0 written") the name of ``path``, the file being written."""
    try:
        yield
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise OSError(exc.errno, exc.strerror or str(exc) or type(exc).__name__, os.fspath(path)) from exc


def describe_os_error(exc: OSError) -> str:
    """One line for an :class:`OSError` (full disk, permissions, a path that is a file ...),
    naming the file(s) when the error knows them."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    in_the_way = isinstance(exc, NotADirectoryError) or (
        isinstance(exc, FileExistsError) and exc.filename is not None and os.path.isfile(exc.filename))
    if in_the_way:
        reason += " (a file is where a folder is needed)"
    names = [os.fspath(n) for n in (exc.filename, exc.filename2) if n is not None]
    return f"{' -> '.join(map(str, names))}: {reason}" if names else reason
