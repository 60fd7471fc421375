"""From a study spec to its runs: model shapes per budget, the TrainConfig of every run, its id,
steps, examples, epochs, and what depends on where the runs train (:class:`JobTarget`): a
wall-time estimate (a short measured calibration on the CPU, the FLOP count at an assumed MFU on
GPUs), the precision and, for GPU jobs, micro-batches and activation checkpointing that fit.

A run's id is the hash of its resolved TrainConfig (without the paths and the thread count, which
say where and how it runs, not what it computes) and of the data spec: the same spec plans the
same ids on any machine, so a finished run is recognised and never redone.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from motionscale.errors import ConfigError
from motionscale.study.spec import StudySpec


@dataclass(frozen=True)
class PlannedRun:
    """One training run of the study."""

    id: str
    budget_flops: float
    seed: int
    layers: int
    width: int
    params: int
    forward_flops_per_example: int
    train_flops_per_example: int
    steps: int
    examples: int
    warmup_steps: int
    warmup_reference_steps: int
    widening: int
    """0: in the planned window; k: added by the k-th widening of its band."""
    open_loop: bool
    train: dict[str, Any] = field(repr=False)
    """TrainConfig fields except ``data``, ``out`` and ``threads`` (filled at run time)."""
    variant: str = ""
    """The data variant it trains on: "" the study's data; e.g. ``no-av`` (study.analyses.transfer)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return asdict(self)


def study_example_config(spec: StudySpec):
    """The ExampleConfig of the study's examples: that of ``data.shards`` when given (their scene
    inputs set E and so every run's steps), else the one the study prepares its data with."""
    from motionscale.examples.config import preset

    d = spec.data
    if d.shards:
        from motionscale.shards import open_shards

        return open_shards(d.shards).config
    changes = {name: getattr(d, name) for name in ("max_agents", "max_roadgraph_segments", "max_traffic_lights")
               if getattr(d, name)}
    changes["window_stride_s"] = d.window_stride_s or None
    return preset(d.example_preset, **changes)


def model_config(example_config, layers: int, width: int, heads: int = 0):
    """The ModelConfig of a ``layers`` x ``width`` model for examples built by ``example_config``."""
    from motionscale.model.config import ModelConfig
    from motionscale.model.inputs import modalities_for

    return ModelConfig(layers=layers, width=width, heads=heads, vocab_size=example_config.tokens.vocab_size,
                       num_agents=example_config.num_modeled_agents, num_steps=example_config.future_steps,
                       modalities=modalities_for(example_config))


def params_of(layers: int, width: int) -> int:
    """Non-embedding parameters of a symmetric model (Appendix A, ``28 L d^2``)."""
    from motionscale.model.accounting import params_formula

    return params_formula(layers, layers, width)


def shape_for(target: float, spec: StudySpec, taken: set[tuple[int, int]] = frozenset()) -> tuple[int, int]:
    """``(layers, width)`` nearest ``target`` params at the grid's width/depth ratio, not in ``taken``.

    Layers come from the ratio (``N = 28 r^2 L^3``), then the width multiple nearest the target;
    when that shape is taken (two targets rounding alike), the nearest free width in log N. With
    ``grid.exact_ratios``, the free shape ``(L, r L)`` nearest the target in log N, over every
    ratio r and every allowed L.
    """
    g = spec.grid
    if g.exact_ratios:
        shapes = [(layers, r * layers) for r in g.exact_ratios for layers in range(g.min_layers, g.max_layers + 1)]
    else:
        layers = min(g.max_layers, max(g.min_layers, round((target / (28 * g.ratio**2)) ** (1 / 3))))
        ideal = math.sqrt(target / (28 * layers))
        shapes = [(layers, max(g.width_multiple, g.width_multiple * k))
                  for k in range(1, max(2, int(4 * ideal / g.width_multiple) + 3))]
    shapes = sorted(set(shapes), key=lambda s: (abs(math.log(params_of(*s) / target)), s))
    for layers, width in shapes:
        if (layers, width) not in taken and not (g.heads and width % g.heads):
            return layers, width
    raise ValueError(f"no free shape near {target:.3g} params")


