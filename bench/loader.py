"""Loader throughput from prepared shards (``womd`` preset, batch 64) against the training step rate.

Prepares ``--scenes`` copies of the real WOMD samples (see ``bench/prepare.py``), then streams
shuffled batches of 64 through :class:`~motionscale.shards.loader.ShardLoader` with 0 and 2
DataLoader workers, counting examples/s over whole epochs after one warm-up batch. The goal is
10x the training throughput of the smallest model (the lead measured ~55 examples/s for a
2-layer d=64 step on 2 contended cores). It also times the choice of on-disk layout: gathering
the same shuffled batches from (a) the shard format (one ``.npy`` structured array per shard,
one contiguous record per example) and (b) one ``.npy`` per array name per shard, once from
the page cache and once after evicting the benchmark's own files from it (``posix_fadvise``).
The loader rates are from the page cache (files just written). Prints one JSON object; the
machine is shared (2 cores): noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from prepare import write_sources  # noqa: E402

from motionscale.examples import preset  # noqa: E402
from motionscale.shards import open_shards, prepare_shards  # noqa: E402
from motionscale.shards.loader import ShardLoader  # noqa: E402

BATCH = 64
TRAIN_EXAMPLES_PER_S = 55.0
GOAL_RATIO = 10.0


def loader_rate(shards, num_workers: int, epochs: int) -> float:
    """Examples/s of the training split over ``epochs`` epochs (after one warm-up batch)."""
    loader = ShardLoader(shards, "train", BATCH, seed=0, num_workers=num_workers, infinite=True)
    batches = iter(loader)
    next(batches)
    count, start = 0, time.perf_counter()
    for _ in range(epochs * len(loader)):
        count += next(batches)["modeled/tokens"].shape[0]
    return count / (time.perf_counter() - start)


def column_copy(shards, folder: Path) -> list[dict[str, np.ndarray]]:
    """The shards re-written as one ``.npy`` per array name per shard, opened memory-mapped."""
    opened = []
    for k, path in enumerate(shards.shard_files):
        records = np.load(path, mmap_mode="r")
        columns = {}
        for j, name in enumerate(records.dtype.names):
            file = folder / f"{k:04d}-{j:02d}.npy"
            np.save(file, np.ascontiguousarray(records[name]))
            columns[name] = np.load(file, mmap_mode="r")
        opened.append(columns)
    return opened


def evict(folder: Path) -> None:
    """Drop this benchmark's own files from the page cache (so the next reads go to the disk)."""
    for path in folder.rglob("*.npy"):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fdatasync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def gather_rates(shards, columns, folder: Path | None) -> dict[str, float]:
    """Examples/s of gathering shuffled batches of 64 (each example once) into contiguous
    per-name arrays, for both layouts; with ``folder``, from files evicted from the page cache."""
    permutation = np.random.default_rng(0).permutation(len(shards))
    batches = [np.sort(permutation[i:i + BATCH]) for i in range(0, len(shards) - BATCH + 1, BATCH)]

    def per_name(batch):
        # The same access pattern as ShardSet.gather: one fancy index per (shard, name), ascending rows.
        shard, row = shards.index["shard"][batch], shards.index["row"][batch]
        groups = [row[shard == s] for s in np.unique(shard)]
        return {n: np.concatenate([columns[s][n][rows] for s, rows in zip(np.unique(shard), groups)])
                for n in shards.names}

    out = {}
    for label, fn in (("records_npy", shards.gather), ("npy_per_array", per_name)):
        if folder is None:
            fn(batches[0])
        else:
            evict(folder)
        start = time.perf_counter()
        for batch in batches:
            fn(batch)
        out[label] = round(len(batches) * BATCH / (time.perf_counter() - start), 1)
    return out


def main() -> None:
    """Run the benchmark and print its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=768)
    parser.add_argument("--epochs", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        sources = write_sources(folder, args.scenes, 4)
        prepare_shards(sources, preset("womd"), folder / "shards", workers=2, examples_per_shard=256,
                       val_fraction=0.0, progress=False)
        shards = open_shards(folder / "shards")
        rates = {f"workers_{k}": round(loader_rate(shards, k, args.epochs), 1) for k in (0, 2)}
        (folder / "columns").mkdir()
        columns = column_copy(shards, folder / "columns")
        layout = {"page_cache": gather_rates(shards, columns, None),
                  "evicted": gather_rates(shards, columns, folder) if hasattr(os, "posix_fadvise") else None}
        record_bytes = int(np.load(shards.shard_files[0], mmap_mode="r").dtype.itemsize)
    best = max(rates.values())
    print(json.dumps({
        "benchmark": "loader",
        "preset": "womd",
        "batch_size": BATCH,
        "examples": len(shards),
        "examples_per_s": rates,
        "training_examples_per_s_baseline": TRAIN_EXAMPLES_PER_S,
        "ratio_to_training": {k: round(v / TRAIN_EXAMPLES_PER_S, 1) for k, v in rates.items()},
        "goal_ratio": GOAL_RATIO,
        "meets_goal": best / TRAIN_EXAMPLES_PER_S >= GOAL_RATIO,
        "layout_gather_examples_per_s": layout,
        "bytes_per_example": record_bytes,
        "note": "shared 2-core machine, files in page cache: noisy; the 55/s baseline was measured by the lead, "
                "not in this run",
    }))


if __name__ == "__main__":
    main()
