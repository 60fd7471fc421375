"""The compute-budgeted training loop, from one CPU process to many GPUs under torchrun.

A run is planned from its budget: ``examples = budget_flops / train_flops_per_example`` (3 x the
Appendix A forward FLOPs) and ``steps = ceil(examples / batch)``. The loop is made of the parts in
:mod:`~motionscale.train.step` (one step, validation, the loss window, cadences),
:mod:`~motionscale.train.checkpoint` (the run directory and its checkpoint) and
:mod:`~motionscale.train.runtime` (device, torchrun job, precision, RNG, stop requests).

Guarantees (docs/training.md): one process at a time trains a run directory (a lock; a second
one exits naming the holder); resuming restores model, optimiser, step, loader position, RNG state
and the loss window and drops metric lines past the checkpoint, so a run killed at any moment and
resumed writes the same metrics.jsonl as one never interrupted (bitwise on CPU with fixed threads,
the throughput field aside); resuming a finished run changes nothing; SIGINT, SIGTERM and SIGUSR2
save a checkpoint at the next sync point before leaving (SIGTERM / SIGUSR2 as :class:`Preempted`);
settings changed after the start are refused by name, and so are shards other than those the run
trained on. Under ``torchrun`` the global batch is split across ranks (gloo on CPU, NCCL on GPU);
losses are summed over valid tokens and all-reduced before dividing, so K ranks compute what one
would, and a run may resume on another number of ranks.

Sync points. A step reads nothing back from the device (:mod:`~motionscale.train.step`); the
loop reads the loss sums, the finiteness of the loss and the stop flags at the steps where it
logs, validates or checkpoints (at least every ``log_every`` steps), the same steps on every rank.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import signal
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from motionscale.errors import ConfigError, MotionscaleError
from motionscale.io import exclusive_lock, read_json, write_json
from motionscale.model.accounting import (TRAIN_FLOPS_MULTIPLIER, check_memory, count_parameters, forward_flops_formula,
                                          params_formula)
from motionscale.model.config import ModelConfig
from motionscale.model.inputs import ModelBatch, drop_av_history, model_config_for, modality_names, to_model_batch
from motionscale.model.motionlm import MotionLM
from motionscale.shards.store import METRES_PER_MILE, target_metres
from motionscale.train.checkpoint import MetricsLog, RunDirectory, check_data, data_record, run_settings
from motionscale.train.config import WARMUP_RULE, TrainConfig, micro_batch_size, warmup_for
from motionscale.train.runtime import (EMULATED_BF16, Distributed, cpu_bf16_hardware, loader_workers,
                                       resolve_precision, rng_state, set_rng_state, setup_distributed,
                                       stop_on_signals, to_device)
from motionscale.train.schedule import learning_rate
from motionscale.train.step import (Divergence, Every, LossWindow, adamw, checkpoint_activations, history_drops,
                                    micro_batches, train_step, validation_loss)

MAX_PLANNED_STEPS = 100_000_000
"""A budget that plans more optimiser steps than this is refused as a typo (1e8 steps of the
report's batch 512 is 5e10 examples)."""


class TrainingDiverged(MotionscaleError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


class Preempted(SystemExit):
    """The run stopped on SIGTERM or SIGUSR2 (a scheduler ending the job, or submitit's warning
    before preemption or the time limit) after saving the checkpoint of ``step`` in ``run``: to be
    requeued and resumed, not a failure. A :class:`SystemExit` with status 128 + ``signal``
    (143, 140), so ``motionscale train`` exits with it and ``except Exception`` does not catch
    it; a scheduler's job catches ``Preempted`` to requeue the run."""

    def __init__(self, signum: int, step: int, run: str) -> None:
        super().__init__(128 + signum)
        self.signal, self.step, self.run = signum, step, run


HOST_VALUES = ("interrupt", "preempt", "checkpoint_overdue", "metres_demonstrated", "metres_observed")
"""What each step adds, from the host, to its one all-reduce (:func:`~motionscale.train.step.train_step`):
the ranks that got SIGINT, that got SIGTERM / SIGUSR2, whose checkpoint interval has passed, and
the metres travelled by the modeled targets of the rank's examples."""


@dataclass(frozen=True)
class Plan:
    """How a budget turns into optimiser steps."""

    train_flops_per_example: int
    examples: int
    steps: int
    warmup_steps: int


def plan_run(config: TrainConfig, model_config: ModelConfig) -> Plan:
    """Steps, examples and warm-up implied by the budget for this model and batch; a budget
    below half a step or above :data:`MAX_PLANNED_STEPS` steps is refused."""
    forward = forward_flops_formula(model_config.layers, model_config.layers, model_config.width,
                                    model_config.scene_tokens, model_config.decoder_tokens)
    per_example = TRAIN_FLOPS_MULTIPLIER * forward
    exact = config.budget_flops / per_example / config.batch
    if exact < 0.5:
        raise ConfigError(f"train.budget_flops {config.budget_flops:.3g} is less than half of one step (batch "
                          f"{config.batch} x {per_example:.3g} FLOPs per example = {per_example * config.batch:.3g})")
    if exact > MAX_PLANNED_STEPS:
        raise ConfigError(f"train.budget_flops {config.budget_flops:.3g} plans {exact:.3g} steps of batch {config.batch}, "
                          f"more than {MAX_PLANNED_STEPS:.0e}: lower the budget or raise the batch")
    steps = max(1, math.ceil(exact))
    if config.max_steps:
        steps = min(steps, config.max_steps)
    return Plan(per_example, steps * config.batch, steps, warmup_for(config, steps))


def train(config: TrainConfig, *, resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) one training run; returns the summary written to ``summary.json``."""
    dist_info = setup_distributed(config.device)
    run = RunDirectory(config.out)
    with exclusive_lock(run.root, "run directory") if dist_info.is_main else nullcontext():
        return _Run(config, run, dist_info, resume).train(progress)


class _Run:
    """The state of one training attempt: model, optimiser, loaders, counters."""

    def __init__(self, config: TrainConfig, run: RunDirectory, dist_info: Distributed, resume: bool) -> None:
        from motionscale.shards import open_shards
        from motionscale.shards.loader import ShardLoader

        self.started = time.perf_counter()
        given = config.data
        # Resolved once: config.json names shards that a resume finds from any working directory.
        config = config.replace(data=os.path.abspath(config.data)) if config.data else config
        self.config, self.run, self.dist = config, run, dist_info
        if config.threads:
            torch.set_num_threads(config.threads)
        local_batch = config.batch // dist_info.world_size
        self.micro = micro_batch_size(config, dist_info.world_size)
        config = self._settle_precision(config, resume)
        self.config = config
        self.shards = open_shards(config.data)
        if config.init:
            from motionscale.train.finetune import check_planner_examples

            check_planner_examples(self.shards.config, config.data)
        if config.av_history_dropout and not self.shards.config.include_av:
            raise ConfigError(f"train.av_history_dropout {config.av_history_dropout}: the examples in {config.data} "
                              "do not model the AV (examples.include_av false), so there is no AV history to drop")
        self.unique = int(self.shards.split("train").size)
        if self.unique == 0:
            raise MotionscaleError(f"{config.data}: the training split has no examples")
        example = self.shards.get(0)
        self.modalities = modality_names(example)
        self.model_config = model_config_for(example, vocab_size=self.shards.config.tokens.vocab_size,
                                             layers=config.layers, width=config.width, heads=config.heads,
                                             latent_queries=config.latent_queries, input_scaling=config.input_scaling)
        self.plan = plan_run(config, self.model_config)
        # Refused by its estimate before anything is allocated, not by the kernel's OOM killer mid-build.
        check_memory(self.model_config, batch=self.micro, training=True, device=dist_info.device,
                     bf16=self.precision == "bf16", what="train")
        self.saved = {"train": config.to_dict(), "examples": self.shards.manifest["config"],
                      "examples_config_hash": self.shards.config_hash,
                      "model": dataclasses.asdict(self.model_config), "plan": self.plan.__dict__}
        self.saved["data"] = data_record(self.shards, given)

        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        random.seed(config.seed)
        self.model = MotionLM(self.model_config).to(dist_info.device)
        if config.activation_checkpointing:
            checkpoint_activations(self.model)
        self.optimizer = adamw(self.model, lr=config.peak_lr, weight_decay=config.weight_decay,
                               betas=(config.beta1, config.beta2))
        # On CUDA the batches are gathered by worker processes into pinned memory while the GPU trains.
        workers, pinned = loader_workers(config.num_workers, dist_info.device), dist_info.device.type == "cuda"
        self.train_loader = ShardLoader(self.shards, split="train", batch_size=local_batch, seed=config.seed,
                                        rank=dist_info.rank, world_size=dist_info.world_size,
                                        num_workers=workers, infinite=True, pin_memory=pinned)
        # Validation sees every example once: the last global batch is padded, the padding weighted out.
        self.val_loader = ShardLoader(self.shards, split="validation", batch_size=self.micro, seed=config.seed,
                                      rank=dist_info.rank, world_size=dist_info.world_size,
                                      num_workers=workers, shuffle=False, remainder="pad", pin_memory=pinned)
        self.step, self.wall_before, self.finished_before = 0, 0.0, False
        self.checkpoint_step: int | None = None  # the step of the checkpoint on disk
        self.window = LossWindow(dist_info.device)
        # Metres travelled by the modeled targets of the examples seen (all ranks'), on the device:
        # demonstrated (the AV's own driving) and observed (everyone else's), for transfer studies.
        self.metres = torch.zeros(2, dtype=torch.float64, device=dist_info.device)
        self.last_train: dict[str, float] = {}
        self.last_val: dict[str, float] = {}
        self.init_val: dict[str, float] = {}  # a fine-tune's validation loss before its first step
        if config.init and not resume:
            self._load_init()
        if resume:
            self._restore()
        elif dist_info.is_main:
            if run.checkpoint.exists() or run.summary.exists():
                raise MotionscaleError(f"{run.root} already holds a run; use --resume to continue it or pick another --out")
            run.root.mkdir(parents=True, exist_ok=True)
            write_json(run.config, self.saved)

    def _settle_precision(self, config: TrainConfig, resume: bool) -> TrainConfig:
        """Set ``self.precision`` (fp32 or bf16) and return ``config`` with it as the run keeps
        it: a new run saves the resolved precision in config.json; a resumed run keeps the one it
        started with (``auto`` given on resume means that one), saying so where ``auto`` would
        choose another here, refusing bf16 where the GPU lacks it (:func:`resolve_precision`) and
        warning of it on a CPU without bf16 hardware (:data:`EMULATED_BF16`)."""
        device = self.dist.device
        if resume and config.precision == "auto" and self.run.config.exists():
            config = config.replace(precision=self.run.saved_config()["train"].get("precision", "auto"))
        self.precision = resolve_precision(config.precision, device)
        if self.precision == "bf16" and device.type == "cpu" and not cpu_bf16_hardware() and self.dist.is_main:
            print(f"motionscale: warning: {EMULATED_BF16}", file=sys.stderr)
        if not resume:
            return config.replace(precision=self.precision)
        here = resolve_precision("auto", device)
        if here != self.precision and self.dist.is_main:
            print(f"motionscale: note: the run keeps its precision {self.precision} ({config.precision} when it "
                  f"started); auto would choose {here} on {device}", file=sys.stderr)
        return config

    def _load_init(self) -> None:
        """Fill the model from the init run (:mod:`motionscale.train.finetune`) and note it in config.json."""
        from motionscale.shards.store import config_from_dict
        from motionscale.train import finetune
        from motionscale.train.checkpoint import model_config_from_saved

        init = RunDirectory(self.config.init)
        saved = init.saved_config()
        init_model = model_config_from_saved(saved, init.config)
        finetune.check_compatible(self.config, self.config.init, config_from_dict(saved["examples"]), self.shards.config,
                                  init_model, self.model_config)
        report = finetune.load_init_weights(self.model, init.load_checkpoint(self.dist.device)["model"],
                                            list(init_model.modalities), list(self.model_config.modalities))
        self.saved["init"] = finetune.init_record(self.config.init, report)
        if self.dist.is_main:
            finetune.print_report(self.config.init, report)

    # -- checkpoint -----------------------------------------------------------------------
    def _restore(self) -> None:
        from motionscale.train.checkpoint import check_settings

        # On the CPU: the RNG states stay there, the model and optimiser state go to the device
        # as they are loaded into it.
        state = self.run.load_checkpoint("cpu")
        # The data and sizes as found now must also be those the checkpoint was trained with.
        check_settings(state["settings"], run_settings(self.saved), self.run.config)
        warning = check_data(state.get("data"), self.saved["data"], self.run)
        if warning and self.dist.is_main:
            print(f"motionscale: warning: {warning}", file=sys.stderr)
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.train_loader.load_state_dict(state["loader"])
        set_rng_state(state["rng"])
        self.window.load_state_dict(state["window"])
        self.metres = torch.tensor([state["metres"]["demonstrated"], state["metres"]["observed"]],
                                   dtype=torch.float64, device=self.dist.device)
        self.step, self.wall_before = int(state["step"]), float(state["wall_time_s"])
        self.checkpoint_step = self.step
        self.finished_before = self.step >= self.plan.steps
        self.last_train, self.last_val = dict(state["last_train"]), dict(state["last_val"])
        self.init_val = dict(state.get("init_val", {}))
        if self.config.init:
            self.saved["init"] = self.run.saved_config()["init"]
        if self.dist.is_main and self.step < self.plan.steps:
            self.run.truncate_metrics(self.step)

    def _checkpoint(self) -> None:
        """Save the state of ``self.step`` (rank 0 writes); only called once the sync point found
        every step up to it finite."""
        if self.dist.is_main:
            demonstrated, observed = self.metres.tolist()
            self.run.save_checkpoint({
                "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(), "step": self.step,
                "loader": self.train_loader.state_dict(), "rng": rng_state(), "plan": self.plan.__dict__,
                "window": self.window.state_dict(), "metres": {"demonstrated": demonstrated, "observed": observed},
                "last_train": self.last_train, "last_val": self.last_val,
                "settings": run_settings(self.saved), "data": self.saved["data"], "wall_time_s": self._wall(),
                "init_val": self.init_val})
        self.checkpoint_step = self.step
        self.last_checkpoint = time.perf_counter()

    def _kept_checkpoint(self) -> str:
        """What a diverged run leaves: the checkpoint file and its step, or that there is none."""
        if self.checkpoint_step is None or not self.run.checkpoint.exists():
            return (f"No checkpoint was written; {self.run.root} cannot be resumed: start a new run with a lower "
                    "peak_lr or a smaller batch")
        return (f"The last good checkpoint, of step {self.checkpoint_step}, is kept in {self.run.checkpoint}; resuming "
                "it repeats the same steps: start a new run with a lower peak_lr or a smaller batch")

    @staticmethod
    def _metres(raw: dict) -> list[float]:
        """Metres travelled by the modeled targets of a loader batch: the AV's, everyone else's."""
        metres = target_metres(raw)
        if "example_index" in raw:
            metres = metres[np.asarray(raw["example_index"]) >= 0]
        return [float(metres[:, 0].sum()), float(metres[:, 1].sum())]

    def _drop_av_history(self, pieces: list[ModelBatch]) -> list[ModelBatch]:
        """This rank's micro-batches of the step with the AV's history hidden in the examples
        :func:`history_drops` picks from the global batch (validation never comes here)."""
        config, rank = self.config, self.dist.rank
        local = config.batch // self.dist.world_size
        drops = history_drops(config.seed, self.step, config.batch, config.av_history_dropout)
        mine = to_device(drops[rank * local:(rank + 1) * local].astype(float).tolist(), self.dist.device) > 0
        return [drop_av_history(piece, part, self.model_config.agent_modality)
                for piece, part in zip(pieces, mine.split(self.micro))]

    def _wall(self) -> float:
        return self.wall_before + time.perf_counter() - self.started

    # -- the loop -------------------------------------------------------------------------
    def train(self, progress: bool) -> dict[str, Any]:
        """Train to the planned step (nothing to do for a finished run) and write the summary."""
        config, plan, run = self.config, self.plan, self.run
        if self.step >= plan.steps and run.summary.exists():
            return read_json(run.summary, "the run's summary")  # finished: leave it as it is
        net: torch.nn.Module = self.model
        if self.dist.world_size > 1:
            device_ids = [self.dist.device.index] if self.dist.device.type == "cuda" else None
            net = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=device_ids)
        if config.compile:
            net = torch.compile(net)
        log_due = Every(config.log_every, plan.steps)
        eval_due = Every(config.eval_every or max(1, plan.steps // 5), plan.steps)
        checkpoint_due = Every(config.checkpoint_every or max(1, plan.steps // 10), plan.steps)
        log = MetricsLog(run) if self.dist.is_main and self.step < plan.steps else None
        bar = None
        if self.dist.is_main and progress and self.step < plan.steps:
            from tqdm import tqdm
            bar = tqdm(total=plan.steps, initial=self.step, unit="step", dynamic_ncols=True, desc="train")
        self.last_checkpoint = time.perf_counter()
        window_started = time.perf_counter()
        batches = iter(self.train_loader)
        if self.config.init and self.step == 0:
            self.init_val = validation_loss(net, self.val_loader, self.modalities, precision=self.precision,
                                            max_batches=config.eval_batches, dist_info=self.dist)
            if log is not None:
                log.log({"step": 0, "examples": 0, **self.init_val})
        net.train()
        divergence = Divergence(self.step, self.dist.device)
        try:
            with stop_on_signals() as stop:
                while self.step < plan.steps:
                    lr = learning_rate(self.step, plan.steps, plan.warmup_steps, config.peak_lr, config.min_lr)
                    raw = next(batches)
                    overdue = bool(config.checkpoint_every_s) and (time.perf_counter() - self.last_checkpoint
                                                                   >= config.checkpoint_every_s)
                    host = to_device([float(bool(stop) and not stop.preempted), float(stop.preempted), float(overdue),
                                      *self._metres(raw)], self.dist.device)
                    pieces = [to_model_batch(piece, self.modalities, self.dist.device)
                              for piece in micro_batches(raw, self.micro)]
                    if config.av_history_dropout:
                        pieces = self._drop_av_history(pieces)
                    stats = train_step(net, pieces, self.optimizer, lr=lr, grad_clip=config.grad_clip,
                                       precision=self.precision, dist_info=self.dist, host=host)
                    self.step += 1
                    self.window.add(stats, config.batch)
                    self.metres += stats.host[HOST_VALUES.index("metres_demonstrated"):]
                    divergence.add(stats)
                    if bar is not None:
                        bar.update(1)
                    if not (log_due(self.step) or eval_due(self.step) or checkpoint_due(self.step)):
                        continue  # not a sync point: nothing is read back from the device
                    diverged = divergence.first()
                    if diverged is not None:
                        raise TrainingDiverged(f"loss is {diverged[1]} at step {diverged[0]}; stopped. "
                                               f"{self._kept_checkpoint()}")
                    interrupt, preempt, overdue_somewhere = (value > 0 for value in stats.host[:3].tolist())
                    if log_due(self.step):
                        self.last_train = self.window.means("train")
                        record = {"step": self.step, "examples": self.step * config.batch,
                                  "flops": self.step * config.batch * plan.train_flops_per_example, "lr": lr,
                                  **self.last_train,
                                  "examples_per_s": self.window.examples / max(time.perf_counter() - window_started, 1e-9)}
                        if stats.grad_norm is not None:
                            record["grad_norm"] = float(stats.grad_norm)
                        if log is not None:
                            log.log(record)
                        if bar is not None:
                            bar.set_postfix(loss=f"{self.last_train['train_loss']:.3f}",
                                            ex_s=f"{record['examples_per_s']:.0f}")
                        self.window, window_started = LossWindow(self.dist.device), time.perf_counter()
                    if eval_due(self.step):
                        self.last_val = validation_loss(net, self.val_loader, self.modalities, precision=self.precision,
                                                        max_batches=config.eval_batches, dist_info=self.dist)
                        if log is not None:
                            log.log({"step": self.step, "examples": self.step * config.batch, **self.last_val})
                    if checkpoint_due(self.step) or overdue_somewhere or interrupt or preempt:
                        self._checkpoint()
                    if interrupt or preempt:
                        self._leave(stop.signal if stop.preempted else signal.SIGTERM if preempt else None)
        finally:
            if bar is not None:
                bar.close()
            if log is not None:
                log.close()
        summary = self._summary()
        if self.dist.is_main:
            write_json(run.summary, summary)
        self.dist.barrier()  # no rank leaves before rank 0 wrote the finished run
        return summary

    def _leave(self, signum: int | None) -> None:
        """End the attempt after a stop request, the checkpoint of this step saved (and every rank
        past it): :class:`Preempted` for SIGTERM / SIGUSR2 on any rank, else KeyboardInterrupt."""
        self.dist.barrier()
        if self.dist.is_main:
            print(f"\nmotionscale: stopped at step {self.step}; checkpoint saved, continue with "
                  f"`motionscale train --resume {self.run.root}`", file=sys.stderr)
        if signum is not None:
            raise Preempted(signum, self.step, str(self.run.root))
        raise KeyboardInterrupt

    def _summary(self) -> dict[str, Any]:
        plan, config, mc = self.plan, self.config, self.model_config
        counted = count_parameters(self.model)
        # A run found finished keeps the wall time of the attempt that finished it.
        wall = self.wall_before if self.finished_before else self._wall()
        seen = plan.steps * config.batch
        metres = self.metres.tolist()  # every rank's, summed step by step
        return {
            "params": params_formula(mc.layers, mc.layers, mc.width),
            "params_counted_non_embedding": counted["non_embedding"], "params_total": counted["total"],
            "layers": mc.layers, "width": mc.width,
            "budget_flops": config.budget_flops, "steps": plan.steps, "batch": config.batch,
            "examples_seen": seen,
            "unique_train_examples": self.unique, "epochs": seen / self.unique,
            "warmup_steps": plan.warmup_steps, "warmup_rule": WARMUP_RULE,
            "forward_flops_per_example": plan.train_flops_per_example // TRAIN_FLOPS_MULTIPLIER,
            "scene_tokens": mc.scene_tokens, "decoder_tokens": mc.decoder_tokens,
            "flops_spent": seen * plan.train_flops_per_example,
            "miles_demonstrated_seen": metres[0] / METRES_PER_MILE, "miles_observed_seen": metres[1] / METRES_PER_MILE,
            "budget_used": seen * plan.train_flops_per_example / config.budget_flops,
            "train_flops_per_example": plan.train_flops_per_example,
            "flops_convention": "C = 3 x forward FLOPs per example (Appendix A) x examples seen",
            **self.last_train, **self.last_val, **self._init_summary(seen),
            "wall_time_s": wall, "world_size": self.dist.world_size, "device": str(self.dist.device),
            "examples_per_s": seen / wall if wall > 0 else None,
        }

    def _init_summary(self, seen: int) -> dict[str, Any]:
        """A fine-tune's two budgets, its init run and its loss before the first step; nothing otherwise."""
        init = self.saved.get("init")
        if not init:
            return {}
        return {"init_run": init["run"], "pretrain_budget_flops": init["pretrain_budget_flops"],
                "pretrain_flops": init["pretrain_flops"], "finetune_budget_flops": self.config.budget_flops,
                "finetune_flops": seen * self.plan.train_flops_per_example, "init_parameters": init["parameters"],
                **{f"{name}_at_start": value for name, value in self.init_val.items()}}
