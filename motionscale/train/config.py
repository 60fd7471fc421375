"""Training configuration: a plain dataclass, loadable from a TOML/JSON file, overridable by flags.

Every setting lives here; the CLI flags override the file; the resolved config is saved in the run
directory. An unknown or out-of-range setting is refused with a :class:`ConfigError` naming it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from motionscale.errors import ConfigError
from motionscale.settings import setting


SECTIONS = {
    "run": "what is trained on what budget: data, output, seed, budget, batch, fine-tune source",
    "model": "the model's shape and input convention",
    "optim": "AdamW and gradient clipping",
    "schedule": "the learning-rate warm-up (then a cosine to min_lr)",
    "inputs": "what training examples hide from the model (validation and evaluation see every input)",
    "cadence": "how often to validate, checkpoint and log",
    "runtime": "where and how it runs: device, threads, workers, compile, the numeric precision and memory "
               "(micro-batches, activation checkpointing)",
}
"""The sections of :class:`TrainConfig`: each field belongs to one (``motionscale train --help``
groups the flags by them; a config file may give them as ``[train.SECTION]`` or ``[SECTION]``
tables)."""


@dataclass(frozen=True)
class TrainConfig:
    """One compute-budgeted training run.

    The number of optimiser steps follows from the budget: examples seen ``D = budget_flops /
    train_flops_per_example`` (training FLOPs = 3 x forward, the report's convention) and
    ``steps = ceil(D / batch)``. The learning rate warms up linearly to ``peak_lr``, then follows
    a cosine to ``min_lr`` at the last planned step. Defaults are the report's: batch 512, 3000
    warm-up steps. The warm-up actually used is :func:`warmup_for`: ``warmup_steps``, capped at
    ``warmup_cap`` (10%) of ``warmup_reference_steps`` — the planned steps of the shortest run of
    the study band, set by whoever plans the band so that every run of a band warms up for the
    same number of steps — or of this run's own planned steps when that is 0.
    """

    data: str = setting("", "prepared shard directory (motionscale data prepare)", "run")
    out: str = setting("runs/run", "run directory to create", "run")
    budget_flops: float = setting(1e13, "training compute budget C in FLOPs (C = 3 x forward FLOPs x examples)", "run")
    batch: int = setting(512, "global batch size (split across ranks)", "run")
    seed: int = setting(0, "random seed (model init, shuffling)", "run")
    max_steps: int = setting(0, "stop after this many steps even if the budget allows more (0: no cap)", "run")
    init: str = setting("", "fine-tune from this finished run's weights into a route-conditioned planner "
                             "(docs/training.md#planner-fine-tune)", "run")

    layers: int = setting(2, "layers per stack L (n = m = L)", "model")
    width: int = setting(64, "hidden width d", "model")
    heads: int = setting(0, "attention heads (0: heads of size 64, see ModelConfig)", "model")
    latent_queries: int = setting(0, "compress the scene to this many latent queries (0: off)", "model")
    input_scaling: bool = setting(False, "divide every input feature by its modality's declared scale "
                                          "(docs/diagnostics.md)", "model")

    peak_lr: float = setting(2e-4, "peak learning rate after warm-up", "optim")
    min_lr: float = setting(2e-5, "learning rate at the last planned step", "optim")
    weight_decay: float = setting(0.01, "AdamW weight decay on matrices", "optim")
    beta1: float = setting(0.9, "AdamW beta1", "optim")
    beta2: float = setting(0.95, "AdamW beta2", "optim")
    grad_clip: float = setting(1.0, "clip the global gradient norm to this (0: off)", "optim")

    warmup_steps: int = setting(3000, "warm-up steps before the cap (the report's 3000)", "schedule")
    warmup_cap: float = setting(0.1, "cap the warm-up at this fraction of the reference steps (0: no cap)", "schedule")
    warmup_reference_steps: int = setting(0, "steps the cap refers to: the shortest run of the study band (0: this run's own)", "schedule")

    av_history_dropout: float = setting(0.0, "probability that a training example hides the AV's own history before "
                                             "the current step (zero and invalid in the agents input; ChauffeurNet's "
                                             "remedy for planners that copy their past motion, "
                                             "docs/training.md#dropout-of-the-avs-past-motion)", "inputs")

    eval_every: int = setting(0, "steps between validation passes (0: 5 per run)", "cadence")
    eval_batches: int = setting(0, "validation batches per pass (0: the whole split)", "cadence")
    checkpoint_every: int = setting(0, "steps between checkpoints (0: 10 per run)", "cadence")
    checkpoint_every_s: float = setting(900.0, "also checkpoint when this many seconds passed since the last one (0: off)", "cadence")
    log_every: int = setting(10, "steps between metric lines", "cadence")

    num_workers: int = setting(0, "DataLoader worker processes (0: by device: none on CPU; on CUDA up to 4 per "
                                   "rank, from the CPUs this process may use)", "runtime")
    device: str = setting("auto", "auto, cpu or cuda", "runtime")
    precision: str = setting("auto", "auto (bf16 autocast on a GPU with native bf16, compute capability >= 8.0; "
                                     "fp32 elsewhere), fp32 or bf16; config.json keeps the resolved one", "runtime")
    compile: bool = setting(False, "torch.compile the model", "runtime")
    threads: int = setting(0, "torch CPU threads (0: torch's default)", "runtime")
    micro_batch: int = setting(0, "examples per forward/backward on each rank; the rank's share of the batch is "
                                  "accumulated over micro-batches of this size (0: the whole share at once)", "runtime")
    activation_checkpointing: bool = setting(False, "recompute each layer's activations in the backward pass "
                                                    "instead of storing them", "runtime")

    def __post_init__(self) -> None:
        positive = ("layers", "width", "batch", "log_every")
        non_negative = ("heads", "latent_queries", "warmup_steps", "warmup_reference_steps", "eval_every", "eval_batches",
                        "checkpoint_every", "num_workers", "threads", "max_steps", "seed", "micro_batch")
        for name in positive + non_negative:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"train.{name} must be an integer, got {value!r}")
            if value < (1 if name in positive else 0):
                raise ConfigError(f"train.{name} must be {'>= 1' if name in positive else '>= 0'}, got {value}")
        for name in ("budget_flops", "peak_lr", "min_lr", "weight_decay", "grad_clip", "beta1", "beta2", "warmup_cap",
                     "checkpoint_every_s", "av_history_dropout"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"train.{name} must be a finite number, got {value!r}")
        if self.budget_flops <= 0:
            raise ConfigError(f"train.budget_flops must be > 0, got {self.budget_flops}")
        if not 0 < self.min_lr <= self.peak_lr:
            raise ConfigError(f"train.min_lr ({self.min_lr}) must be in (0, peak_lr = {self.peak_lr}]")
        if not 0 <= self.warmup_cap < 1:
            raise ConfigError(f"train.warmup_cap must be in [0, 1) (0: no cap), got {self.warmup_cap}")
        if not 0 <= self.av_history_dropout <= 1:
            raise ConfigError(f"train.av_history_dropout must be a probability in [0, 1], got {self.av_history_dropout}")
        if self.checkpoint_every_s < 0:
            raise ConfigError(f"train.checkpoint_every_s must be >= 0 (0: by steps only), got {self.checkpoint_every_s}")
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ConfigError("train.weight_decay and train.grad_clip must be >= 0")
        if not (0 <= self.beta1 < 1 and 0 <= self.beta2 < 1):
            raise ConfigError("train.beta1 and train.beta2 must be in [0, 1)")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"train.device must be auto, cpu or cuda, got {self.device!r}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ConfigError(f"train.precision must be auto, fp32 or bf16, got {self.precision!r}")
        if self.micro_batch and self.batch % self.micro_batch:
            # The per-rank share is checked when the world size is known (micro_batch_size).
            raise ConfigError(f"train.micro_batch {self.micro_batch} must divide train.batch {self.batch}")
        if not isinstance(self.activation_checkpointing, bool):
            raise ConfigError(f"train.activation_checkpointing must be true or false, got "
                              f"{self.activation_checkpointing!r}")

    def to_dict(self) -> dict[str, Any]:
        """All settings as a JSON-serialisable dict."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> "TrainConfig":
        """A copy with ``changes`` applied (validated; unknown names refused)."""
        return from_dict({**self.to_dict(), **changes})


def from_dict(values: dict[str, Any], source: str = "config") -> TrainConfig:
    """Build a config from a dict, refusing unknown settings by name."""
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    coerced = {}
    for name, value in values.items():
        # TOML/JSON write 1e13 as a float and 3 as an int: accept ints for float settings.
        if fields[name].type == "float" and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        coerced[name] = value
    return TrainConfig(**coerced)


def micro_batch_size(config: TrainConfig, world_size: int) -> int:
    """Examples per forward/backward on each of ``world_size`` ranks: ``micro_batch``, or the
    rank's whole share (``batch / world_size``) when it is 0; refused unless it divides the share."""
    if config.batch % world_size:
        raise ConfigError(f"train.batch {config.batch} is not divisible by the {world_size} ranks")
    share = config.batch // world_size
    if config.micro_batch and share % config.micro_batch:
        raise ConfigError(f"train.micro_batch {config.micro_batch} must divide each rank's share of the batch "
                          f"({config.batch} / {world_size} ranks = {share})")
    return config.micro_batch or share


def section_of(name: str) -> str:
    """The :data:`SECTIONS` entry a TrainConfig field belongs to."""
    return next(f.metadata["section"] for f in dataclasses.fields(TrainConfig) if f.name == name)


def flatten_sections(values: dict[str, Any], source: str) -> dict[str, Any]:
    """Settings given flat, by section (``{"optim": {"peak_lr": ...}}``) or both, as one flat dict;
    a setting under the wrong section, or given twice, is refused by name."""
    flat: dict[str, Any] = {}
    for key, value in values.items():
        if key in SECTIONS and isinstance(value, dict):
            for name, setting in value.items():
                known = any(f.name == name for f in dataclasses.fields(TrainConfig))
                if known and section_of(name) != key:
                    raise ConfigError(f"{source}: {key}.{name}: {name} belongs to the [{section_of(name)}] section")
                if name in flat:
                    raise ConfigError(f"{source}: {name} is given twice")
                flat[name] = setting
        else:
            if key in flat:
                raise ConfigError(f"{source}: {key} is given twice")
            flat[key] = value
    return flat


def load_config_file(path: str | os.PathLike) -> dict[str, Any]:
    """Settings from a ``.toml`` or ``.json`` file: flat, or in :data:`SECTIONS` tables (``[optim]``,
    ``[train.optim]``); a ``[train]`` table in TOML is also accepted."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror or exc}") from None
    try:
        if path.suffix == ".toml":
            values = tomllib.loads(text.decode())
            values = values.get("train", values)
        else:
            values = json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid {path.suffix.lstrip('.') or 'JSON'}: {exc}") from None
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: expected a table of settings")
    return flatten_sections(values, str(path))


WARMUP_RULE = ("min(warmup_steps, floor(warmup_cap x R)), R = warmup_reference_steps (the shortest run of the "
               "band) or, when 0, the run's own planned steps; at least 1 step, and never the whole run")


def warmup_for(config: TrainConfig, total_steps: int) -> int:
    """Warm-up steps actually used (:data:`WARMUP_RULE`): with the defaults, the report's 3000
    steps for runs of 30,000 steps or more, 10% of the planned steps below that."""
    warmup = config.warmup_steps
    if config.warmup_cap:
        reference = config.warmup_reference_steps or total_steps
        warmup = min(warmup, int(config.warmup_cap * reference))
    return max(1, min(warmup, total_steps - 1)) if total_steps > 1 else 1
