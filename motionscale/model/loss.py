"""The training objective: cross-entropy of the target motion tokens, summed per agent group.

One definition serves the trainer (which optimises it), validation, the benchmarks and the tests.
Sums and counts are kept apart so that they can be all-reduced across ranks before dividing: the
mean is then the same for any split of a batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from motionscale.data.scene import AGENT_GROUPS


def loss_sums(logits: Tensor, targets: Tensor, mask: Tensor, groups: Tensor) -> dict[str, Tensor]:
    """Summed cross-entropy and counts of the tokens in ``mask``, overall and per agent group.

    ``logits [B, M, T, V]``, ``targets`` and ``mask [B, M, T]``, ``groups [B, M]`` indices into
    :data:`~motionscale.data.scene.AGENT_GROUPS` (-1: none). Returns ``{"all": [sum, count],
    "av": [...], "vehicle": ..., ...}`` as float32 tensors.
    """
    ce = F.cross_entropy(logits.flatten(0, 2).float(), targets.flatten(), reduction="none").view(targets.shape)
    mask = mask.bool()
    out = {"all": torch.stack([(ce * mask).sum(), mask.sum().to(ce.dtype)])}
    # The groups' sums are reported, never differentiated: kept out of the autograd graph.
    ce = ce.detach()
    for g, name in enumerate(AGENT_GROUPS):
        member = mask & (groups == g)[:, :, None]
        out[name] = torch.stack([(ce * member).sum(), member.sum().to(ce.dtype)])
    return out


def token_loss(logits: Tensor, targets: Tensor, mask: Tensor) -> Tensor:
    """Mean cross-entropy over the tokens in ``mask`` (what :func:`loss_sums` divides)."""
    total, count = loss_sums(logits, targets, mask, torch.full(targets.shape[:2], -1, device=targets.device))["all"]
    return total / count.clamp_min(1.0)
