"""Variants of the shared WOMD-shaped batch generator, for differential testing of the WOMD metrics.

The base batches come from ``make_batch.py`` of the shared differential-testing kit (numpy only;
its path is an argument, default ``../shared/tools/womd_metrics_diff/make_batch.py`` beside the
repository). Each variant reshapes a base batch to exercise one family of the op's rules:

- ``plain``: the generator's batch as is (invalid states hold zeros);
- ``padded_minus1``: 8 padded object rows per scenario, every invalid state stored as -1 in all
  seven columns (as tf.Example scenes store them), and about 10 % of the predicted agents invalid
  at the current step (so their speed scale reads the -1 velocities and they have no trajectory
  type);
- ``joint2``: the 8 agents paired into 4 joint predictions of N=2 objects (mixed types where the
  pair's types differ), the second object masked off in about 20 % of the pairs;
- ``k3_unnormalised``: K=3 trajectories, scores scaled by a random factor per joint prediction
  (they no longer sum to 1);
- ``k8_logits``: K=8 (two extra trajectories beyond ``max_predictions``), scores are log
  probabilities — all negative, so the op's normalisation by their (negative) sum reverses which
  trajectory it calls the most likely for the overlap rate;
- ``tied``: scores rounded to 0.1 (ties everywhere), some joint predictions with all scores equal
  and some with all scores 0.

Deterministic for (variant, seed, scenarios, objects).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType
from typing import Callable

import numpy as np

DEFAULT_GENERATOR = Path(__file__).resolve().parents[2].parent / "shared" / "tools" / "womd_metrics_diff" / "make_batch.py"
CURRENT = 10
PAD_ROWS = 8


def load_generator(path: str | Path = DEFAULT_GENERATOR) -> ModuleType:
    """Import the shared ``make_batch.py`` from its path."""
    spec = importlib.util.spec_from_file_location("womd_make_batch", path)
    if spec is None or spec.loader is None:
        raise FileNotFoundError(f"no batch generator at {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _plain(gen, rng, seed, scenarios, objects):
    return gen.make_batch(scenarios, objects, seed)


def _padded_minus1(gen, rng, seed, scenarios, objects):
    batch = gen.make_batch(scenarios, objects, seed, pad_to=objects + PAD_ROWS)
    valid = batch["ground_truth_is_valid"]
    predicted = batch["prediction_ground_truth_indices"][..., 0]  # [B, 8]
    late = rng.random(predicted.shape) < 0.1
    b, m = np.nonzero(late)
    valid[b, predicted[b, m], : CURRENT + 1] = False
    batch["ground_truth_trajectory"][~valid] = -1.0
    return batch


def _joint2(gen, rng, seed, scenarios, objects):
    batch = gen.make_batch(scenarios, objects, seed)
    pred = batch["prediction_trajectory"]  # [B, 8, 6, 1, 16, 2]
    num_b, num_m = pred.shape[:2]
    pairs = num_m // 2
    batch["prediction_trajectory"] = pred.reshape(num_b, pairs, 2, *pred.shape[2:])[:, :, :, :, 0].transpose(
        0, 1, 3, 2, 4, 5).copy()  # [B, 4, 6, 2, 16, 2]
    score = batch["prediction_score"].reshape(num_b, pairs, 2, -1)
    batch["prediction_score"] = score.mean(axis=2).astype(np.float32)
    batch["prediction_ground_truth_indices"] = batch["prediction_ground_truth_indices"].reshape(num_b, pairs, 2)
    mask = np.ones((num_b, pairs, 2), bool)
    mask[..., 1] = rng.random((num_b, pairs)) >= 0.2
    batch["prediction_ground_truth_indices_mask"] = mask
    return batch


def _k3_unnormalised(gen, rng, seed, scenarios, objects):
    batch = gen.make_batch(scenarios, objects, seed)
    batch["prediction_trajectory"] = batch["prediction_trajectory"][:, :, :3].copy()
    scale = rng.uniform(0.5, 20.0, batch["prediction_score"].shape[:2] + (1,))
    batch["prediction_score"] = (batch["prediction_score"][:, :, :3] * scale).astype(np.float32)
    return batch


def _k8_logits(gen, rng, seed, scenarios, objects):
    batch = gen.make_batch(scenarios, objects, seed)
    pred, score = batch["prediction_trajectory"], batch["prediction_score"]
    extra = pred[:, :, :2] + rng.normal(0.0, 1.0, pred[:, :, :2].shape).astype(np.float32)
    batch["prediction_trajectory"] = np.concatenate([pred, extra], axis=2)
    # The extra two score highest: only their place beyond max_predictions keeps them out.
    logits = np.log(np.maximum(score, 1e-6))
    batch["prediction_score"] = np.concatenate([logits, np.full(score.shape[:2] + (2,), -1e-3)], axis=2).astype(
        np.float32)
    return batch


def _tied(gen, rng, seed, scenarios, objects):
    batch = gen.make_batch(scenarios, objects, seed)
    score = np.round(batch["prediction_score"] * 10.0) / 10.0
    rows = rng.random(score.shape[:2])
    score[rows < 0.15] = 1.0 / score.shape[2]
    score[(rows >= 0.15) & (rows < 0.2)] = 0.0
    batch["prediction_score"] = score.astype(np.float32)
    return batch


VARIANTS: dict[str, Callable] = {
    "plain": _plain,
    "padded_minus1": _padded_minus1,
    "joint2": _joint2,
    "k3_unnormalised": _k3_unnormalised,
    "k8_logits": _k8_logits,
    "tied": _tied,
}


def make_case(generator: ModuleType, variant: str, seed: int, scenarios: int, objects: int) -> dict[str, np.ndarray]:
    """One batch of variant ``variant`` (see the module docstring), in the op's input layout plus
    ``object_id`` and ``scenario_id``."""
    rng = np.random.default_rng([seed, scenarios, objects, list(VARIANTS).index(variant)])
    return VARIANTS[variant](generator, rng, seed, scenarios, objects)
