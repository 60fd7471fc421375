"""CRC-32C throughput: the google-crc32c C extension vs a table-driven pure-Python CRC-32C.

Why this exists: TFRecord framing checks a CRC-32C of every payload, and the issue asks to take a
compiled package only if it beats pure Python by a wide margin. Prints one JSON object.
"""

import json
import os
import time

import google_crc32c


def _table() -> list[int]:
    poly = 0x82F63B78  # Castagnoli polynomial, reflected
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ poly if crc & 1 else crc >> 1
        table.append(crc)
    return table


_TABLE = _table()


def crc32c_pure_python(data: bytes) -> int:
    """Reference CRC-32C, one table lookup per byte."""
    crc = 0xFFFFFFFF
    table = _TABLE
    for b in data:
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _rate(fn, data: bytes, min_seconds: float) -> float:
    n, start = 0, time.perf_counter()
    while True:
        fn(data)
        n += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return n * len(data) / elapsed / 1e6


def main() -> None:
    data = os.urandom(1 << 20)  # one WOMD-sized record (~1 MB)
    assert crc32c_pure_python(b"123456789") == 0xE3069283 == google_crc32c.value(b"123456789")
    assert crc32c_pure_python(data[:4096]) == google_crc32c.value(data[:4096])
    fast = _rate(google_crc32c.value, data, 1.0)
    slow = _rate(crc32c_pure_python, data[: 1 << 16], 1.0)
    print(json.dumps({
        "benchmark": "crc32c",
        "google_crc32c_implementation": google_crc32c.implementation,
        "google_crc32c_MB_per_s": round(fast, 1),
        "pure_python_MB_per_s": round(slow, 2),
        "speedup": round(fast / slow, 1),
    }))


if __name__ == "__main__":
    main()
