"""Batches of training examples from a :class:`~motionscale.shards.store.ShardSet`, for DDP and
DataLoader workers, with an exactly resumable position.

Use::

    loader = ShardLoader(open_shards(DIR), split="train", batch_size=B, seed=S,
                         rank=r, world_size=w, num_workers=k, infinite=False)
    for batch in loader:            # one epoch (or forever with infinite=True)
        batch["modeled/tokens"]     # torch.Tensor [B, M, T]; every key of Example.arrays()
        ...                         # plus "example_index" [B] (int64, -1 marks padding)
    state = loader.state_dict()     # {"epoch", "position", "seed", ...}: save with a checkpoint
    loader.load_state_dict(state)   # the next batch is the one an uninterrupted run would yield

Order. Epoch ``e`` visits the split in the permutation drawn by ``numpy.random.default_rng([seed,
e])`` (or in index order with ``shuffle=False``); within a batch, examples come in storage order
(ascending ``example_index``: the permutation decides the batch's members, not their order). The
permutation is cut into *global batches* of ``batch_size * world_size`` examples; global batch
``j`` gives rank ``r`` the slice ``[(j * world_size + r) * batch_size, ... + batch_size)``, so
ranks never share an example and together cover each global batch. Every rank therefore yields the same number of batches per
epoch, ``len(loader)``:

- ``remainder="drop"`` (default): ``n // (batch_size * world_size)`` batches; the last
  ``n mod (batch_size * world_size)`` examples of each epoch's permutation are left out (other
  ones each epoch, since the permutation changes);
- ``remainder="pad"``: ``ceil(n / (batch_size * world_size))`` batches; the last global batch is
  filled up with examples from the start of the permutation, marked ``example_index == -1``
  (for evaluation: weight them out).

Workers. The batches of a rank form one stream over epochs (batch ``g`` is batch ``g mod
len(loader)`` of epoch ``g // len(loader)``); DataLoader worker ``k`` of ``K`` builds stream
items ``start + k, start + k + K, ...`` and torch's DataLoader returns workers' outputs round
robin, so the output order — and with it every batch — is the same for any ``num_workers``.

Position. ``state_dict()`` records the epoch and the number of batches of it already *yielded*
(batches prefetched by workers but not yet yielded are not counted, and are rebuilt after a
restore). ``load_state_dict`` checks that the order-defining settings match and continues from
there; ``num_workers`` may differ, and so may ``world_size`` and ``batch_size`` as long as
``batch_size * world_size`` (the global batch) is the same: the permutation, its cut into global
batches and the position (global batches yielded) do not depend on how a global batch is split
over ranks, so a run resumed on another number of ranks sees the same global batches.

Pinned memory. With ``pin_memory=True`` (a CUDA run) every batch comes in page-locked memory, so
its host-to-device copy runs without blocking (``.to(device, non_blocking=True)``); with workers
torch's DataLoader pins, without them the loader does. With ``infinite=False`` one ``iter()`` runs to the end of the
current epoch, after which the position moves to the start of the next.
"""

from __future__ import annotations

from typing import Any, Iterator

import numpy as np
import torch
import torch.utils.data

from motionscale.errors import ConfigError
from motionscale.shards.store import ShardSet

REMAINDERS = ("drop", "pad")
ORDER_KEYS = ("seed", "split", "global_batch", "num_examples", "remainder", "shuffle")
"""State entries that define the order; a state with other values cannot be restored."""


