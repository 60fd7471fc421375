"""TFRecord container files without TensorFlow: framing, checksums, GZIP, shards and globs.

A TFRecord file is a sequence of frames ``uint64 length | uint32 masked_crc32c(length) | data |
uint32 masked_crc32c(data)`` (little endian), where ``masked(c) = ((c >> 15) | (c << 17)) +
0xa282ead8`` (mod 2**32). Both checksums are verified on read; a bad checksum or a truncated
frame raises :class:`~motionscale.errors.CorruptRecordError` naming the file, record index and
byte offset (offsets count bytes of the uncompressed stream). A length field is checked against
the bytes the file still holds before anything is allocated for it (a GZIP stream, whose size is
unknown, is read in bounded pieces up to its end), so a damaged length is a truncated record, never
an allocation of what it claims.

Paths may be plain files, directories (every ``*.tfrecord*`` file inside), globs
(``train/*.tfrecord-*``), a sharded base name whose shards ``NAME-00000-of-00004`` ... exist (all
of them must), or ``NAME@4`` for the same four shards.
"""

from __future__ import annotations

import glob
import gzip
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Iterable, Iterator

import google_crc32c

from motionscale.errors import CorruptRecordError, DataError
from motionscale.io import atomic_write

_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
_GZIP_MAGIC = b"\x1f\x8b"
_SHARD_RE = re.compile(r"^(?P<base>.+)-(?P<index>\d{5})-of-(?P<count>\d{5})$")
_AT_RE = re.compile(r"^(?P<base>.+)@(?P<count>\d+)$")
_GLOB_CHARS = re.compile(r"[*?\[]")


def masked_crc32c(data: bytes) -> int:
    """The TFRecord checksum: CRC-32C of ``data``, rotated right by 15 bits plus a constant."""
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


@dataclass(frozen=True)
class Record:
    """One record's payload and where it came from (``offset`` = byte offset of its frame)."""

    path: str
    index: int
    offset: int
    data: bytes


@dataclass
class ReadStats:
    """Counts gathered while reading; ``skipped_reasons`` holds one line per skipped record."""

    records: int = 0
    skipped: int = 0
    skipped_reasons: list[str] = field(default_factory=list)

    def skip(self, error: DataError) -> None:
        """Count one skipped record with the error that caused it."""
        self.skipped += 1
        self.skipped_reasons.append(str(error))


def shard_path(base: str | os.PathLike, index: int, count: int) -> Path:
    """The path of shard ``index`` of ``count``: ``BASE-00003-of-00016``."""
    if not 0 <= index < count:
        raise ValueError(f"shard index {index} is outside 0..{count - 1}")
    return Path(f"{os.fspath(base)}-{index:05d}-of-{count:05d}")


def _complete_shards(base: str, count: int, origin: str) -> list[Path]:
    if count < 1:  # NAME@0 would name no file and read nothing without a word
        raise DataError("a sharded name needs at least one shard (NAME@N with N >= 1)", path=origin)
    shards = [shard_path(base, i, count) for i in range(count)]
    missing = [str(p) for p in shards if not p.is_file()]
    if missing:
        raise DataError(f"sharded dataset is incomplete: {len(missing)} of {count} shards missing, "
                        f"first {missing[0]}", path=origin)
    return shards


