"""The compute-budgeted training loop, from one CPU process to many GPUs under torchrun.

A run is planned from its budget: ``examples = budget_flops / train_flops_per_example`` (3 x the
Appendix A forward FLOPs) and ``steps = ceil(examples / batch)``. The run directory holds

    config.json      the resolved TrainConfig (and the example/model configs it implies)
    metrics.jsonl    one JSON object per logged step / evaluation (source of truth for curves)
    tb/              TensorBoard event files with the same scalars
    checkpoint.pt    the last good checkpoint (written atomically)
    summary.json     written at the end

Resuming (``train(..., resume=True)``) restores model, optimiser, step, loader position and RNG
state and drops metric lines past the checkpoint, so a run killed at any moment and resumed logs
the same loss curve as one that was never interrupted (bitwise on CPU with fixed threads).
Under ``torchrun`` the global batch is split across ranks (gloo on CPU, NCCL on GPU); losses are
summed over valid tokens and all-reduced before dividing, so K ranks compute what one would.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from motionscale.errors import ConfigError, MotionscaleError
from motionscale.io import atomic_write
from motionscale.model.accounting import TRAIN_FLOPS_MULTIPLIER, count_parameters, forward_flops_formula, params_formula
from motionscale.model.config import ModalitySpec, ModelConfig
from motionscale.model.motionlm import MotionLM
from motionscale.data.scene import AGENT_GROUPS
from motionscale.model.inputs import batch_loss_sums, model_config_for, modality_names, to_model_batch
from motionscale.train.config import WARMUP_RULE, TrainConfig, from_dict, warmup_for
from motionscale.train.events import EventWriter
from motionscale.train.schedule import learning_rate


class TrainingDiverged(MotionscaleError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


@dataclass(frozen=True)
class Plan:
    """How a budget turns into optimiser steps."""

    train_flops_per_example: int
    examples: int
    steps: int
    warmup_steps: int


def plan_run(config: TrainConfig, model_config: ModelConfig) -> Plan:
    """Steps, examples and warm-up implied by the budget for this model and batch."""
    forward = forward_flops_formula(model_config.layers, model_config.layers, model_config.width,
                                    model_config.scene_tokens, model_config.decoder_tokens)
    per_example = TRAIN_FLOPS_MULTIPLIER * forward
    steps = max(1, math.ceil(config.budget_flops / per_example / config.batch))
    if config.max_steps:
        steps = min(steps, config.max_steps)
    return Plan(per_example, steps * config.batch, steps, warmup_for(config, steps))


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


def setup_distributed(config: TrainConfig) -> Distributed:
    """Join the torchrun job if there is one and pick the device (CUDA when available)."""
    want_cuda = config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available())
    if config.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device is cuda but no CUDA device is available")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if want_cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if want_cuda else "gloo")
    return Distributed(rank, world, device)


def _all_reduce(tensor: torch.Tensor, dist_info: Distributed) -> torch.Tensor:
    if dist_info.world_size > 1:
        dist.all_reduce(tensor)
    return tensor


def _rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _optimizer(model: MotionLM, config: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the model's own weight-decay groups (:meth:`MotionLM.parameter_groups`)."""
    return torch.optim.AdamW(model.parameter_groups(config.weight_decay), lr=config.peak_lr,
                             betas=(config.beta1, config.beta2))