def epoch_permutation(num_examples: int, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
    """Positions ``0..num_examples-1`` in the order epoch ``epoch`` visits them."""
    if not shuffle:
        return np.arange(num_examples)
    return np.random.default_rng([seed, epoch]).permutation(num_examples)


def batches_per_epoch(num_examples: int, batch_size: int, world_size: int, remainder: str) -> int:
    """Batches each rank yields per epoch (see the module docstring)."""
    global_batch = batch_size * world_size
    return num_examples // global_batch if remainder == "drop" else -(-num_examples // global_batch)


def rank_batch_positions(permutation: np.ndarray, batch: int, rank: int, world_size: int,
                         batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions in the split of ``rank``'s batch ``batch`` of an epoch, and whether each is padding.

    Slots past the end of ``permutation`` wrap around to its start and are flagged as padding.
    """
    start = (batch * world_size + rank) * batch_size
    slots = np.arange(start, start + batch_size)
    n = permutation.size
    return permutation[slots % n], slots >= n


class _BatchStream(torch.utils.data.IterableDataset):
    """The rank's batch stream from stream item ``start`` to ``stop`` (None: forever); iterated in a
    DataLoader worker, it yields only that worker's share."""

    def __init__(self, shards: ShardSet, indices: np.ndarray, loader: "ShardLoader", start: int, stop: int | None):
        self.shards, self.indices, self.start, self.stop = shards, indices, start, stop
        self.seed, self.shuffle = loader.seed, loader.shuffle
        self.rank, self.world_size, self.batch_size = loader.rank, loader.world_size, loader.batch_size
        self.per_epoch = len(loader)

    def __iter__(self) -> Iterator[dict]:
        info = torch.utils.data.get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        item, cached_epoch, permutation = self.start + worker, None, None
        while self.stop is None or item < self.stop:
            epoch, batch = divmod(item, self.per_epoch)
            if epoch != cached_epoch:
                permutation = epoch_permutation(self.indices.size, self.seed, epoch, self.shuffle)
                cached_epoch = epoch
            positions, pad = rank_batch_positions(permutation, batch, self.rank, self.world_size, self.batch_size)
            # Within a batch, storage order: the batch's members are random, their order is not
            # needed, and ascending reads copy each row once (ShardSet.gather).
            order = np.argsort(positions, kind="stable")
            examples, pad = self.indices[positions[order]], pad[order]
            out = {name: torch.from_numpy(array) for name, array in self.shards.gather(examples).items()}
            out["example_index"] = torch.from_numpy(np.where(pad, -1, examples))
            yield out
            item += workers


class ShardLoader:
    """Batches (``dict[str, torch.Tensor]``) of one split for one DDP rank; see the module docstring."""

    def __init__(
        self,
        shards: ShardSet,
        split: str = "train",
        batch_size: int = 64,
        *,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        num_workers: int = 0,
        infinite: bool = False,
        shuffle: bool = True,
        remainder: str = "drop",
        prefetch_factor: int = 2,
        pin_memory: bool = False,
    ) -> None:
        for name, value, low in (("batch_size", batch_size, 1), ("world_size", world_size, 1), ("seed", seed, 0),
                                 ("num_workers", num_workers, 0), ("rank", rank, 0),
                                 ("prefetch_factor", prefetch_factor, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ConfigError(f"loader.{name} must be an integer >= {low}, got {value!r}")
        if rank >= world_size:
            raise ConfigError(f"loader.rank {rank} must be below world_size {world_size}")
        if remainder not in REMAINDERS:
            raise ConfigError(f"loader.remainder must be one of {REMAINDERS}, got {remainder!r}")
        self.shards, self.split = shards, split
        self.indices = shards.split(split)
        self.batch_size, self.seed, self.rank, self.world_size = batch_size, seed, rank, world_size
        self.num_workers, self.infinite, self.shuffle, self.remainder = num_workers, infinite, shuffle, remainder
        self.prefetch_factor, self.pin_memory = prefetch_factor, pin_memory
        self._per_epoch = batches_per_epoch(self.indices.size, batch_size, world_size, remainder)
        if self._per_epoch == 0:
            raise ConfigError(
                f"split {split!r} of {shards.root} has {self.indices.size} examples, fewer than one global batch "
                f"(batch_size {batch_size} x world_size {world_size}); use a smaller batch or remainder='pad'"
            )
        self.epoch, self.position = 0, 0

    def __len__(self) -> int:
        """Batches per epoch (the same on every rank)."""
        return self._per_epoch

    def __iter__(self) -> Iterator[dict]:
        start = self.epoch * self._per_epoch + self.position
        stop = None if self.infinite else (self.epoch + 1) * self._per_epoch
        stream = _BatchStream(self.shards, self.indices, self, start, stop)
        if self.num_workers == 0:
            batches: Any = iter(stream)
            if self.pin_memory:
                batches = ({name: value.pin_memory() for name, value in batch.items()} for batch in batches)
        else:
            batches = iter(torch.utils.data.DataLoader(stream, batch_size=None, num_workers=self.num_workers,
                                                       prefetch_factor=self.prefetch_factor,
                                                       pin_memory=self.pin_memory))
        for batch in batches:
            self.position += 1
            if self.position == self._per_epoch:
                self.epoch, self.position = self.epoch + 1, 0
            yield batch

    def state_dict(self) -> dict[str, Any]:
        """The position (``epoch``, ``position`` = batches of it yielded) and the order's settings."""
        return {"epoch": self.epoch, "position": self.position, "seed": self.seed, "split": self.split,
                "batch_size": self.batch_size, "world_size": self.world_size, "rank": self.rank,
                "global_batch": self.batch_size * self.world_size,
                "num_examples": int(self.indices.size), "remainder": self.remainder, "shuffle": self.shuffle,
                "batches_per_epoch": self._per_epoch}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from ``state`` (from :meth:`state_dict` of a loader with the same order settings,
        on any number of ranks with the same global batch)."""
        mine = self.state_dict()
        if "global_batch" not in state and "batch_size" in state and "world_size" in state:
            state = {**state, "global_batch": state["batch_size"] * state["world_size"]}  # written before it was kept
        differs = [f"{k}: saved {state.get(k)!r}, here {mine[k]!r}" for k in ORDER_KEYS if state.get(k) != mine[k]]
        if differs:
            raise ConfigError("loader state does not match this loader (" + "; ".join(differs) + ")")
        epoch, position = state.get("epoch"), state.get("position")
        if not (isinstance(epoch, int) and epoch >= 0 and isinstance(position, int) and 0 <= position < self._per_epoch):
            raise ConfigError(f"loader state has an invalid position (epoch {epoch!r}, position {position!r}; "
                              f"{self._per_epoch} batches per epoch)")
        self.epoch, self.position = epoch, position
