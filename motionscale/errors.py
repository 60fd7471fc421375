"""Typed exceptions. The CLI prints any :class:`MotionscaleError` as one line and exits with 2."""

from __future__ import annotations

import os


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
