"""Where a training process runs: device and torchrun job, precision, loader workers, RNG state,
stop requests.

Rules for CUDA (docs/training.md#running-on-gpus): every tensor handed to a collective lives on the
run's device (NCCL reduces nothing else); host values reach the device through pinned memory
without blocking (:func:`to_device`); fp32 matmuls use TF32 (:func:`enable_tf32`); ``auto``
precision is bf16 only where the GPU has native bf16 (:func:`resolve_precision`).
"""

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
        """Sum ``tensor`` (on this run's device) over the ranks in place (a no-op for one
        process); returns it."""
        if self.world_size > 1:
            dist.all_reduce(tensor)
        return tensor

    def barrier(self) -> None:
        """Wait until every rank got here (a no-op for one process)."""
        if self.world_size > 1:
            dist.barrier(device_ids=[self.device.index] if self.device.type == "cuda" else None)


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
    """Join the torchrun job if there is one (NCCL on GPU, gloo on CPU), pick the device and, on
    CUDA, enable TF32 (:func:`enable_tf32`)."""
    chosen = pick_device(device)
    if chosen.type == "cuda":
        torch.cuda.set_device(chosen)
    enable_tf32(chosen)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if chosen.type == "cuda" else "gloo")
    return Distributed(int(os.environ.get("RANK", "0")), world, chosen)  # RANK: set by torchrun


def enable_tf32(device: torch.device) -> None:
    """On CUDA, let fp32 matmuls and convolutions use TF32 tensor cores (10-bit mantissa inputs,
    fp32 accumulation: the rule for every fp32 run on a GPU); nothing elsewhere."""
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 natively: a CUDA GPU of compute capability >= 8.0 that
    torch says supports bf16 (not a V100 or T4, which would emulate it); never the CPU."""
    if device.type != "cuda":
        return False
    return torch.cuda.is_bf16_supported() and torch.cuda.get_device_capability(device) >= (8, 0)


def cpu_bf16_hardware() -> bool:
    """Whether this CPU computes bf16 in hardware (AVX-512-BF16 or AMX, as oneDNN reports it);
    elsewhere bf16 autocast on the CPU is emulated."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


EMULATED_BF16 = ("precision bf16 on a CPU without bf16 hardware (no AVX-512-BF16 or AMX): autocast is emulated "
                 "there, and a training step measured 4x to 24x slower than fp32 on such CPUs (bench/model_step.py "
                 "--bf16, docs/training.md); fp32, or auto, which is fp32 on the CPU, trains faster")
"""The warning of a bf16 run on a CPU without bf16 hardware."""


def resolve_precision(precision: str, device: torch.device) -> str:
    """``fp32`` or ``bf16``: ``auto`` becomes bf16 where :func:`native_bf16`, fp32 elsewhere; bf16
    on a CUDA GPU without native bf16 is refused (on the CPU it runs as autocast)."""
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    if precision == "bf16" and device.type == "cuda" and not native_bf16(device):
        raise ConfigError(f"train.precision is bf16, but {device} has no native bf16 (compute capability "
                          f"{'.'.join(map(str, torch.cuda.get_device_capability(device)))} < 8.0): use fp32, or a GPU "
                          "with native bf16")
    return precision


def autocast(precision: str, device: torch.device):
    """bf16 autocast for ``precision`` bf16 (``auto`` as :func:`resolve_precision` decides),
    else nothing."""
    bf16 = resolve_precision(precision, device) == "bf16"
    return torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else nullcontext()


MAX_AUTO_WORKERS = 4
"""Loader workers per rank that ``num_workers = 0`` gives on CUDA at most."""


def loader_workers(num_workers: int, device: torch.device) -> int:
    """DataLoader workers of one rank: ``num_workers`` when given; for 0, none on the CPU (the
    cores train) and, on CUDA, up to :data:`MAX_AUTO_WORKERS` from the CPUs this process may use
    (shared by the node's ranks), one of them left to the training process."""
    if num_workers or device.type != "cuda":
        return num_workers
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    per_rank = cpus // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    return max(0, min(MAX_AUTO_WORKERS, per_rank - 1))


def to_device(values: list[float], device: torch.device) -> torch.Tensor:
    """``values`` as a float64 tensor on ``device``; on CUDA copied from pinned memory without
    blocking, so the host does not wait for the GPU's queue."""
    tensor = torch.tensor(values, dtype=torch.float64)
    if device.type == "cuda":
        return tensor.pin_memory().to(device, non_blocking=True)
    return tensor.to(device)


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
    before it kept). The torch generators take CPU byte tensors, wherever the state was loaded
    to; CUDA states are restored for the GPUs this process sees."""
    torch.set_rng_state(state["torch"].cpu())
    numpy_state = state["numpy"]
    if isinstance(numpy_state, dict):
        numpy_state = (numpy_state["bit_generator"], numpy_state["key"].numpy().astype(np.uint32), numpy_state["pos"],
                       numpy_state["has_gauss"], numpy_state["cached_gaussian"])
    np.random.set_state(numpy_state)
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        for index, cuda_state in enumerate(state["cuda"][:torch.cuda.device_count()]):
            torch.cuda.set_rng_state(cuda_state.cpu(), index)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2)
"""What stops a run with a checkpoint: Ctrl-C (an interruption), SIGTERM (a scheduler ending the
job) and SIGUSR2 (submitit's and SLURM's ``--signal`` warning before preemption or the time limit)."""
PREEMPTION_SIGNALS = (signal.SIGTERM, signal.SIGUSR2)
"""The stop signals after which the job is meant to be requeued rather than end."""


class StopRequest:
    """Set by a :data:`STOP_SIGNALS` signal while :func:`stop_on_signals` is active; the loop reads
    it at a step boundary, so the checkpoint it saves before leaving is consistent."""

    def __init__(self) -> None:
        self.signal: int | None = None

    def __bool__(self) -> bool:
        return self.signal is not None

    @property
    def preempted(self) -> bool:
        """Whether the request is one of :data:`PREEMPTION_SIGNALS`."""
        return self.signal in PREEMPTION_SIGNALS


@contextmanager
def stop_on_signals() -> Iterator[StopRequest]:
    """Turn :data:`STOP_SIGNALS` into a :class:`StopRequest` for the duration of the block (main
    thread only; elsewhere the request never fires); the handlers found before (submitit's, the
    CLI's) are back when it ends."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handler(signum, frame):
        request.signal = signum

    previous = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    try:
        yield request
    finally:
        for sig, old in previous.items():
            if old is not None:
                signal.signal(sig, old)
