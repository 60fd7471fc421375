"""One optimiser step, the validation pass, the running loss window and the loop's cadences:
the parts a training loop (a budgeted run, a fine-tune, a study run) is made of.

No host syncs in a step: its loss sums, their token counts and the caller's host values (stop
flags, counters) travel in one flat float64 tensor, all-reduced once per step, and stay on the
device (:class:`StepStats`, :class:`LossWindow`, :class:`Divergence`); the loop reads them back
at its sync points only (the logging, validation and checkpoint cadences).
"""

from __future__ import annotations

import math
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from motionscale.data.scene import AGENT_GROUPS
from motionscale.model.inputs import ModelBatch, batch_loss_sums, to_model_batch
from motionscale.train.runtime import Distributed, autocast

LOSS_KEYS = ("all", *AGENT_GROUPS)


@dataclass
class StepStats:
    """What one step measured, kept on the device: ``values``, the step's one all-reduced flat
    float64 tensor (the caller's ``host_size`` host values summed over the ranks, then ``[sum,
    count]`` per :data:`LOSS_KEYS` group over the global batch), and the gradient norm before
    clipping (None without clipping)."""

    values: torch.Tensor
    host_size: int
    grad_norm: torch.Tensor | None

    @property
    def host(self) -> torch.Tensor:
        """The caller's host values, summed over the ranks."""
        return self.values[:self.host_size]

    @property
    def sums(self) -> torch.Tensor:
        """``[len(LOSS_KEYS), 2]``: loss sum and token count per group, over the global batch."""
        return self.values[self.host_size:].view(len(LOSS_KEYS), 2)

    @property
    def finite(self) -> torch.Tensor:
        """Whether the global loss sum is a finite number (a 0-d bool tensor: not read back). A
        non-finite loss on any rank makes the sum non-finite, so this is every rank's flag at once."""
        return torch.isfinite(self.values[self.host_size])


def micro_batches(raw: dict[str, torch.Tensor], size: int) -> list[dict[str, torch.Tensor]]:
    """A loader batch (every entry ``[B, ...]``) cut into consecutive pieces of ``size`` examples
    (views: no copy, and pinned memory stays pinned)."""
    total = next(iter(raw.values())).shape[0]
    return [{name: value[start:start + size] for name, value in raw.items()} for start in range(0, total, size)]


HISTORY_DROPOUT_STREAM = 0x48495354
"""The first word of the key of :func:`history_drops`' generator, so its draws are a stream of
their own, never those of another generator seeded with the run's seed."""


def history_drops(seed: int, step: int, batch: int, probability: float) -> np.ndarray:
    """Which examples of the global batch of optimiser step ``step`` hide the AV's history
    (:func:`motionscale.model.inputs.drop_av_history`): ``batch`` independent draws, each True
    with ``probability``. The generator is keyed by the run's seed and the step, which names the
    global batch in the run's data order, so a resumed run and a run on any number of ranks (rank
    ``r`` taking its part of the global batch) hide the history of the same examples, and no
    other random stream of the run moves."""
    return np.random.default_rng([HISTORY_DROPOUT_STREAM, seed, step]).random(batch) < probability


def train_step(net: torch.nn.Module, pieces: Sequence[ModelBatch], optimizer: torch.optim.Optimizer, *, lr: float,
               grad_clip: float, precision: str, dist_info: Distributed, host: torch.Tensor) -> StepStats:
    """Forward and backward over ``pieces`` (this rank's share of the global batch, in
    micro-batches), then an AdamW step at learning rate ``lr``.

    The gradients of each piece's token-sum loss are accumulated (DDP reduces them once, with
    the last piece), then multiplied by world size / global token count: DDP's average is then
    the gradient of the global per-token mean, however the batch is split over ranks and
    micro-batches. The token counts and loss sums go through one all-reduce together with
    ``host`` (float64 values of the caller, on the device). Nothing is read back: the optimiser
    steps whatever the loss, and the caller checks :attr:`StepStats.finite` at its next sync point.
    """
    for group in optimizer.param_groups:
        group["lr"] = lr
    optimizer.zero_grad(set_to_none=True)
    local = torch.zeros(len(LOSS_KEYS), 2, dtype=torch.float64, device=dist_info.device)
    for i, batch in enumerate(pieces):
        # Gradients of all but the last piece stay local: one gradient reduction per step.
        last = i == len(pieces) - 1
        with nullcontext() if last or not hasattr(net, "no_sync") else net.no_sync():
            with autocast(precision, dist_info.device):
                logits = net(batch.scene, batch.agents, batch.tokens)
            sums = batch_loss_sums(logits, batch)
            sums["all"][0].backward()
        local += torch.stack([sums[name] for name in LOSS_KEYS]).detach().double()
    stats = StepStats(dist_info.all_reduce(torch.cat([host, local.flatten()])), host.numel(), None)
    scale = (dist_info.world_size / stats.sums[0, 1].clamp_min(1.0)).float()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    if grads:
        torch._foreach_mul_(grads, scale)
    if grad_clip:
        stats.grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), grad_clip, foreach=True)
    optimizer.step()
    return stats