def smallest_params(spec: StudySpec) -> int:
    """Parameters of the grid's smallest shape (a widening stops below it)."""
    g = spec.grid
    if g.exact_ratios:
        return params_of(g.min_layers, min(g.exact_ratios) * g.min_layers)
    return params_of(g.min_layers, g.width_multiple)


def guessed_optimum(spec: StudySpec, budget: float) -> float:
    """``N_guess(C)`` of the window spec."""
    w = spec.window
    return w.guess_params * (budget / w.guess_compute) ** w.guess_exponent


def window_targets(spec: StudySpec, budget: float) -> list[float]:
    """Log-uniform target sizes of a budget's window, smallest first."""
    n = spec.grid.sizes_per_budget
    centre = math.log10(guessed_optimum(spec, budget))
    half = spec.window.half_width_decades
    return [10 ** (centre - half + 2 * half * i / (n - 1)) for i in range(n)]


def log_step(spec: StudySpec) -> float:
    """Spacing of the window's sizes in decades (a widening continues it past the edge)."""
    return 2 * spec.window.half_width_decades / (spec.grid.sizes_per_budget - 1)


def _run_id(train: dict[str, Any], data_digest: str) -> str:
    payload = json.dumps({"train": train, "data": data_digest}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:12]


def data_digest(spec: StudySpec, variant: str = "") -> str:
    """Hash of the data section and of the data variant when one is named: runs on other data are
    other runs."""
    values = {**spec.data.to_dict(), "variant": variant} if variant else spec.data.to_dict()
    return hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()[:16]


