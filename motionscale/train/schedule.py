"""The learning-rate schedule: linear warm-up, then a cosine to the floor at the last planned step."""

from __future__ import annotations

import math


def learning_rate(step: int, total_steps: int, warmup_steps: int, peak: float, floor: float) -> float:
    """Learning rate of optimiser step ``step`` (0-based) of ``total_steps``.

    Warm-up: ``peak * (step + 1) / warmup_steps`` for the first ``warmup_steps`` steps, so the
    last warm-up step runs at ``peak``; then ``floor + (peak - floor) * (1 + cos(pi * p)) / 2`` with
    ``p = (step - warmup_steps + 1) / (total_steps - warmup_steps)`` reaching 1 at the last step, which runs at ``floor``.
    """
    if not 0 <= step < total_steps:
        raise ValueError(f"step {step} is outside the planned 0..{total_steps - 1}")
    if step < warmup_steps:
        return peak * (step + 1) / warmup_steps
    progress = (step - warmup_steps + 1) / (total_steps - warmup_steps)
    return floor + (peak - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))