class RunDirectory:
    """Paths and atomic writers of one run directory."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.config = self.root / "config.json"
        self.metrics = self.root / "metrics.jsonl"
        self.checkpoint = self.root / "checkpoint.pt"
        self.summary = self.root / "summary.json"
        self.tensorboard = self.root / "tb"

    def write_json(self, path: Path, value: Any) -> None:
        """Write ``value`` as indented JSON, atomically."""
        with atomic_write(path, "w") as handle:
            json.dump(value, handle, indent=2)
            handle.write("\n")

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        """Write the checkpoint atomically: a kill mid-write leaves the previous one intact."""
        with atomic_write(self.checkpoint, "wb") as handle:
            torch.save(state, handle)

    def truncate_metrics(self, last_step: int) -> None:
        """Drop metric lines logged after ``last_step`` (written by a run killed past its checkpoint)."""
        if not self.metrics.exists():
            return
        kept = []
        for line in self.metrics.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                break  # a line cut short by the kill: everything after it is lost anyway
            if record.get("step", 0) <= last_step:
                kept.append(line)
        with atomic_write(self.metrics, "w") as handle:
            handle.write("".join(k + "\n" for k in kept))


class MetricsLog:
    """Appends JSON lines and TensorBoard scalars (rank 0 only)."""

    def __init__(self, run: RunDirectory) -> None:
        self._file = open(run.metrics, "a")
        self._events = EventWriter(run.tensorboard)

    def log(self, record: dict[str, Any]) -> None:
        """Write one record (must hold ``step``)."""
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        scalars = {k: v for k, v in record.items() if isinstance(v, (int, float)) and k != "step"}
        self._events.scalars(record["step"], scalars)

    def close(self) -> None:
        """Close both files."""
        self._file.close()
        self._events.close()


def _mean_losses(sums: dict[str, torch.Tensor], prefix: str) -> dict[str, float]:
    out = {}
    for name, (total, count) in sums.items():
        key = f"{prefix}_loss" if name == "all" else f"{prefix}_loss_{name}"
        out[key] = float(total / count) if count > 0 else float("nan")
    return out


def _autocast(config: TrainConfig, device: torch.device):
    bf16 = config.precision == "bf16" or (config.precision == "auto" and device.type == "cuda")
    return torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else nullcontext()


@torch.no_grad()
def evaluate(model: torch.nn.Module, loader, modalities: list[str], config: TrainConfig,
             dist_info: Distributed) -> dict[str, float]:
    """Held-out loss over the loader's batches (all of them, or ``eval_batches``), per type too."""
    model.eval()
    totals = {name: torch.zeros(2, dtype=torch.float64, device=dist_info.device) for name in ("all", *AGENT_GROUPS)}
    for i, raw in enumerate(loader):
        if config.eval_batches and i >= config.eval_batches:
            break
        batch = to_model_batch(raw, modalities, dist_info.device)
        with _autocast(config, dist_info.device):
            logits = model(batch.scene, batch.agents, batch.tokens)
        for name, value in batch_loss_sums(logits, batch).items():
            totals[name] += value.double()
    for value in totals.values():
        _all_reduce(value, dist_info)
    model.train()
    return _mean_losses(totals, "val")


