"""Differential tests of the WOMD metrics against the official op (waymo-open-dataset 1.6.7).

- The committed regression set tests/data/womd_metrics_diff: small batches of every variant of
  tools/womd_diff/cases.py (padded object rows, -1 at invalid steps, joint N=2 predictions, K=3
  and K=8, unnormalised, log-probability and tied scores) plus single scenarios cut from large
  batches, with the op's outputs for them in ``expected.json`` (written by
  ``tools/womd_diff/diff.py --write-fixtures``). Runs on every default test run, no TensorFlow.
- Where ``WOMD_DIFF_DIR`` names a folder of batches with the op's outputs beside them (what
  ``tools/womd_diff/diff.py --work DIR`` leaves), every batch there is compared too; skipped
  otherwise.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from motionscale.metrics import womd_motion_metrics

FIXTURES = Path(__file__).parent / "data" / "womd_metrics_diff"
INPUT_KEYS = (
    "prediction_trajectory", "prediction_score", "ground_truth_trajectory", "ground_truth_is_valid",
    "prediction_ground_truth_indices", "prediction_ground_truth_indices_mask", "object_type",
)
OUTPUTS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision")
TOLERANCE = 1e-4


def _expected() -> dict:
    return json.loads((FIXTURES / "expected.json").read_text())["cases"]


def _worst_differences(path: Path, theirs: dict) -> dict[str, float]:
    with np.load(path) as npz:
        mine = womd_motion_metrics(**{key: npz[key] for key in INPUT_KEYS})
    assert mine["breakdown_names"] == theirs["breakdown_names"]
    return {name: float(np.max(np.abs(np.subtract(mine[name], theirs[name])))) for name in OUTPUTS}


def test_every_fixture_has_expected_outputs():
    assert sorted(_expected()) == sorted(p.name for p in FIXTURES.glob("*.npz"))


def test_the_fixtures_cover_every_variant():
    variants = {case["variant"] for case in _expected().values()}
    assert variants == {"plain", "padded_minus1", "joint2", "k3_unnormalised", "k8_logits", "tied"}


@pytest.mark.parametrize("name", sorted(_expected()))
def test_matches_the_official_op(name):
    worst = _worst_differences(FIXTURES / name, _expected()[name])
    assert all(value <= TOLERANCE for value in worst.values()), worst


DIFF_DIR = os.environ.get("WOMD_DIFF_DIR")


@pytest.mark.skipif(
    not DIFF_DIR or not any(Path(DIFF_DIR).glob("*.json")),
    reason="WOMD_DIFF_DIR with the official op's outputs (tools/womd_diff/diff.py) not set",
)
def test_matches_the_official_op_on_every_batch_of_womd_diff_dir():
    failures = {}
    for output in sorted(Path(DIFF_DIR).glob("*.json")):
        batch = output.with_suffix(".npz")
        if batch.exists():
            worst = _worst_differences(batch, json.loads(output.read_text()))
            if max(worst.values()) > TOLERANCE:
                failures[batch.name] = worst
    assert not failures, failures