def _train_fields(spec: StudySpec, budget: float, seed: int, layers: int, width: int, reference: int,
                  steps: int) -> dict[str, Any]:
    return {
        **spec.recipe.settings(),
        "layers": layers, "width": width, "heads": spec.grid.heads, "budget_flops": float(budget), "seed": seed,
        "warmup_reference_steps": reference,
        # The validation split is measured once, at the end: intermediate evaluations would cost
        # as much as a small run's training and the study only uses final losses.
        "eval_every": steps,
        # Five checkpoints, not the trainer's ten: each is an fsync'd write, a visible cost next to
        # a small model's steps, and a killed run loses at most a fifth of its work.
        "checkpoint_every": max(1, steps // 5),
    }


def _steps(spec: StudySpec, example_config, budget: float, layers: int, width: int) -> tuple[int, int]:
    """``(train FLOPs per example, planned steps)`` as the trainer plans them."""
    from motionscale.train.config import TrainConfig
    from motionscale.train.trainer import plan_run

    plan = plan_run(TrainConfig(layers=layers, width=width, batch=spec.recipe.batch, budget_flops=float(budget)),
                    model_config(example_config, layers, width, spec.grid.heads))
    return plan.train_flops_per_example, plan.steps


def plan_band(spec: StudySpec, budget: float, shapes: list[tuple[int, int, int]], example_config=None,
              reference: int | None = None, variant: str = "") -> list[PlannedRun]:
    """The runs of one budget for ``(layers, width, widening)`` shapes, every seed, on the study's
    data or on its data ``variant``.

    ``reference`` (the band's warm-up reference) defaults to the planned steps of the largest model
    of the band's window (widening 0), its shortest run.
    """
    from motionscale.model.accounting import TRAIN_FLOPS_MULTIPLIER
    from motionscale.train.config import TrainConfig, warmup_for

    example_config = example_config or study_example_config(spec)
    steps_of = {(l, w): _steps(spec, example_config, budget, l, w) for l, w, _ in shapes}
    if reference is None:
        reference = min(steps_of[(l, w)][1] for l, w, k in shapes if k == 0)
    digest = data_digest(spec, variant)
    open_loop = spec.evaluation.open_loop == "all" or (
        spec.evaluation.open_loop == "largest-budget" and budget == max(spec.budgets.flops))
    runs = []
    for layers, width, widening in shapes:
        per_example, steps = steps_of[(layers, width)]
        for seed in spec.seeds.seeds:
            train = _train_fields(spec, budget, seed, layers, width, reference, steps)
            warmup = warmup_for(TrainConfig(**train), steps)
            runs.append(PlannedRun(
                id=_run_id(train, digest), budget_flops=float(budget), seed=seed, layers=layers, width=width,
                params=params_of(layers, width), forward_flops_per_example=per_example // TRAIN_FLOPS_MULTIPLIER,
                train_flops_per_example=per_example, steps=steps, examples=steps * spec.recipe.batch,
                warmup_steps=warmup, warmup_reference_steps=reference, widening=widening, open_loop=open_loop,
                train=train, variant=variant))
    return runs


def window_shapes(spec: StudySpec, budget: float) -> list[tuple[int, int, int]]:
    """``(layers, width, 0)`` of a budget's planned window, smallest first."""
    taken: set[tuple[int, int]] = set()
    shapes = []
    for target in window_targets(spec, budget):
        shape = shape_for(target, spec, taken)
        taken.add(shape)
        shapes.append((*shape, 0))
    return sorted(shapes, key=lambda s: params_of(s[0], s[1]))


def widened_shapes(spec: StudySpec, budget: float, existing: list[tuple[int, int, int]], side: str,
                   widening: int) -> list[tuple[int, int, int]]:
    """``widen_sizes`` new shapes past the ``side`` ("small" or "large") edge of ``existing``."""
    taken = {(l, w) for l, w, _ in existing}
    sizes = [params_of(l, w) for l, w, _ in existing]
    edge = math.log10(min(sizes) if side == "small" else max(sizes))
    sign = -1 if side == "small" else 1
    out = []
    for k in range(1, spec.window.widen_sizes + 1):
        target = 10 ** (edge + sign * k * log_step(spec))
        if target < smallest_params(spec):
            break
        shape = shape_for(target, spec, taken)
        taken.add(shape)
        out.append((*shape, widening))
    return out


def plan_study(spec: StudySpec, example_config=None, widenings: dict[str, list[list[int]]] | None = None) -> list[PlannedRun]:
    """Every run of the study: each budget's window, plus the widenings recorded so far
    (``{str(budget): [[layers, width, widening], ...]}``, written by ``study run``)."""
    example_config = example_config or study_example_config(spec)
    runs = []
    for budget in sorted(spec.budgets.flops):
        shapes = window_shapes(spec, budget)
        reference = min(_steps(spec, example_config, budget, l, w)[1] for l, w, _ in shapes)
        extra = [tuple(s) for s in (widenings or {}).get(repr(float(budget)), [])]
        runs += plan_band(spec, budget, shapes + extra, example_config, reference)
    return runs


# ---------------------------------------------------------------------------------------------
# Where the jobs train, and what that sets per run: the step time (measured on CPU, from the FLOP
# count on a GPU), the precision and, on a GPU, the micro-batches and activation checkpointing.


@dataclass(frozen=True)
class JobTarget:
    """Where a study's runs train: this machine's CPU cores (``device = "cpu"``), or
    ``gpus_per_node`` GPUs of type ``gpu`` on each of ``nodes`` nodes, whose step times are
    estimated from the FLOP count at ``mfu`` of the peak; ``threads`` (slurm jobs: the job's CPUs
    per rank; 0 for the caller's own thread count)."""

    device: str = "cpu"
    gpu: Any = None
    """A :class:`motionscale.study.gpus.GpuType` (with the spec's peak and memory overrides)."""
    gpus_per_node: int = 0
    nodes: int = 1
    mfu: float = 0.0
    threads: int = 0

    @property
    def ranks(self) -> int:
        """Processes training one run (one per GPU)."""
        return max(1, self.gpus_per_node) * self.nodes


CPU = JobTarget()
"""Runs on this machine's cores."""


def job_target(spec: StudySpec, executor: str | None = None, local_gpus: int | None = None) -> JobTarget:
    """The :class:`JobTarget` of the spec's runs under ``executor`` (default the spec's):
    ``slurm`` with ``execution.slurm_gpus_per_run`` GPUs: the spec's GPU type (``slurm_gpu``,
    ``gpu_peak_flops``, ``gpu_memory_gb``) and ``gpu_mfu``, each rank with the job's CPUs per GPU
    as threads; ``slurm`` without GPUs: the CPU; ``local``: one local GPU per run when
    ``local_gpus`` (default: the CUDA devices visible here) is > 0 (type by its name), else the CPU."""
    import dataclasses as dc

    from motionscale.study.gpus import GpuType, gpu_for_device_name, gpu_type

    x = spec.execution
    executor = executor or x.executor
    if executor == "slurm":
        if not x.slurm_gpus_per_run:
            return JobTarget(threads=x.slurm_cpus_per_run)
        gpu = gpu_type(x.slurm_gpu)
        if x.gpu_peak_flops:
            gpu = dc.replace(gpu, bf16_flops=x.gpu_peak_flops if gpu.native_bf16 else 0.0, tf32_flops=x.gpu_peak_flops,
                             fp32_flops=x.gpu_peak_flops)
        if x.gpu_memory_gb:
            gpu = dc.replace(gpu, memory_bytes=int(x.gpu_memory_gb * 10**9))
        return JobTarget("cuda", gpu, x.slurm_gpus_per_run, x.slurm_nodes, x.gpu_mfu, x.slurm_cpus_per_run)
    if local_gpus is None:
        import torch

        local_gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if not local_gpus:
        return CPU
    import torch

    name = torch.cuda.get_device_name(0)
    gpu = gpu_for_device_name(name) or GpuType(name, 0.0, 0.0, 0.0, torch.cuda.get_device_properties(0).total_memory,
                                                 torch.cuda.get_device_capability(0))
    return JobTarget("cuda", gpu, 1, 1, x.gpu_mfu)


def synthetic_step(cfg, batch: int, *, bf16: bool, device: str = "cpu", compiled: bool = False):
    """One training step (forward, backward, AdamW) of a fresh ``cfg`` model on a synthetic batch
    of ``batch`` examples on ``device``, as a function to call and time; bf16 autocast with
    ``bf16``, the model ``torch.compile``'d with ``compiled``."""
    import torch

    from motionscale.model.accounting import dummy_batch
    from motionscale.model.loss import token_loss
    from motionscale.model.motionlm import MotionLM
    from motionscale.train.step import adamw

    torch.manual_seed(0)
    model = MotionLM(cfg).to(device)
    net = torch.compile(model) if compiled else model
    optimizer = adamw(model, lr=1e-4, weight_decay=0.01)  # the optimiser the runs train with
    scene, agents, tokens = dummy_batch(cfg, batch, device=device)
    valid = torch.ones_like(tokens, dtype=torch.bool)

    def step():
        with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16):
            loss = token_loss(net(scene, agents, tokens), tokens, valid)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


