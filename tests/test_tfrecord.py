"""TFRecord framing: checksums, GZIP, shards, globs, and every corruption case."""

import gzip
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.data.tfrecord import (
    ReadStats, encode_record, expand_paths, iter_records, masked_crc32c, shard_path, write_records,
)
from motionscale.errors import CorruptRecordError, DataError


def test_masked_crc32c_matches_definition():
    # CRC-32C("123456789") = 0xE3069283 is the standard check value of the Castagnoli polynomial.
    crc = 0xE3069283
    assert masked_crc32c(b"123456789") == (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def test_reads_real_womd_files(data_dir):
    records = list(iter_records(data_dir / "womd"))
    assert [r.index for r in records] == [0, 0, 0]
    assert sorted(len(r.data) for r in records) == [952947, 996519, 1182904]
    assert all(r.offset == 0 for r in records)


@settings(max_examples=30, deadline=None)
@given(payloads=st.lists(st.binary(max_size=300), max_size=8), gz=st.booleans())
def test_round_trip(tmp_path_factory, payloads, gz):
    path = tmp_path_factory.mktemp("rt") / "x.tfrecord"
    assert write_records(path, payloads, compression="gzip" if gz else None) == len(payloads)
    got = list(iter_records(path))
    assert [r.data for r in got] == payloads
    assert [r.index for r in got] == list(range(len(payloads)))
    offsets = [0]
    for p in payloads[:-1]:
        offsets.append(offsets[-1] + 16 + len(p))
    assert [r.offset for r in got] == offsets[: len(payloads)]


def test_gzip_is_deterministic_and_detected(tmp_path):
    a, b = tmp_path / "a.tfrecord.gz", tmp_path / "b.tfrecord.gz"
    write_records(a, [b"x" * 100, b"y"], compression="gzip")
    write_records(b, [b"x" * 100, b"y"], compression="gzip")
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes()[:2] == b"\x1f\x8b"
    assert [r.data for r in iter_records(a, compression="auto")] == [b"x" * 100, b"y"]


def test_shards_globs_and_at_notation(tmp_path):
    base = tmp_path / "train.tfrecord"
    for i in range(4):
        write_records(shard_path(base, i, 4), [bytes([i])] * (i + 1))
    expected = [bytes([i]) for i in range(4) for _ in range(i + 1)]
    for spec in (base, f"{base}@4", f"{base}-*-of-00004", tmp_path):
        assert [r.data for r in iter_records(spec)] == expected
    assert len(expand_paths([base, f"{base}@4"])) == 4  # de-duplicated
    shard_path(base, 2, 4).unlink()
    with pytest.raises(DataError, match="1 of 4 shards missing"):
        expand_paths([base])
    with pytest.raises(DataError, match="shards missing"):
        expand_paths([f"{base}@4"])


def test_missing_file_and_empty_glob(tmp_path):
    with pytest.raises(DataError, match="no such file") as err:
        list(iter_records(tmp_path / "nope.tfrecord"))
    assert "nope.tfrecord" in str(err.value)
    with pytest.raises(DataError, match="no files match"):
        expand_paths([tmp_path / "*.tfrecord"])


def _two_records(tmp_path):
    path = tmp_path / "two.tfrecord"
    write_records(path, [b"first-payload", b"second-payload"])
    return path, path.read_bytes()


def test_not_a_tfrecord(tmp_path):
    path = tmp_path / "notes.tfrecord"
    path.write_text("this is a plain text file, not a TFRecord at all\n")
    with pytest.raises(CorruptRecordError) as err:
        list(iter_records(path))
    assert err.value.path == str(path) and err.value.record == 0 and err.value.offset == 0
    assert "length checksum" in str(err.value)


def test_truncated_record(tmp_path):
    path, raw = _two_records(tmp_path)
    path.write_bytes(raw[:-5])
    with pytest.raises(CorruptRecordError, match="truncated") as err:
        list(iter_records(path))
    assert err.value.record == 1 and err.value.offset == 16 + len(b"first-payload")


def test_truncated_header(tmp_path):
    path, raw = _two_records(tmp_path)
    path.write_bytes(raw + b"\x01\x02\x03")
    with pytest.raises(CorruptRecordError, match="truncated record header") as err:
        list(iter_records(path))
    assert err.value.record == 2


def test_data_crc_mismatch_and_skip(tmp_path):
    path, raw = _two_records(tmp_path)
    damaged = bytearray(raw)
    damaged[12] ^= 0xFF  # first payload byte of record 0
    path.write_bytes(bytes(damaged))
    with pytest.raises(CorruptRecordError, match="data checksum mismatch") as err:
        list(iter_records(path))
    assert (err.value.record, err.value.offset) == (0, 0)
    stats = ReadStats()
    assert [r.data for r in iter_records(path, skip_corrupt=True, stats=stats)] == [b"second-payload"]
    assert (stats.records, stats.skipped) == (1, 1)
    assert "record 0" in stats.skipped_reasons[0]


def test_damaged_header_with_skip_ends_file(tmp_path):
    path, raw = _two_records(tmp_path)
    damaged = bytearray(raw)
    second = 16 + len(b"first-payload")
    damaged[second] ^= 0x01  # length of record 1
    path.write_bytes(bytes(damaged))
    stats = ReadStats()
    assert [r.data for r in iter_records(path, skip_corrupt=True, stats=stats)] == [b"first-payload"]
    assert stats.skipped == 1 and f"byte offset {second}" in stats.skipped_reasons[0]


def test_truncated_gzip(tmp_path):
    path = tmp_path / "x.tfrecord.gz"
    write_records(path, [b"a" * 5000, b"b" * 5000], compression="gzip")
    path.write_bytes(path.read_bytes()[:-30])
    with pytest.raises(CorruptRecordError):
        list(iter_records(path))


def test_write_is_atomic(tmp_path):
    path = tmp_path / "out.tfrecord"

    def payloads():
        yield b"ok"
        raise RuntimeError("producer failed")

    with pytest.raises(RuntimeError):
        write_records(path, payloads())
    assert list(tmp_path.iterdir()) == []


def test_encode_record_layout():
    frame = encode_record(b"abc")
    length, length_crc = struct.unpack("<QI", frame[:12])
    assert length == 3 and length_crc == masked_crc32c(frame[:8])
    assert frame[12:15] == b"abc" and struct.unpack("<I", frame[15:])[0] == masked_crc32c(b"abc")
    assert gzip.decompress(gzip.compress(frame)) == frame


def test_a_folder_read_skips_hidden_temporaries(tmp_path):
    write_records(tmp_path / "a.tfrecord", [b"x"])
    (tmp_path / ".a.tfrecord.abc123.tmp").write_bytes(b"half-written")  # an atomic write cut short
    assert expand_paths([str(tmp_path)]) == [tmp_path / "a.tfrecord"]
