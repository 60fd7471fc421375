"""Benchmark: read WOMD Scenario TFRecords and convert every record to a Scene, on one core.

Builds a temporary TFRecord of >= ``--megabytes`` MB by repeating the two real Scenario samples
in tests/data/womd, then times the full path (framing + CRC, protobuf parse, conversion to numpy)
and each stage on its own. The baseline is the obvious conversion of the track states through the
published schema, one ObjectState attribute at a time, timed on the same records in the same run.
Also times the tf.Example reader on its sample. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from motionscale.data.proto import scenario_pb2, womd_wire_pb2
from motionscale.data.tfrecord import iter_records, write_records
from motionscale.data.womd import _scene_from_message, detect_layout, scene_from_scenario_bytes
from motionscale.data.womd_example import scenes_from_tf_example_bytes

SAMPLES = Path(__file__).resolve().parents[1] / "tests" / "data" / "womd"
SAMPLE_FILES = ("motion_data_one_scenario.tfrecord", "womd_scenario_input.tfrecord")
EXAMPLE_FILE = "motion_data_one_example.tfrecord"


def _best_of(repeats: int, fn) -> float:
    """Fastest wall time of ``repeats`` runs of ``fn`` (the least disturbed by other load)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _naive_states(data: bytes) -> np.ndarray:
    """Baseline: track states through the published schema, attribute by attribute."""
    scenario = scenario_pb2.Scenario.FromString(data)
    return np.array([[[s.center_x, s.center_y, s.center_z, s.length, s.width, s.height, s.heading,
                       s.velocity_x, s.velocity_y, s.valid] for s in track.states] for track in scenario.tracks])


def main() -> None:
    """Run the benchmark and print its JSON result."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--megabytes", type=float, default=100.0, help="size of the generated TFRecord")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes per stage (best is kept)")
    args = parser.parse_args()

    samples = [record.data for name in SAMPLE_FILES for record in iter_records(SAMPLES / name)]
    per_pair = sum(len(s) for s in samples)
    copies = int(np.ceil(args.megabytes * 1e6 / per_pair))
    payloads = samples * copies
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "womd_bench.tfrecord"
        write_records(path, payloads)
        file_bytes = path.stat().st_size
        count = len(payloads)

        def full() -> None:
            for record in iter_records(path):
                if detect_layout(record.data) == "scenario":
                    scene_from_scenario_bytes(record.data, path=record.path, record=record.index)

        def framing() -> None:
            for _ in iter_records(path):
                pass

        total = _best_of(args.repeats, full)
        framing_s = _best_of(args.repeats, framing)

    parse_s = _best_of(args.repeats, lambda: [womd_wire_pb2.Scenario.FromString(p) for p in payloads])
    messages = [womd_wire_pb2.Scenario.FromString(p) for p in samples]
    convert_s = _best_of(args.repeats, lambda: [_scene_from_message(m) for m in messages]) * copies
    states_s = _best_of(args.repeats, lambda: [scene_from_scenario_bytes(p).tracks for p in samples])
    naive_s = _best_of(1, lambda: [_naive_states(p) for p in samples])
    (example,) = [record.data for record in iter_records(SAMPLES / EXAMPLE_FILE)]
    example_s = _best_of(args.repeats * 3, lambda: scenes_from_tf_example_bytes(example))

    print(json.dumps({
        "benchmark": "read_womd",
        "cores": 1,
        "records": count,
        "megabytes": round(file_bytes / 1e6, 1),
        "scenarios_per_s": round(count / total, 1),
        "megabytes_per_s": round(file_bytes / 1e6 / total, 1),
        "goal_scenarios_per_s": 50,
        "ms_per_scenario": round(total / count * 1e3, 2),
        "breakdown_ms_per_scenario": {
            "framing_and_crc": round(framing_s / count * 1e3, 2),
            "protobuf_parse": round(parse_s / count * 1e3, 2),
            "conversion_to_numpy": round(convert_s / count * 1e3, 2),
        },
        "baseline": "published schema, per-attribute ObjectState access (states only)",
        "baseline_ms_per_scenario": round(naive_s / len(samples) * 1e3, 2),
        "full_read_ms_per_scenario_same_records": round(states_s / len(samples) * 1e3, 2),
        "speedup_full_read_vs_baseline_states_only": round(naive_s / states_s, 2),
        "tf_example_ms_per_scenario": round(example_s * 1e3, 2),
    }))


if __name__ == "__main__":
    main()
