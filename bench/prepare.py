"""End-to-end ``data prepare`` throughput (``womd`` preset) against the 500 examples/s/core goal.

The three real WOMD samples in tests/data are copied under fresh scenario ids into a few
TFRecord files (``--scenes`` scenes in all), then prepared into shards with 1 and 2 worker
processes: read + parse + build + write, timed from the call to the finished manifest. For
scale, the same scenes are also only built (no reading, no writing) on one core in this run.
Prints one JSON object. The machine is shared (2 cores, other engineers' jobs): noisy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from motionscale.data.sources import read_scenes, write_scenes  # noqa: E402
from motionscale.examples import Example, build_examples, preset  # noqa: E402
from motionscale.shards import prepare_shards  # noqa: E402

GOAL_PER_S_PER_CORE = 500.0
SAMPLES = sorted((ROOT / "tests/data/womd").glob("*.tfrecord"))


def write_sources(folder: Path, scenes: int, files: int) -> list[Path]:
    """``scenes`` copies of the real WOMD samples (ids ``bench-K``) spread over ``files`` TFRecords."""
    real = list(read_scenes(SAMPLES))
    copies = [dataclasses.replace(real[k % len(real)], scenario_id=f"bench-{k}") for k in range(scenes)]
    paths = []
    for f in range(files):
        paths.append(folder / f"bench-{f:03d}.tfrecord")
        write_scenes(paths[-1], copies[f::files])
    return paths


def main() -> None:
    """Run the benchmark and print its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=240)
    parser.add_argument("--files", type=int, default=4)
    args = parser.parse_args()
    config = preset("womd")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        sources = write_sources(folder, args.scenes, args.files)
        scenes = list(read_scenes(sources))
        start = time.perf_counter()
        built = sum(isinstance(r, Example) for s in scenes for r in build_examples(s, config))
        build_only = built / (time.perf_counter() - start)
        runs = {}
        for workers in (1, 2):
            start = time.perf_counter()
            manifest = prepare_shards(sources, config, folder / f"out-{workers}", workers=workers,
                                      examples_per_shard=256, progress=False)
            seconds = time.perf_counter() - start
            n = manifest["counts"]["examples"]
            runs[f"workers_{workers}"] = {"examples": n, "seconds": round(seconds, 3),
                                          "examples_per_s": round(n / seconds, 1),
                                          "examples_per_s_per_core": round(n / seconds / workers, 1)}
        shard_bytes = sum(p.stat().st_size for p in (folder / "out-1" / "shards").iterdir())
    per_core = runs["workers_1"]["examples_per_s"]
    print(json.dumps({
        "benchmark": "prepare",
        "preset": config.name,
        "scenes": args.scenes,
        "source_files": args.files,
        "build_only_examples_per_s_per_core": round(build_only, 1),
        "prepare": runs,
        "end_to_end_per_core_to_goal": round(per_core / GOAL_PER_S_PER_CORE, 3),
        "build_only_to_goal": round(build_only / GOAL_PER_S_PER_CORE, 3),
        "goal_examples_per_s_per_core": GOAL_PER_S_PER_CORE,
        "bytes_per_example": round(shard_bytes / runs["workers_1"]["examples"]),
        "cpu_count": os.cpu_count(),
        "note": "shared 2-core machine: noisy; workers_2 competes with other jobs for the second core",
    }))


if __name__ == "__main__":
    main()
