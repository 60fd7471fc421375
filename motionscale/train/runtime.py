"""Where a training process runs: device and torchrun job, precision, RNG state, stop requests."""

from __future__ import annotations

import os
import random
import signal
import threading
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np
import torch
import torch.distributed as dist

from motionscale.errors import ConfigError


@dataclass(frozen=True)
class Distributed:
    """This process's place in the job."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        """Only rank 0 writes files and prints."""
        return self.rank == 0

    def all_reduce(self, tensor: torch.Tensor) -> torch.Tensor:
        """Sum ``tensor`` over the ranks in place (a no-op for one process); returns it."""
        if self.world_size > 1:
            dist.all_reduce(tensor)
        return tensor


def is_main_process() -> bool:
    """Whether this process is rank 0 of its torchrun job (or runs alone): the one that writes
    and prints."""
    return int(os.environ.get("RANK", "0")) == 0


def pick_device(device: str) -> torch.device:
    """``cuda`` (the local rank's GPU), ``cpu``, or ``auto`` (CUDA when available)."""
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device is cuda but no CUDA device is available")
    if device == "cuda" or (device == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    if device not in ("auto", "cpu"):
        raise ConfigError(f"device must be auto, cpu or cuda, got {device!r}")
    return torch.device("cpu")


def setup_distributed(device: str) -> Distributed:
    """Join the torchrun job if there is one (NCCL on GPU, gloo on CPU) and pick the device."""
    chosen = pick_device(device)
    if chosen.type == "cuda":
        torch.cuda.set_device(chosen)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if chosen.type == "cuda" else "gloo")
    return Distributed(int(os.environ.get("RANK", "0")), world, chosen)  # RANK: set by torchrun


def autocast(precision: str, device: torch.device):
    """bf16 autocast for ``precision`` bf16 (or auto on a GPU), else nothing."""
    bf16 = precision == "bf16" or (precision == "auto" and device.type == "cuda")
    return torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else nullcontext()


def rng_state() -> dict[str, Any]:
    """The torch, numpy and Python generators' states (and CUDA's), for a checkpoint, as tensors
    and plain values only, so the checkpoint loads with ``torch.load(weights_only=True)``: numpy's
    state is kept as its parts, the key array as an int64 tensor."""
    name, key, position, has_gauss, cached_gaussian = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"bit_generator": name, "key": torch.from_numpy(key.astype(np.int64)), "pos": int(position),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached_gaussian)}}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned (or the numpy state tuple that checkpoints written
    before it kept)."""
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    if isinstance(numpy_state, dict):
        numpy_state = (numpy_state["bit_generator"], numpy_state["key"].numpy().astype(np.uint32), numpy_state["pos"],
                       numpy_state["has_gauss"], numpy_state["cached_gaussian"])
    np.random.set_state(numpy_state)
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class StopRequest:
    """Set by SIGINT / SIGTERM while :func:`stop_on_signals` is active; the loop reads it at a
    step boundary, so the checkpoint it saves before leaving is consistent."""

    def __init__(self) -> None:
        self.signal: int | None = None

    def __bool__(self) -> bool:
        return self.signal is not None


@contextmanager
def stop_on_signals() -> Iterator[StopRequest]:
    """Turn SIGINT and SIGTERM into a :class:`StopRequest` for the duration of the block (main
    thread only; elsewhere the request never fires)."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handler(signum, frame):
        request.signal = signum

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield request
    finally:
        for sig, old in previous.items():
            if old is not None:
                signal.signal(sig, old)