def adamw(model: torch.nn.Module, *, lr: float, weight_decay: float,
          betas: tuple[float, float] = (0.9, 0.95)) -> torch.optim.AdamW:
    """AdamW over ``model.parameter_groups(weight_decay)``, fused: one kernel updates every
    parameter (torch's default on the CPU loops over the tensors in Python, which at the study's
    widths costs as much as a tenth of the step; bench/step_levers.py measures it)."""
    return torch.optim.AdamW(model.parameter_groups(weight_decay), lr=lr, betas=betas, fused=True)


def checkpoint_activations(model: torch.nn.Module) -> None:
    """Make each encoder and decoder layer of ``model`` (``model.encoder`` / ``model.decoder``)
    recompute its activations in the backward pass instead of storing them
    (``torch.utils.checkpoint``, non-reentrant, RNG and autocast state replayed): the same
    gradients for about one more forward pass. Without gradients (evaluation, sampling) the
    layers run as they are."""
    from torch.utils.checkpoint import checkpoint

    for block in (*model.encoder, *model.decoder):
        def recomputed(*args, _forward=block.forward, **kwargs):
            if torch.is_grad_enabled():
                return checkpoint(_forward, *args, use_reentrant=False, **kwargs)
            return _forward(*args, **kwargs)

        block.forward = recomputed


class LossWindow:
    """Token-weighted loss sums since the last log line, per group, on the device (read back by
    :meth:`means` and :meth:`state_dict` only); part of the checkpoint, so a resumed run logs the
    very lines an uninterrupted one would."""

    def __init__(self, device: torch.device = torch.device("cpu")) -> None:
        self.totals = torch.zeros(len(LOSS_KEYS), 2, dtype=torch.float64, device=device)
        self.examples = 0

    def add(self, stats: StepStats, examples: int) -> None:
        """Count one step of ``examples`` examples."""
        self.totals += stats.sums
        self.examples += examples

    def sums(self) -> dict[str, list[float]]:
        """``{group: [sum, count]}`` as plain numbers (one read-back)."""
        return dict(zip(LOSS_KEYS, self.totals.tolist()))

    def means(self, prefix: str) -> dict[str, float]:
        """``{prefix}_loss`` and ``{prefix}_loss_{group}``: the mean per token (NaN for a group
        without tokens)."""
        return mean_losses(self.sums(), prefix)

    def state_dict(self) -> dict[str, Any]:
        """Sums and example count, as plain numbers."""
        return {"sums": self.sums(), "examples": self.examples}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`state_dict`."""
        self.totals = torch.tensor([list(state["sums"][name]) for name in LOSS_KEYS], dtype=torch.float64,
                                   device=self.totals.device)
        self.examples = int(state["examples"])


class Divergence:
    """The first step since ``start`` whose loss was not finite, and that loss, tracked on the
    device step by step and read back by :meth:`first` only."""

    def __init__(self, start: int, device: torch.device) -> None:
        self.start = start
        self.finite = torch.ones((), dtype=torch.bool, device=device)  # every step so far
        self.finite_steps = torch.zeros((), dtype=torch.float64, device=device)
        self.loss = torch.zeros((), dtype=torch.float64, device=device)

    def add(self, stats: StepStats) -> None:
        """Count one step."""
        self.loss = torch.where(self.finite & ~stats.finite, stats.sums[0, 0], self.loss)
        self.finite = self.finite & stats.finite
        self.finite_steps += self.finite

    def first(self) -> tuple[int, float] | None:
        """``(step, loss sum)`` of the first step whose loss was not finite, or None (one read-back)."""
        finite, steps, loss = torch.stack([self.finite.double(), self.finite_steps, self.loss]).tolist()
        return None if finite else (self.start + int(steps), loss)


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
    sees it (e.g. hiding inputs for an ablation). The sums stay on the device until the end:
    one all-reduce, one read-back."""
    was_training = net.training
    net.eval()
    totals = torch.zeros(len(LOSS_KEYS), 2, dtype=torch.float64, device=dist_info.device)
    for i, raw in enumerate(loader):
        if max_batches and i >= max_batches:
            break
        batch = to_model_batch(raw, modalities, dist_info.device)
        if transform is not None:
            batch = transform(batch)
        with autocast(precision, dist_info.device):
            logits = net(batch.scene, batch.agents, batch.tokens)
        sums = batch_loss_sums(logits, batch)
        totals += torch.stack([sums[name] for name in LOSS_KEYS]).double()
    dist_info.all_reduce(totals)
    net.train(was_training)
    return mean_losses(dict(zip(LOSS_KEYS, totals.tolist())), "val")


@dataclass(frozen=True)
class Every:
    """A cadence: due every ``steps`` steps and at the ``last`` step."""

    steps: int
    last: int

    def __call__(self, step: int) -> bool:
        return step % self.steps == 0 or step == self.last
