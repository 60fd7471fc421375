"""Distance metrics over multi-modal predictions: ADE/FDE per mode, minADE, minFDE, wADE.

Shapes: predictions ``[..., K, T, 2]`` (K modes), ground truth ``[..., T, 2]`` and its validity
``[..., T]``; the leading axes (examples, agents) are kept, so the callers average over whatever
population they report on. A step the ground truth does not cover is left out of the average; an
example without any valid step gets NaN (``nan*`` reductions skip it). wADE is the report's
(§5.1): ``sum_k p_k ADE_k`` with the mode probabilities ``p [..., K]``.
"""

from __future__ import annotations

import numpy as np


def _distances(prediction: np.ndarray, ground_truth: np.ndarray) -> np.ndarray:
    prediction = np.asarray(prediction, dtype=np.float64)
    ground_truth = np.asarray(ground_truth, dtype=np.float64)[..., None, :, :]
    return np.hypot(prediction[..., 0] - ground_truth[..., 0], prediction[..., 1] - ground_truth[..., 1])


def average_displacement(prediction: np.ndarray, ground_truth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """ADE of every mode, ``[..., K]``: mean distance over the valid steps (NaN without any)."""
    valid = np.asarray(valid, dtype=bool)[..., None, :]
    dist = _distances(prediction, ground_truth)
    count = valid.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(valid, dist, 0.0).sum(axis=-1) / count


def final_displacement(prediction: np.ndarray, ground_truth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """FDE of every mode, ``[..., K]``: the distance at the last step (NaN where it is not valid)."""
    valid = np.asarray(valid, dtype=bool)[..., -1:]
    dist = _distances(np.asarray(prediction)[..., -1:, :], np.asarray(ground_truth)[..., -1:, :])[..., 0]
    return np.where(valid, dist, np.nan)


def min_ade(prediction: np.ndarray, ground_truth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """minADE ``[...]``: the ADE of the closest mode."""
    return np.min(average_displacement(prediction, ground_truth, valid), axis=-1)


def min_fde(prediction: np.ndarray, ground_truth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """minFDE ``[...]``: the final-step distance of the closest mode (NaN where the last step is invalid)."""
    return np.min(final_displacement(prediction, ground_truth, valid), axis=-1)


def weighted_ade(
    prediction: np.ndarray, probability: np.ndarray, ground_truth: np.ndarray, valid: np.ndarray
) -> np.ndarray:
    """wADE ``[...]`` = ``sum_k p_k ADE_k`` (report §5.1); ``probability [..., K]`` should sum to 1."""
    ade = average_displacement(prediction, ground_truth, valid)
    return np.sum(np.asarray(probability, dtype=np.float64) * ade, axis=-1)