def _step_seconds(example_config, layers: int, width: int, heads: int, batch: int, threads: int, bf16: bool,
                  min_seconds: float) -> float:
    import torch

    if threads:
        torch.set_num_threads(threads)
    step = synthetic_step(model_config(example_config, layers, width, heads), batch, bf16=bf16)
    step()
    reps, start = 0, time.perf_counter()
    while reps < 2 or time.perf_counter() - start < min_seconds:
        step()
        reps += 1
    return (time.perf_counter() - start) / reps


def gpu_step_seconds(run: PlannedRun, batch: int, target: JobTarget, precision: str) -> float | None:
    """Seconds of one training step of ``run`` on ``target``'s GPUs: the step's training FLOPs
    (``batch x train_flops_per_example``) over the ranks' peak at ``precision`` times the MFU;
    None when the GPU's peak is unknown."""
    peak = target.gpu.peak_flops(precision) if target.gpu is not None else 0.0
    if not peak or not target.mfu:
        return None
    return batch * run.train_flops_per_example / (target.ranks * peak * target.mfu)


def calibrate(spec: StudySpec, runs: list[PlannedRun], *, threads: int, cache: Path | None = None,
              min_seconds: float = 0.3, target: JobTarget | None = None) -> dict[str, dict[str, float]]:
    """Seconds per training step of every shape of ``runs`` (``"LxD" -> {"fp32": s, "bf16": s}``)
    on ``target`` (default :func:`job_target` of the spec): on the CPU, measured in fp32 and
    bf16 autocast on this machine and cached in ``cache`` across calls; on GPUs, estimated by
    :func:`gpu_step_seconds` (nothing is timed on the submitting host), for the precisions the
    GPU runs natively."""
    from motionscale.io import atomic_write

    target = target or job_target(spec)
    if target.device != "cpu":
        precisions = ("fp32", "bf16") if target.gpu is not None and target.gpu.native_bf16 else ("fp32",)
        estimated: dict[str, dict[str, float]] = {}
        for run in runs:
            for precision in precisions:
                seconds = gpu_step_seconds(run, spec.recipe.batch, target, precision)
                if seconds is not None:
                    estimated.setdefault(f"{run.layers}x{run.width}", {})[precision] = seconds
        return estimated
    key = f"batch{spec.recipe.batch}_threads{threads}_cpu"
    table: dict[str, Any] = {}
    if cache is not None and cache.exists():
        try:
            table = json.loads(cache.read_text())
        except json.JSONDecodeError:
            table = {}
    found = table.setdefault(key, {})
    example_config = study_example_config(spec)
    wanted = ("fp32", "bf16") if spec.recipe.precision == "auto" else (spec.recipe.precision,)
    changed = False
    for layers, width in sorted({(r.layers, r.width) for r in runs}):
        shape = f"{layers}x{width}"
        for precision in wanted:
            if precision in found.get(shape, {}):
                continue
            seconds = _step_seconds(example_config, layers, width, spec.grid.heads, spec.recipe.batch, threads,
                                    precision == "bf16", min_seconds)
            found.setdefault(shape, {})[precision] = seconds
            changed = True
    if cache is not None and changed:
        with atomic_write(cache, "w") as handle:
            json.dump(table, handle, indent=1)
    return found