def expand_paths(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """Resolve files, directories, globs and sharded names to a sorted, de-duplicated file list.

    Raises :class:`DataError` naming the path when nothing matches or a sharded set is incomplete.
    """
    out: list[Path] = []
    for raw in paths:
        text = os.fspath(raw)
        path = Path(text)
        if path.is_file():
            out.append(path)
        elif path.is_dir():
            # A hidden ".NAME.XXXX.tmp" is an atomic write in progress or left by a kill, never data.
            found = sorted(p for p in path.iterdir()
                           if p.is_file() and ".tfrecord" in p.name and not p.name.startswith("."))
            if not found:
                raise DataError("directory holds no *.tfrecord* files", path=text)
            out.extend(found)
        elif (at := _AT_RE.match(text)) is not None:
            out.extend(_complete_shards(at["base"], int(at["count"]), text))
        elif _GLOB_CHARS.search(text):
            found = sorted(Path(p) for p in glob.glob(text) if os.path.isfile(p))
            if not found:
                raise DataError("no files match this pattern", path=text)
            out.extend(found)
        else:
            shards = sorted(glob.glob(glob.escape(text) + "-[0-9][0-9][0-9][0-9][0-9]-of-[0-9][0-9][0-9][0-9][0-9]"))
            if not shards:
                raise DataError("no such file", path=text)
            out.extend(_complete_shards(text, int(_SHARD_RE.match(shards[0])["count"]), text))
    unique: dict[str, Path] = {}
    for p in out:
        unique.setdefault(os.path.abspath(p), p)
    return list(unique.values())


def _open_stream(path: Path, compression: str | None) -> BinaryIO:
    handle = open(path, "rb")
    if compression == "auto":
        compression = "gzip" if handle.peek(2)[:2] == _GZIP_MAGIC else None
    if compression is None:
        return handle
    if compression == "gzip":
        return gzip.GzipFile(fileobj=handle, mode="rb")
    handle.close()
    raise ValueError(f"unknown compression {compression!r}; use None, 'gzip' or 'auto'")


READ_CHUNK_BYTES = 1 << 24
"""A record's payload is read in pieces of at most this many bytes, so a length field that claims
more than the stream holds costs at most one piece before the truncation is found (a GZIP
stream's size is unknown until it ends)."""


def _remaining_bytes(stream: BinaryIO) -> int | None:
    """Bytes left in a plain file from its current position; None for a compressed stream."""
    if isinstance(stream, gzip.GzipFile):
        return None
    return os.fstat(stream.fileno()).st_size - stream.tell()


def _read_exactly(stream: BinaryIO, size: int, path: Path, index: int, offset: int) -> bytes:
    """``size`` bytes of ``stream``, never allocating more than the stream holds: a plain file's
    remaining bytes are checked first, other streams are read in :data:`READ_CHUNK_BYTES` pieces
    until EOF. A short stream is a :class:`CorruptRecordError` naming the claimed size."""
    remaining = _remaining_bytes(stream)
    if remaining is not None and size > remaining:
        raise CorruptRecordError(f"truncated record: the frame claims {size} bytes, the file holds {remaining} more",
                                 path=path, record=index, offset=offset)
    pieces, got = [], 0
    try:
        while got < size:
            piece = stream.read(min(size - got, READ_CHUNK_BYTES))
            if not piece:
                break
            pieces.append(piece)
            got += len(piece)
    except (OSError, EOFError, gzip.BadGzipFile) as exc:
        raise CorruptRecordError(f"cannot decompress: {exc}", path=path, record=index, offset=offset) from None
    if got != size:
        raise CorruptRecordError(f"truncated record: the frame claims {size} bytes, the file ends after {got}",
                                 path=path, record=index, offset=offset)
    return pieces[0] if len(pieces) == 1 else b"".join(pieces)


def _iter_file(path: Path, compression: str | None, skip_corrupt: bool, stats: ReadStats) -> Iterator[Record]:
    try:
        stream = _open_stream(path, compression)
    except OSError as exc:
        raise DataError(f"cannot open: {exc.strerror or exc}", path=path) from None
    with stream:
        index = offset = 0
        while True:
            try:
                header = stream.read(_HEADER.size)
            except (OSError, EOFError, gzip.BadGzipFile) as exc:
                raise CorruptRecordError(f"cannot decompress: {exc}", path=path, record=index, offset=offset) from None
            if not header:
                return
            try:
                if len(header) != _HEADER.size:
                    raise CorruptRecordError(
                        f"truncated record header: {len(header)} of {_HEADER.size} bytes",
                        path=path, record=index, offset=offset)
                length, length_crc = _HEADER.unpack(header)
                if masked_crc32c(header[:8]) != length_crc:
                    raise CorruptRecordError("length checksum mismatch (not a TFRecord file, or damaged)",
                                             path=path, record=index, offset=offset)
                data = _read_exactly(stream, length, path, index, offset)
                (data_crc,) = _FOOTER.unpack(_read_exactly(stream, _FOOTER.size, path, index, offset))
            except CorruptRecordError as error:
                if not skip_corrupt:
                    raise
                # The frame boundary is lost: nothing after this point can be located.
                stats.skip(error)
                return
            record = Record(str(path), index, offset, data)
            index += 1
            offset += _HEADER.size + length + _FOOTER.size
            if masked_crc32c(data) != data_crc:
                error = CorruptRecordError("data checksum mismatch", path=path, record=record.index,
                                           offset=record.offset)
                if not skip_corrupt:
                    raise error
                stats.skip(error)
                continue
            stats.records += 1
            yield record


def iter_records(
    paths: str | os.PathLike | Iterable[str | os.PathLike],
    *,
    compression: str | None = "auto",
    skip_corrupt: bool = False,
    stats: ReadStats | None = None,
) -> Iterator[Record]:
    """Yield every record of the given TFRecord files, in path order, checksums verified.

    ``compression`` is ``None``, ``"gzip"`` or ``"auto"`` (detect GZIP by its magic bytes).
    With ``skip_corrupt`` a record with a bad data checksum is skipped and reading goes on; a
    damaged frame header ends that file (its boundary is lost). Skips are counted in ``stats``.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    stats = stats if stats is not None else ReadStats()
    for path in expand_paths(paths):
        yield from _iter_file(path, compression, skip_corrupt, stats)


def encode_record(data: bytes) -> bytes:
    """One TFRecord frame holding ``data``."""
    header = struct.pack("<Q", len(data))
    return b"".join((header, _FOOTER.pack(masked_crc32c(header)), data, _FOOTER.pack(masked_crc32c(data))))


def write_records(path: str | os.PathLike, payloads: Iterable[bytes], *, compression: str | None = None) -> int:
    """Write ``payloads`` as one TFRecord file atomically; returns the number of records.

    ``compression`` is ``None`` or ``"gzip"`` (written with a zero timestamp, so equal input
    gives identical bytes). Nothing is left at ``path`` if writing fails part-way.
    """
    if compression not in (None, "gzip"):
        raise ValueError(f"unknown compression {compression!r}; use None or 'gzip'")
    count = 0
    with atomic_write(path, "wb") as raw:
        stream = gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") if compression == "gzip" else raw
        try:
            for payload in payloads:
                stream.write(encode_record(payload))
                count += 1
        finally:
            if stream is not raw:
                stream.close()
    return count
