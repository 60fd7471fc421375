"""Vectorised protobuf wire codec for many small flat messages at once.

A WOMD scenario holds ~10^4 ``ObjectState`` and ~10^4-10^5 ``MapPoint`` messages. Creating a
Python message object per state and reading its fields one attribute at a time costs more than
parsing the whole record, so the hot messages are handled here in bulk: their payloads are
concatenated into one buffer and decoded with numpy, one *field position* per iteration across
all messages (a message with k fields takes k iterations, whatever the number of messages).

Decoding follows protobuf semantics for flat messages: fields may come in any order, absent
fields keep their default, a repeated occurrence of a singular field overrides the earlier one,
unknown fields (any field number or wire type 0/1/2/5) are skipped, and a field whose wire type
does not match the schema is treated as unknown. Deprecated group wire types (3, 4), truncated
fields and overlong varints are errors. For a sub-message field (wire type 2) only the span of its
last occurrence is returned; protobuf would merge repeated occurrences, which no WOMD writer emits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motionscale.errors import ParseError

WIRE_VARINT, WIRE_FIXED64, WIRE_LEN, WIRE_FIXED32 = 0, 1, 2, 5

_KIND_WIRE = {"double": WIRE_FIXED64, "float": WIRE_FIXED32, "varint": WIRE_VARINT, "bool": WIRE_VARINT,
              "message": WIRE_LEN}
_KIND_DTYPE = {"double": np.float64, "float": np.float32, "varint": np.int64, "bool": bool, "message": np.int64}
_PAD = 16  # bytes appended so that fixed-width gathers near the end never index out of range
_SHIFTS = (7 * np.arange(10)).astype(np.uint64)


@dataclass(frozen=True)
class Batch:
    """Payloads of ``n`` messages stored back to back: message ``i`` is
    ``data[starts[i]:ends[i]]``; ``data`` carries :data:`_PAD` zero bytes at its end."""

    data: np.ndarray
    starts: np.ndarray
    ends: np.ndarray

    @classmethod
    def from_payloads(cls, payloads: list[bytes]) -> "Batch":
        """Concatenate message payloads (e.g. the items of a ``repeated bytes`` field)."""
        lengths = np.fromiter(map(len, payloads), dtype=np.int64, count=len(payloads))
        ends = np.cumsum(lengths)
        data = np.frombuffer(b"".join(payloads) + bytes(_PAD), dtype=np.uint8)
        return cls(data, ends - lengths, ends)

    @property
    def size(self) -> int:
        """Number of messages."""
        return self.starts.shape[0]


def _read_varints(data: np.ndarray, pos: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Varints starting at ``pos``: ``(values uint64, positions after them)``."""
    first = data[pos]
    if not np.any(first & 0x80):
        return first.astype(np.uint64), pos + 1
    raw = data[np.minimum(pos[:, None] + np.arange(10), data.shape[0] - 1)]
    last = raw < 0x80
    if not np.all(last.any(axis=1)):
        raise ParseError(f"varint longer than 10 bytes in {what}")
    length = np.argmax(last, axis=1) + 1
    keep = np.arange(10) < length[:, None]
    parts = np.where(keep, (raw & 0x7F).astype(np.uint64) << _SHIFTS, np.uint64(0))
    return np.bitwise_or.reduce(parts, axis=1), pos + length


def _gather_fixed(data: np.ndarray, pos: np.ndarray, width: int, dtype: str) -> np.ndarray:
    return np.ascontiguousarray(data[pos[:, None] + np.arange(width)]).view(dtype).ravel()