BF16_MARGIN = 0.9
"""bf16 is chosen for a shape only when its measured step takes under 90 % of fp32's: the
measurement is noisy on a shared machine and fp32 is the reference arithmetic."""


def choose_precision(spec: StudySpec, run: PlannedRun, timings: dict[str, dict[str, float]],
                     target: JobTarget = CPU) -> str:
    """The precision a run trains in: the spec's, or for ``auto`` on a GPU target bf16 where the
    GPU has native bf16 (compute capability >= 8.0, as the trainer resolves it there) and fp32
    elsewhere, on the CPU the faster one measured. bf16 asked of a GPU without native bf16 is
    refused."""
    gpu = target.gpu if target.device != "cpu" else None
    if spec.recipe.precision == "bf16" and gpu is not None and not gpu.native_bf16:
        raise ConfigError(f"recipe.precision is bf16, but the jobs' GPU ({gpu.name}, execution.slurm_gpu) has no "
                          "native bf16 (compute capability < 8.0): use fp32 or auto")
    if spec.recipe.precision != "auto":
        return spec.recipe.precision
    if target.device != "cpu":
        return "bf16" if gpu is not None and gpu.native_bf16 else "fp32"
    t = timings.get(f"{run.layers}x{run.width}", {})
    if "bf16" in t and "fp32" in t and t["bf16"] < BF16_MARGIN * t["fp32"]:
        return "bf16"
    return "fp32"