def train(config: TrainConfig, *, resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) one training run; returns the summary written to ``summary.json``."""
    from motionscale.shards import open_shards
    from motionscale.shards.loader import ShardLoader

    started = time.perf_counter()
    dist_info = setup_distributed(config)
    if config.threads:
        torch.set_num_threads(config.threads)
    run = RunDirectory(config.out)
    if dist_info.world_size > 1 and config.batch % dist_info.world_size:
        raise ConfigError(f"train.batch {config.batch} is not divisible by the {dist_info.world_size} ranks")
    local_batch = config.batch // dist_info.world_size

    shards = open_shards(config.data)
    example = shards.get(0)
    modalities = modality_names(example)
    model_config = model_config_for(example, vocab_size=shards.config.tokens.vocab_size, layers=config.layers,
                                    width=config.width, heads=config.heads, latent_queries=config.latent_queries)
    plan = plan_run(config, model_config)

    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    model = MotionLM(model_config).to(dist_info.device)
    optimizer = _optimizer(model, config)
    train_loader = ShardLoader(shards, split="train", batch_size=local_batch, seed=config.seed, rank=dist_info.rank,
                               world_size=dist_info.world_size, num_workers=config.num_workers, infinite=True)
    # Validation sees every example once: the last global batch is padded, the padding weighted out.
    val_loader = ShardLoader(shards, split="validation", batch_size=local_batch, seed=config.seed, rank=dist_info.rank,
                             world_size=dist_info.world_size, num_workers=config.num_workers, shuffle=False,
                             remainder="pad")

    step = 0
    wall_before = 0.0  # wall time of earlier (interrupted) attempts of this run
    if resume:
        if not run.checkpoint.exists():
            raise MotionscaleError(f"{run.root}: no checkpoint to resume from")
        state = torch.load(run.checkpoint, map_location=dist_info.device, weights_only=False)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        train_loader.load_state_dict(state["loader"])
        _set_rng_state(state["rng"])
        step = state["step"]
        wall_before = state["wall_time_s"]
        if dist_info.is_main:
            run.truncate_metrics(step)
    elif dist_info.is_main:
        if run.checkpoint.exists():
            raise MotionscaleError(f"{run.root} already holds a run; use --resume to continue it or pick another --out")
        run.root.mkdir(parents=True, exist_ok=True)
        run.write_json(run.config, {"train": config.to_dict(), "examples": shards.manifest["config"],
                                    "examples_config_hash": shards.config_hash,
                                    "model": dataclasses.asdict(model_config), "plan": plan.__dict__})
    if dist_info.world_size > 1:
        dist.barrier()

    net: torch.nn.Module = model
    if dist_info.world_size > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dist_info.device.index] if dist_info.device.type == "cuda" else None)
    if config.compile:
        net = torch.compile(net)

    log = MetricsLog(run) if dist_info.is_main else None
    eval_every = config.eval_every or max(1, plan.steps // 5)
    checkpoint_every = config.checkpoint_every or max(1, plan.steps // 10)
    bar = None
    if dist_info.is_main and progress:
        from tqdm import tqdm
        bar = tqdm(total=plan.steps, initial=step, unit="step", dynamic_ncols=True, desc="train")

    def checkpoint() -> None:
        if dist_info.is_main:
            run.save_checkpoint({"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
                                 "loader": train_loader.state_dict(), "rng": _rng_state(), "plan": plan.__dict__,
                                 "wall_time_s": wall_before + time.perf_counter() - started})

    window = {name: torch.zeros(2, dtype=torch.float64, device=dist_info.device) for name in ("all", *AGENT_GROUPS)}
    window_started, window_examples = time.perf_counter(), 0
    last_train: dict[str, float] = {}
    last_val: dict[str, float] = {}
    batches = iter(train_loader)
    net.train()
    while step < plan.steps:
        lr = learning_rate(step, plan.steps, plan.warmup_steps, config.peak_lr, config.min_lr)
        for group in optimizer.param_groups:
            group["lr"] = lr
        batch = to_model_batch(next(batches), modalities, dist_info.device)
        with _autocast(config, dist_info.device):
            logits = net(batch.scene, batch.agents, batch.tokens)
        sums = batch_loss_sums(logits, batch)
        global_count = _all_reduce(sums["all"][1].detach().clone(), dist_info).clamp_min(1.0)
        # Sum over this rank's tokens / global tokens, times world size: DDP's gradient average
        # then equals the gradient of the global mean, however the batch is split.
        loss = sums["all"][0] * dist_info.world_size / global_count
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip) if config.grad_clip else None
        reduced = {name: _all_reduce(v.detach().double(), dist_info) for name, v in sums.items()}
        if not torch.isfinite(reduced["all"][0]):
            if log is not None:
                log.close()
            raise TrainingDiverged(
                f"loss is {float(reduced['all'][0])} at step {step}; stopped. The last good checkpoint is kept in "
                f"{run.checkpoint} (resume it with a lower peak_lr or a smaller batch)")
        optimizer.step()
        step += 1
        window_examples += config.batch
        for name, value in reduced.items():
            window[name] += value
        if step % config.log_every == 0 or step == plan.steps:
            elapsed = time.perf_counter() - window_started
            last_train = _mean_losses(window, "train")
            record = {"step": step, "examples": step * config.batch, "flops": step * config.batch * plan.train_flops_per_example,
                      "lr": lr, **last_train, "examples_per_s": window_examples / max(elapsed, 1e-9)}
            if grad_norm is not None:
                record["grad_norm"] = float(grad_norm)
            if log is not None:
                log.log(record)
            if bar is not None:
                bar.set_postfix(loss=f"{last_train['train_loss']:.3f}", ex_s=f"{record['examples_per_s']:.0f}")
            window = {name: torch.zeros_like(v) for name, v in window.items()}
            window_started, window_examples = time.perf_counter(), 0
        if step % eval_every == 0 or step == plan.steps:
            last_val = evaluate(net, val_loader, modalities, config, dist_info)
            if log is not None:
                log.log({"step": step, "examples": step * config.batch, **last_val})
        if step % checkpoint_every == 0 or step == plan.steps:
            checkpoint()
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()

    counted = count_parameters(model)
    wall = wall_before + time.perf_counter() - started
    unique = int(shards.split("train").size)
    summary = {
        "params": params_formula(model_config.layers, model_config.layers, model_config.width),
        "params_counted_non_embedding": counted["non_embedding"], "params_total": counted["total"],
        "layers": model_config.layers, "width": model_config.width,
        "budget_flops": config.budget_flops, "steps": plan.steps, "batch": config.batch,
        "examples_seen": plan.steps * config.batch,
        "unique_train_examples": unique,
        "epochs": plan.steps * config.batch / unique if unique else None,
        "warmup_steps": plan.warmup_steps, "warmup_rule": WARMUP_RULE,
        "forward_flops_per_example": plan.train_flops_per_example // TRAIN_FLOPS_MULTIPLIER,
        "scene_tokens": model_config.scene_tokens, "decoder_tokens": model_config.decoder_tokens,
        "flops_spent": plan.steps * config.batch * plan.train_flops_per_example,
        "train_flops_per_example": plan.train_flops_per_example,
        "flops_convention": "C = 3 x forward FLOPs per example (Appendix A) x examples seen",
        **last_train, **last_val,
        "wall_time_s": wall, "world_size": dist_info.world_size, "device": str(dist_info.device),
        "examples_per_s": plan.steps * config.batch / wall,
    }
    if dist_info.is_main:
        run.write_json(run.summary, summary)
        log.close()
    return summary


def _saved_config(run_dir: str | os.PathLike) -> dict[str, Any]:
    path = RunDirectory(run_dir).config
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise MotionscaleError(f"{path}: cannot read the run's config: {exc}") from None


def load_run_config(run_dir: str | os.PathLike) -> TrainConfig:
    """The TrainConfig saved in a run directory."""
    return from_dict(_saved_config(run_dir)["train"], source=str(RunDirectory(run_dir).config))


def load_trained_model(run_dir: str | os.PathLike, device: str | torch.device = "cpu"):
    """``(model, example_config)`` of a run's last checkpoint, the model in eval mode."""
    from motionscale.shards.store import config_from_dict

    run = RunDirectory(run_dir)
    saved = _saved_config(run_dir)
    model_fields = dict(saved["model"])
    model_fields["modalities"] = {name: ModalitySpec(**spec) for name, spec in model_fields["modalities"].items()}
    try:
        model = MotionLM(ModelConfig(**model_fields))
    except TypeError as exc:
        raise MotionscaleError(f"{run.config}: the model settings are not this version's ({exc})") from None
    if not run.checkpoint.exists():
        raise MotionscaleError(f"{run.root}: no checkpoint")
    state = torch.load(run.checkpoint, map_location=device, weights_only=False)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise MotionscaleError(f"{run.checkpoint}: the weights do not fit the model of {run.config} (a run made by an "
                               f"older motionscale, or an edited config): {first}") from None
    return model.to(device).eval(), config_from_dict(saved["examples"])
