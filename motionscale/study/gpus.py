"""GPU types: the dense peak FLOP/s and memory a study's plan assumes for its GPU jobs, and the
type of a CUDA device by its name (``bench/gpu_check.py`` reports MFU against the same table).

Peaks are NVIDIA's dense (no sparsity) figures of the SXM parts unless the name says otherwise:
bf16 and TF32 tensor cores, and plain (CUDA-core) fp32. An fp32 run gets TF32 from compute
capability 8.0 (the trainer enables it), plain fp32 below.
"""

from __future__ import annotations

from dataclasses import dataclass

from motionscale.errors import ConfigError


@dataclass(frozen=True)
class GpuType:
    """One GPU type: its peaks (FLOP/s; ``bf16`` and ``tf32`` 0 where it has no such tensor
    cores), memory (bytes) and compute capability."""

    name: str
    bf16_flops: float
    tf32_flops: float
    fp32_flops: float
    memory_bytes: int
    capability: tuple[int, int]

    @property
    def native_bf16(self) -> bool:
        """bf16 tensor cores: compute capability 8.0 or newer."""
        return self.capability >= (8, 0)

    def peak_flops(self, precision: str) -> float:
        """Dense peak FLOP/s of a run in ``precision``: ``bf16``, ``fp32`` (TF32 where the GPU has
        it, as the trainer runs fp32 there) or ``fp32-strict`` (TF32 off)."""
        if precision == "bf16":
            return self.bf16_flops
        if precision == "fp32" and self.native_bf16:
            return self.tf32_flops
        return self.fp32_flops


def _gb(value: float) -> int:
    return int(value * 10**9)


GPUS: dict[str, GpuType] = {gpu.name: gpu for gpu in (
    GpuType("h200", 989e12, 494.7e12, 66.9e12, _gb(141), (9, 0)),
    GpuType("h100", 989e12, 494.7e12, 66.9e12, _gb(80), (9, 0)),
    GpuType("h100-pcie", 756e12, 378e12, 51.2e12, _gb(80), (9, 0)),
    GpuType("a100", 312e12, 156e12, 19.5e12, _gb(80), (8, 0)),
    GpuType("a100-40gb", 312e12, 156e12, 19.5e12, _gb(40), (8, 0)),
    GpuType("l40s", 362e12, 183e12, 91.6e12, _gb(48), (8, 9)),
    GpuType("a10", 125e12, 62.5e12, 31.2e12, _gb(24), (8, 6)),
    GpuType("l4", 121e12, 60e12, 30.3e12, _gb(24), (8, 9)),
    GpuType("v100", 0.0, 0.0, 15.7e12, _gb(32), (7, 0)),
    GpuType("t4", 0.0, 0.0, 8.1e12, _gb(16), (7, 5)),
)}
"""The GPU types a spec may name (``execution.slurm_gpu``)."""

_NAME_PATTERNS = (("H200", "h200"), ("H100 PCIe", "h100-pcie"), ("H100", "h100"), ("A100-SXM4-40GB", "a100-40gb"),
                  ("A100-PCIE-40GB", "a100-40gb"), ("A100", "a100"), ("L40S", "l40s"), ("A10", "a10"), ("L4", "l4"),
                  ("V100", "v100"), ("T4", "t4"))
"""Substrings of ``torch.cuda.get_device_name`` -> type, most specific first ("A100" holds "A10")."""


def gpu_type(name: str, field: str = "execution.slurm_gpu") -> GpuType:
    """The :data:`GPUS` entry ``name``; a name not in the table is refused naming ``field``."""
    try:
        return GPUS[name]
    except KeyError:
        raise ConfigError(f"{field} must be one of {', '.join(GPUS)}, got {name!r}") from None


def gpu_for_device_name(device_name: str) -> GpuType | None:
    """The type of a CUDA device from its name (``NVIDIA H100 80GB HBM3`` -> h100); None when
    the table does not know it."""
    for pattern, name in _NAME_PATTERNS:
        if pattern.lower() in device_name.lower():
            return GPUS[name]
    return None