GPU_MEMORY_FRACTION = 0.85
"""Share of a GPU's memory a run's estimate may fill: the rest is the CUDA context, the
allocator's fragmentation and the estimate's own error (~10 %)."""


def training_bytes(cfg, micro_batch: int, *, bf16: bool, checkpointing: bool, ranks: int = 1) -> int:
    """Bytes one rank needs to train ``cfg`` at ``micro_batch`` examples per forward/backward on a
    GPU (:func:`~motionscale.model.accounting.memory_estimate` without attention weights, which the
    fused kernels do not keep; bf16 activations with ``bf16``), plus DDP's gradient buckets (one
    more gradient copy) when ``ranks > 1``. With ``checkpointing`` the activations are those of
    one encoder and one decoder layer (recomputed in the backward pass) and the logits, plus
    each further layer's input."""
    import dataclasses as dc

    from motionscale.model.accounting import memory_estimate

    width = 2 if bf16 else 4
    full = memory_estimate(cfg, micro_batch, training=True, activation_bytes=width, attention_weights=False)
    activations = full.activations
    if checkpointing:
        one_layer = memory_estimate(dc.replace(cfg, layers=1), micro_batch, training=True, activation_bytes=width,
                                    attention_weights=False).activations
        activations = one_layer + width * micro_batch * (cfg.layers - 1) * (cfg.scene_tokens + cfg.decoder_tokens) * cfg.width
    buckets = full.gradients if ranks > 1 else 0
    return full.weights + full.gradients + full.optimizer + buckets + activations


def memory_plan(cfg, rank_batch: int, *, bf16: bool, memory_bytes: int, ranks: int = 1) -> tuple[int, bool]:
    """``(micro_batch, activation_checkpointing)`` of a GPU run: the largest divisor of the
    rank's share ``rank_batch`` whose :func:`training_bytes` fit :data:`GPU_MEMORY_FRACTION` of
    ``memory_bytes`` (0 when the whole share fits), without activation checkpointing when one
    fits, else with it; a shape that fits neither way even at one example is refused."""
    budget = GPU_MEMORY_FRACTION * memory_bytes
    divisors = [m for m in range(rank_batch, 0, -1) if rank_batch % m == 0]
    for checkpointing in (False, True):
        for micro in divisors:
            if training_bytes(cfg, micro, bf16=bf16, checkpointing=checkpointing, ranks=ranks) <= budget:
                return (0 if micro == rank_batch else micro), checkpointing
    need = training_bytes(cfg, 1, bf16=bf16, checkpointing=True, ranks=ranks)
    raise ConfigError(f"a model of {cfg.layers} layers x width {cfg.width} needs an estimated {need / 1e9:.3g} GB per "
                      f"GPU even at one example per micro-batch with activation checkpointing, more than "
                      f"{GPU_MEMORY_FRACTION:.0%} of the GPU's {memory_bytes / 1e9:.3g} GB (execution.slurm_gpu / "
                      "gpu_memory_gb)")


def job_settings(spec: StudySpec, run: PlannedRun, timings: dict[str, dict[str, float]], target: JobTarget,
                 example_config=None) -> dict[str, Any]:
    """The TrainConfig settings a run's job gets on ``target`` beyond its planned ones (they say
    how it runs, not what it computes, so its id does not cover them): the
    :func:`choose_precision`; on GPUs also ``device = "cuda"`` (a job that lands without a GPU
    fails instead of training on the CPU), the :func:`memory_plan`'s ``micro_batch`` and
    ``activation_checkpointing``, and on slurm the job's CPUs per rank as ``threads``."""
    precision = choose_precision(spec, run, timings, target)
    settings: dict[str, Any] = {"precision": precision}
    if target.threads:
        settings["threads"] = target.threads
    if target.device == "cpu":
        return settings
    cfg = model_config(example_config or study_example_config(spec), run.layers, run.width, spec.grid.heads)
    if spec.recipe.batch % target.ranks:
        raise ConfigError(f"recipe.batch {spec.recipe.batch} is not divisible by the {target.ranks} GPUs of a run "
                          "(execution.slurm_nodes x slurm_gpus_per_run)")
    micro, checkpointing = memory_plan(cfg, spec.recipe.batch // target.ranks, bf16=precision == "bf16",
                                       memory_bytes=target.gpu.memory_bytes, ranks=target.ranks)
    return {**settings, "device": "cuda", "micro_batch": micro, "activation_checkpointing": checkpointing}


