"""TensorBoard event files written without TensorFlow or tensorboard.

An event file is a TFRecord stream of ``tensorflow.Event`` protobufs; scalars need only a few
fields, encoded here by hand: Event{wall_time = 1 (double), step = 2 (int64), file_version = 3
(string), summary = 5}, Summary{value = 1 (repeated)}, Summary.Value{tag = 1 (string),
simple_value = 2 (float)}. Files are append-only logs (flushed after each write); a resumed run
starts a new file beside the old ones, which TensorBoard reads together.
"""

from __future__ import annotations

import os
import socket
import struct
import time
from pathlib import Path

from motionscale.data.tfrecord import encode_record


def _varint(value: int) -> bytes:
    out = bytearray()
    value &= (1 << 64) - 1  # negative int64 as two's complement, as protobuf does
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _length_delimited(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def encode_event(wall_time: float, step: int, *, scalars: dict[str, float] | None = None,
                 file_version: str | None = None) -> bytes:
    """Serialised ``Event`` with scalar summaries (or the file-version header event)."""
    out = _varint(1 << 3 | 1) + struct.pack("<d", wall_time) + _varint(2 << 3 | 0) + _varint(int(step))
    if file_version is not None:
        out += _length_delimited(3, file_version.encode())
    if scalars:
        values = b"".join(
            _length_delimited(1, _length_delimited(1, tag.encode()) + _varint(2 << 3 | 5) + struct.pack("<f", value))
            for tag, value in scalars.items())
        out += _length_delimited(5, values)
    return out


class EventWriter:
    """Appends scalar summaries to a new ``events.out.tfevents.*`` file in ``log_dir``."""

    def __init__(self, log_dir: str | os.PathLike) -> None:
        log_dir = Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        self.path = log_dir / f"events.out.tfevents.{int(now)}.{socket.gethostname()}.{os.getpid()}"
        self._file = open(self.path, "ab")
        self._write(encode_event(now, 0, file_version="brain.Event:2"))

    def _write(self, event: bytes) -> None:
        self._file.write(encode_record(event))
        self._file.flush()

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """Log ``values`` (tag -> number) at ``step``."""
        self._write(encode_event(time.time(), step, scalars={k: float(v) for k, v in values.items()}))

    def close(self) -> None:
        """Close the file."""
        self._file.close()
