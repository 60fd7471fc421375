"""Throughput of the Argoverse 2 reader on the sample scenario, against the raw file reads alone.

The baseline is what any reader must pay: ``pyarrow.parquet.read_table`` of the scenario plus
``json.loads`` of its map. The ratio says how much the checks and conversion add on top.
Prints one JSON object.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pyarrow.parquet as pq

from motionscale.data.av2 import read_av2_scenario

SAMPLE = Path(__file__).resolve().parent.parent / "tests" / "data" / "av2"
REPEATS = 50


def _rate(fn) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(REPEATS):
        fn()
    return REPEATS / (time.perf_counter() - start)


def main() -> None:
    """Time both and print scenes per second and the ratio."""
    parquet = next(SAMPLE.glob("scenario_*.parquet"))
    map_json = next(SAMPLE.glob("log_map_archive_*.json"))
    scene = read_av2_scenario(parquet)
    reader = _rate(lambda: read_av2_scenario(parquet))
    tracks_only = _rate(lambda: read_av2_scenario(parquet, map_json=False))
    raw = _rate(lambda: (pq.read_table(parquet), json.loads(map_json.read_bytes())))
    print(json.dumps({
        "benchmark": "av2_read",
        "tracks": scene.num_tracks,
        "steps": scene.num_steps,
        "map_features": scene.map_features.num_features,
        "scenes_per_s": round(reader, 1),
        "scenes_per_s_without_map": round(tracks_only, 1),
        "raw_read_per_s": round(raw, 1),
        "ratio_to_raw_read": round(reader / raw, 3),
        "note": "single process; shared 2-core machine, numbers are noisy",
    }))


if __name__ == "__main__":
    main()