def estimate_seconds(run: PlannedRun, timings: dict[str, dict[str, float]], precision: str,
                     validation_examples: int | None, batch: int) -> float | None:
    """Training time of ``run`` from the calibration, plus one pass over the validation split at a
    third of a training step per batch (forward only); None without a timing."""
    step = timings.get(f"{run.layers}x{run.width}", {}).get(precision)
    if step is None:
        return None
    val_batches = math.ceil((validation_examples or 0) / batch)
    return run.steps * step + val_batches * step / 3


def estimated_unique_examples(spec: StudySpec) -> tuple[int, int] | None:
    """``(train, validation)`` examples a synth recipe yields: windows per scenario x scenarios,
    split by ``val_fraction`` (an upper bound: windows without a valid AV state are skipped).
    None when the data is not a synth recipe."""
    d = spec.data
    if d.shards or d.sources:
        return None
    ex = study_example_config(spec)
    steps = round(d.synth_segment_seconds * ex.scene_steps_per_second)
    span = steps - 1 - (ex.history_steps - 1) - ex.future_span
    if span < 0:
        return (0, 0)
    windows = span // max(1, round(d.window_stride_s * ex.scene_steps_per_second)) + 1 if d.window_stride_s else 1
    total = windows * d.synth_scenarios
    val = round(total * d.val_fraction)
    return total - val, val


def exceeds_max_epochs(spec: StudySpec, run: PlannedRun, unique_train_examples: int) -> bool:
    """Whether ``run`` sees the ``unique_train_examples`` more than ``recipe.max_epochs`` times."""
    return run.examples > spec.recipe.max_epochs * unique_train_examples


def over_max_epochs(spec: StudySpec, runs: list[PlannedRun], unique_train_examples: int) -> list[str]:
    """The runs that would see their ``unique_train_examples`` more than ``recipe.max_epochs``
    times, one line each, most epochs first; refused by name (:class:`ConfigError`) unless
    ``recipe.allow_over_max_epochs``, when the lines are returned for the plan to warn with.
    Empty when the count is unknown (0)."""
    limit = spec.recipe.max_epochs
    if unique_train_examples <= 0:
        return []
    over = sorted((r for r in runs if exceeds_max_epochs(spec, r, unique_train_examples)), key=lambda r: -r.examples)
    lines = [f"run {r.id} (L{r.layers} d{r.width}, C {r.budget_flops:.3g}) sees its {unique_train_examples} unique "
             f"training examples {r.examples / unique_train_examples:.1f} times" for r in over]
    if over and not spec.recipe.allow_over_max_epochs:
        shown = "; ".join(f"{r.id} (L{r.layers} d{r.width}, C {r.budget_flops:.3g}): "
                          f"{r.examples / unique_train_examples:.1f}" for r in over[:MAX_NAMED_RUNS])
        more = f"; and {len(over) - MAX_NAMED_RUNS} more" if len(over) > MAX_NAMED_RUNS else ""
        raise ConfigError(f"recipe.max_epochs: {len(over)} of {len(runs)} planned runs would see their "
                          f"{unique_train_examples} unique training examples more than {limit:g} times (epochs: "
                          f"{shown}{more}); give more data or smaller budgets, or set recipe.allow_over_max_epochs "
                          "= true to train them anyway")
    return lines


MAX_NAMED_RUNS = 8
"""Runs a refusal names one by one (the most repeated first); the rest it counts."""
