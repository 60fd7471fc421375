"""Run the official WOMD motion-metrics op on every batch of a folder (dev only, in the op's own venv).

    OPVENV/bin/python tools/womd_diff/run_op.py DIR [--per-scenario]

For each ``DIR/NAME.npz`` (the op's input arrays, plus ``object_id`` and ``scenario_id``) without
an up-to-date ``DIR/NAME.json``, writes the op's five outputs there as
``{"breakdown_names": [...], "min_ade": [...], ...}``; with ``--per-scenario`` also
``"per_scenario"``: the outputs of the op run on each scenario alone (to isolate a difference). One process for the whole folder, so
TensorFlow is imported once. The op venv is waymo-open-dataset-tf-2-12-0 1.6.7 with tensorflow-cpu
2.13.1, numpy 1.23.5, protobuf 4.23.4 on Python 3.11 (see README.md here); never a dependency of
motionscale. Needs nothing from motionscale, so it runs under that venv as is.
"""

import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
import tensorflow as tf  # noqa: E402
from google.protobuf import text_format  # noqa: E402
from waymo_open_dataset.metrics.ops import py_metrics_ops  # noqa: E402
from waymo_open_dataset.metrics.python import config_util_py  # noqa: E402
from waymo_open_dataset.protos import motion_metrics_pb2  # noqa: E402

# The 2024 challenge config: the defaults of motionscale.metrics.MotionMetricsConfig.
CHALLENGE_CONFIG = """
track_steps_per_second: 10
prediction_steps_per_second: 2
track_history_samples: 10
track_future_samples: 80
speed_lower_bound: 1.4
speed_upper_bound: 11.0
speed_scale_lower: 0.5
speed_scale_upper: 1.0
step_configurations { measurement_step: 5 lateral_miss_threshold: 1.0 longitudinal_miss_threshold: 2.0 }
step_configurations { measurement_step: 9 lateral_miss_threshold: 1.8 longitudinal_miss_threshold: 3.6 }
step_configurations { measurement_step: 15 lateral_miss_threshold: 3.0 longitudinal_miss_threshold: 6.0 }
max_predictions: 6
"""
INPUTS = {  # name -> dtype the op's signature requires
    "prediction_trajectory": np.float32, "prediction_score": np.float32, "ground_truth_trajectory": np.float32,
    "ground_truth_is_valid": bool, "prediction_ground_truth_indices": np.int64,
    "prediction_ground_truth_indices_mask": bool, "object_type": np.int64, "object_id": np.int64,
}
OUTPUTS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision")


def op_outputs(arrays, config) -> dict:
    """The op's outputs on one batch of arrays, as lists over the breakdowns."""
    tensors = {name: tf.constant(np.asarray(arrays[name]).astype(dtype)) for name, dtype in INPUTS.items()}
    tensors["scenario_id"] = tf.constant(np.asarray(arrays["scenario_id"]).astype(str))
    values = py_metrics_ops.motion_metrics(config=config.SerializeToString(), **tensors)
    result = {"breakdown_names": list(config_util_py.get_breakdown_names_from_motion_config(config))}
    result.update({name: [float(x) for x in value.numpy()] for name, value in zip(OUTPUTS, values)})
    return result


def main() -> None:
    """Run the op on every stale batch of the folder given on the command line."""
    folder = Path(sys.argv[1])
    per_scenario = "--per-scenario" in sys.argv[2:]
    config = motion_metrics_pb2.MotionMetricsConfig()
    text_format.Parse(CHALLENGE_CONFIG, config)
    for batch in sorted(folder.glob("*.npz")):
        out = batch.with_suffix(".json")
        if out.exists() and out.stat().st_mtime >= batch.stat().st_mtime:
            if not per_scenario or "per_scenario" in json.loads(out.read_text()):
                continue
        with np.load(batch) as npz:
            arrays = {name: npz[name] for name in npz.files}
        result = op_outputs(arrays, config)
        if per_scenario:
            count = len(arrays["scenario_id"])
            result["per_scenario"] = [
                op_outputs({name: value[b:b + 1] for name, value in arrays.items()}, config) for b in range(count)
            ]
        out.write_text(json.dumps(result, indent=1))
        print(f"{batch.name}: done", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