def decode(batch: Batch, schema: dict[int, str], what: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Decode every message of ``batch`` against ``schema`` (field number -> kind, one of
    ``double``, ``float``, ``varint`` (int64, two's complement as protobuf stores int32/int64/enum),
    ``bool`` or ``message`` (the ``[n, 2]`` start/end span of a sub-message in ``batch.data``)).

    Returns field number -> ``(values [n] or [n, 2], present [n] bool)``; absent values are 0.
    ``what`` names the message type in errors (:class:`ParseError`).

    Writers emit the same byte layout for almost every message of a type (same fields, same
    order, fixed-width values), so messages are first grouped by length and each group whose rows
    all repeat the layout of its first message is read as a numpy structured array; the rest go
    through the general field-by-field walk.
    """
    n = batch.size
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for number, kind in schema.items():
        shape = (n, 2) if kind == "message" else (n,)
        out[number] = (np.zeros(shape, _KIND_DTYPE[kind]), np.zeros(n, bool))
    rest = _decode_uniform_layouts(batch, schema, out)
    if rest.size:
        _decode_general(batch, rest, schema, out, what)
    return out


_FIXED_WIDTH = {WIRE_FIXED64: 8, WIRE_FIXED32: 4}
_MAX_LAYOUT_GROUPS = 4


def _layout_of(message: bytes, schema: dict[int, str]) -> list[tuple[int, int, int]] | None:
    """``[(offset, field number, wire type)]`` of each value in one message, or None unless every
    tag is one byte and every value fixed-width or a one-byte varint."""
    layout = []
    i = 0
    while i < len(message):
        tag = message[i]
        number, wire = tag >> 3, tag & 7
        if tag >= 0x80 or number == 0 or wire not in (WIRE_VARINT, WIRE_FIXED64, WIRE_FIXED32):
            return None
        if wire == WIRE_VARINT and (i + 1 >= len(message) or message[i + 1] >= 0x80):
            return None
        width = _FIXED_WIDTH.get(wire, 1)
        if i + 1 + width > len(message):
            return None
        layout.append((i + 1, number, wire))
        i += 1 + width
    return layout


def _decode_uniform_layouts(batch: Batch, schema: dict[int, str],
                            out: dict[int, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Fill ``out`` for the messages that repeat a common fixed layout; return the other indices."""
    if any(kind == "message" for kind in schema.values()) or batch.size == 0:
        return np.arange(batch.size)
    lengths = batch.ends - batch.starts
    distinct = np.unique(lengths)
    if distinct.size > _MAX_LAYOUT_GROUPS:
        return np.arange(batch.size)
    rest = []
    for length in distinct.tolist():
        rows = np.flatnonzero(lengths == length)
        first = int(batch.starts[rows[0]])
        layout = _layout_of(batch.data[first:first + length].tobytes(), schema) if length else []
        if layout is None:
            rest.append(rows)
            continue
        starts = batch.starts[rows]
        if starts[-1] - starts[0] == length * (rows.size - 1) and np.all(np.diff(starts) == length):
            matrix = batch.data[starts[0]:starts[0] + length * rows.size].reshape(rows.size, length)
        else:
            matrix = np.lib.stride_tricks.sliding_window_view(batch.data, length)[starts]
        tag_columns = [offset - 1 for offset, _, _ in layout]
        same = np.all(matrix[:, tag_columns] == matrix[0, tag_columns], axis=1)
        varint_columns = [offset for offset, _, wire in layout if wire == WIRE_VARINT]
        if varint_columns:
            same &= np.all(matrix[:, varint_columns] < 0x80, axis=1)
        if not same.all():
            rest.append(rows[~same])
            rows, matrix = rows[same], matrix[same]
        # The last occurrence with the schema's wire type wins; other wire types are unknown fields.
        last = {number: offset for offset, number, wire in layout
                if number in schema and wire == _KIND_WIRE[schema[number]]}
        for number, offset in last.items():
            kind = schema[number]
            values, present = out[number]
            present[rows] = True
            if kind == "double":
                values[rows] = np.ascontiguousarray(matrix[:, offset:offset + 8]).view("<f8").ravel()
            elif kind == "float":
                values[rows] = np.ascontiguousarray(matrix[:, offset:offset + 4]).view("<f4").ravel()
            elif kind == "bool":
                values[rows] = matrix[:, offset] != 0
            else:
                values[rows] = matrix[:, offset]
    return np.concatenate(rest) if rest else np.zeros(0, np.int64)


def _decode_general(batch: Batch, indices: np.ndarray, schema: dict[int, str],
                    out: dict[int, tuple[np.ndarray, np.ndarray]], what: str) -> None:
    """The field-by-field walk, vectorised across the messages at ``indices``."""
    data, ends = batch.data, batch.ends
    pos = batch.starts.copy()
    live = indices[pos[indices] < ends[indices]]
    while live.size:
        p = pos[live]
        tag, p = _read_varints(data, p, what)
        number = (tag >> np.uint64(3)).astype(np.int64)
        wire = (tag & np.uint64(7)).astype(np.int64)
        nxt = np.empty_like(p)
        varint_rows = wire == WIRE_VARINT
        len_rows = wire == WIRE_LEN
        nxt[wire == WIRE_FIXED64] = p[wire == WIRE_FIXED64] + 8
        nxt[wire == WIRE_FIXED32] = p[wire == WIRE_FIXED32] + 4
        bad = ~(varint_rows | len_rows | (wire == WIRE_FIXED64) | (wire == WIRE_FIXED32))
        if bad.any() or np.any(number[~bad] == 0):
            raise ParseError(f"invalid tag in {what} (field number 0 or group wire type)")
        varint_values = None
        if varint_rows.any():
            varint_values, nxt[varint_rows] = _read_varints(data, p[varint_rows], what)
        len_starts = None
        if len_rows.any():
            lengths, len_starts = _read_varints(data, p[len_rows], what)
            nxt[len_rows] = len_starts + lengths.astype(np.int64)
        if np.any(nxt > ends[live]) or np.any(nxt < p):
            raise ParseError(f"truncated field in {what}")
        for field_number, kind in schema.items():
            rows = (number == field_number) & (wire == _KIND_WIRE[kind])
            if not rows.any():
                continue
            values, present = out[field_number]
            target = live[rows]
            present[target] = True
            if kind == "double":
                values[target] = _gather_fixed(data, p[rows], 8, "<f8")
            elif kind == "float":
                values[target] = _gather_fixed(data, p[rows], 4, "<f4")
            elif kind == "message":
                starts = len_starts[rows[len_rows]]
                values[target, 0] = starts
                values[target, 1] = nxt[rows]
            else:
                raw = varint_values[rows[varint_rows]]
                values[target] = raw != 0 if kind == "bool" else raw.view(np.int64)
        pos[live] = nxt
        live = live[nxt < ends[live]]


def sub_batch(batch: Batch, spans: np.ndarray, present: np.ndarray) -> Batch:
    """The sub-messages at ``spans[present]`` (from a ``message`` field of :func:`decode`)."""
    chosen = spans[present]
    return Batch(batch.data, chosen[:, 0].copy(), chosen[:, 1].copy())


def encode_fixed(columns: list[tuple[int, str, np.ndarray]]) -> list[bytes]:
    """Encode ``n`` messages whose fields are all fixed-width or single-byte bools, every field
    present, in the order given (``(field number, kind, values [n])``, kind ``double``, ``float``
    or ``bool``). Returns one payload per message, ready for a ``repeated bytes`` field."""
    layout = []
    for number, kind, _ in columns:
        if number > 15:
            raise ValueError("encode_fixed only writes one-byte tags (field numbers 1..15)")
        value_type = {"double": "<f8", "float": "<f4", "bool": "u1"}[kind]
        layout += [(f"t{number}", "u1"), (f"v{number}", value_type)]
    records = np.zeros(len(columns[0][2]) if columns else 0, dtype=np.dtype(layout))
    for number, kind, values in columns:
        records[f"t{number}"] = (number << 3) | _KIND_WIRE[kind]
        records[f"v{number}"] = values
    blob = records.tobytes()
    width = records.dtype.itemsize
    return [blob[i:i + width] for i in range(0, len(blob), width)]
