"""One optimiser step, the validation pass, the running loss window and the loop's cadences:
the parts a training loop (a budgeted run, a fine-tune, a study run) is made of."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from motionscale.data.scene import AGENT_GROUPS
from motionscale.model.inputs import ModelBatch, batch_loss_sums, to_model_batch
from motionscale.train.runtime import Distributed, autocast

LOSS_KEYS = ("all", *AGENT_GROUPS)


@dataclass
class StepStats:
    """What one step measured: loss ``sums`` ``{group: [sum, count]}`` over the global batch
    (all-reduced, float64) and the gradient norm before clipping (None without clipping), kept as
    tensors on the device so that a step reads nothing back it does not need."""

    sums: dict[str, torch.Tensor]
    grad_norm: torch.Tensor | None

    @property
    def finite(self) -> bool:
        """Whether the summed loss is a finite number."""
        return bool(torch.isfinite(self.sums["all"][0]))


def train_step(net: torch.nn.Module, batch: ModelBatch, optimizer: torch.optim.Optimizer, *, lr: float,
               grad_clip: float, precision: str, dist_info: Distributed) -> StepStats:
    """Forward, backward and an AdamW step at learning rate ``lr`` on one batch (this rank's part).

    The loss is this rank's token sum / the global token count, times the world size: DDP's
    gradient average is then the gradient of the global mean, however the batch is split. The
    optimiser does not step when the loss is not finite (the caller stops the run).
    """
    for group in optimizer.param_groups:
        group["lr"] = lr
    with autocast(precision, dist_info.device):
        logits = net(batch.scene, batch.agents, batch.tokens)
    sums = batch_loss_sums(logits, batch)
    global_count = dist_info.all_reduce(sums["all"][1].detach().clone()).clamp_min(1.0)
    loss = sums["all"][0] * dist_info.world_size / global_count
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), grad_clip) if grad_clip else None
    stats = StepStats({name: dist_info.all_reduce(v.detach().double()) for name, v in sums.items()}, grad_norm)
    if stats.finite:
        optimizer.step()
    return stats


class LossWindow:
    """Token-weighted loss sums since the last log line, per group; part of the checkpoint, so a
    resumed run logs the very lines an uninterrupted one would."""

    def __init__(self) -> None:
        self.sums = {name: [0.0, 0.0] for name in LOSS_KEYS}
        self.examples = 0

    def add(self, stats: StepStats, examples: int) -> None:
        """Count one step of ``examples`` examples."""
        values = torch.stack([stats.sums[name] for name in LOSS_KEYS]).tolist()  # one read-back
        for name, (total, count) in zip(LOSS_KEYS, values):
            self.sums[name][0] += total
            self.sums[name][1] += count
        self.examples += examples

    def means(self, prefix: str) -> dict[str, float]:
        """``{prefix}_loss`` and ``{prefix}_loss_{group}``: the mean per token (NaN for a group
        without tokens)."""
        return mean_losses(self.sums, prefix)

    def state_dict(self) -> dict[str, Any]:
        """Sums and example count, as plain numbers."""
        return {"sums": {k: list(v) for k, v in self.sums.items()}, "examples": self.examples}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`state_dict`."""
        self.sums = {k: list(v) for k, v in state["sums"].items()}
        self.examples = int(state["examples"])


def mean_losses(sums: dict[str, Any], prefix: str) -> dict[str, float]:
    """Per-token means of ``{group: [sum, count]}`` as ``{prefix}_loss[_{group}]``."""
    out = {}
    for name, (total, count) in sums.items():
        key = f"{prefix}_loss" if name == "all" else f"{prefix}_loss_{name}"
        out[key] = float(total) / float(count) if float(count) > 0 else math.nan
    return out


@torch.no_grad()
def validation_loss(net: torch.nn.Module, loader, modalities: list[str], *, precision: str, max_batches: int,
                    dist_info: Distributed, transform=None) -> dict[str, float]:
    """Held-out loss per token over the loader's batches (all, or the first ``max_batches``),
    overall and per agent group, as ``val_loss[_{group}]``; the caller's train mode is restored.
    ``transform`` (a ``ModelBatch -> ModelBatch`` function) changes each batch before the model
    sees it (e.g. hiding inputs for an ablation)."""
    was_training = net.training
    net.eval()
    totals = {name: torch.zeros(2, dtype=torch.float64, device=dist_info.device) for name in LOSS_KEYS}
    for i, raw in enumerate(loader):
        if max_batches and i >= max_batches:
            break
        batch = to_model_batch(raw, modalities, dist_info.device)
        if transform is not None:
            batch = transform(batch)
        with autocast(precision, dist_info.device):
            logits = net(batch.scene, batch.agents, batch.tokens)
        for name, value in batch_loss_sums(logits, batch).items():
            totals[name] += value.double()
    for value in totals.values():
        dist_info.all_reduce(value)
    net.train(was_training)
    return mean_losses(totals, "val")


@dataclass(frozen=True)
class Every:
    """A cadence: due every ``steps`` steps and at the ``last`` step."""

    steps: int
    last: int

    def __call__(self, step: int) -> bool:
        return step % self.steps == 0 or step == self.last
