"""The study spec: a TOML file with one table per section, each read into a frozen dataclass.

Sections (every field optional, defaults below; an unknown section or field is refused by name):

- ``[data]``: where the examples come from — a prepared shards folder, scenario sources to
  prepare, or (neither given) a SUMO synth recipe run inside the study — and the example preset;
- ``[grid]``: model shapes — width/depth ratio, width granularity, layer limits, sizes per budget;
- ``[budgets]``: the training compute budgets (FLOPs, Appendix A count);
- ``[window]``: the per-budget size window, centred on a guessed optimum
  ``N_guess(C) = guess_params (C / guess_compute)^guess_exponent`` and spanning ``±half_width_decades``
  decades, widened by ``widen_sizes`` sizes past an edge when a band's vertex falls outside it;
- ``[recipe]``: TrainConfig settings every run shares (batch, learning rates, warm-up rule,
  precision, ...; the ones the study sets per run refused by name) and the epoch limit;
- ``[evaluation]``: validation loss (always, per agent group) and the open-loop metrics of chosen runs;
- ``[seeds]``: every run is repeated once per seed;
- ``[execution]``: executor, threads per run, slurm settings;
- ``[transfer]``: the cross-agent transfer analysis (``study transfer``; report §8);
- ``[closedloop]``: the closed-loop scaling analysis (``study closedloop``; report §5.2), written
  only where given.

A section's values may also be given as ``preset = "cpu-mini"`` at the top, the file's tables then
overriding the preset field by field.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable
from typing import Any

from motionscale.closedloop.calibration import AlphaSearch
from motionscale.closedloop.settings import SimSettings
from motionscale.errors import ConfigError
from motionscale.train.config import TrainConfig


@dataclass(frozen=True)
class DataSpec:
    """Where the study's examples come from; prepared once per study into ``DIR/data``."""

    shards: str = ""
    """A prepared shards folder used as is (no synth, no prepare)."""
    sources: tuple[str, ...] = ()
    """Scenario sources (WOMD / AV2 / synth folders) to prepare once; empty: simulate with SUMO."""
    synth_scenarios: int = 480
    synth_segment_seconds: float = 20.0
    synth_preset: str = "city"
    synth_seed: int = 0
    synth_av_fleet_share: float = 0.0
    """The SUMO AV fleet's share of the passenger cars (``data synth --av-fleet-share``; 0: the AV is
    any car)."""
    synth_av_driver: tuple[str, ...] = ()
    """The fleet's own driver settings as ``NAME=VALUE`` (``data synth --av-driver``): a driver gap
    between the AV and the agents it observes (docs/synth.md)."""
    example_preset: str = "womd"
    window_stride_s: float = 0.5
    max_agents: int = 32
    """Scene inputs per example (0: the preset's). Smaller inputs make CPU studies feasible."""
    max_roadgraph_segments: int = 128
    max_traffic_lights: int = 8
    val_fraction: float = 0.1
    workers: int = 0
    """Processes for synth and prepare (0: every core)."""

    def to_dict(self) -> dict[str, Any]:
        """The ``[data]`` table: every setting, the AV fleet's only where given (a spec without a
        fleet keeps its text, digest and run ids)."""
        values = dataclasses.asdict(self)
        for name in ("synth_av_fleet_share", "synth_av_driver"):
            if values[name] == getattr(DataSpec, name):
                del values[name]
        return values


@dataclass(frozen=True)
class GridSpec:
    """Model shapes: for a target N, layers ``L ~ (N / (28 r^2))^(1/3)`` (r = ``ratio``, the report's
    8 or 16), then the width (a multiple of ``width_multiple``) whose ``N = 28 L d^2`` is nearest;
    or, with ``exact_ratios``, the free shape of that family nearest N."""

    ratio: int = 16
    width_multiple: int = 8
    min_layers: int = 1
    max_layers: int = 48
    sizes_per_budget: int = 5
    heads: int = 0
    exact_ratios: tuple[int, ...] = ()
    """Width/depth ratios held exactly: every model is ``L`` layers of width ``r L`` for one r of
    these (the report's family, 8 and 16), ``ratio`` and ``width_multiple`` unused; empty: the
    rule above."""

    def to_dict(self) -> dict[str, Any]:
        """The ``[grid]`` table: :data:`GRID_ENTRIES`, then the other settings where given."""
        return _table(self, GRID_ENTRIES)


GRID_ENTRIES = ("ratio", "width_multiple", "min_layers", "max_layers", "sizes_per_budget", "heads")
"""The ``[grid]`` entries a resolved spec always writes; the others only where given."""


@dataclass(frozen=True)
class BudgetsSpec:
    """Training compute budgets, FLOPs (3 x the Appendix A forward count x examples seen)."""

    flops: tuple[float, ...] = (1e12, 2e12, 4e12)


@dataclass(frozen=True)
class WindowSpec:
    """The per-budget size window (see the module docstring)."""

    guess_params: float = 2e4
    guess_compute: float = 1e12
    guess_exponent: float = 0.63
    half_width_decades: float = 0.6
    widen_sizes: int = 2
    """Sizes added past the edge when a band's vertex lies outside its sizes (0: never widen)."""
    max_widenings: int = 1
    """How many times one band may be widened."""


RECIPE_ENTRIES = ("batch", "peak_lr", "min_lr", "warmup_steps", "warmup_cap", "weight_decay", "grad_clip",
                  "precision", "max_epochs", "eval_batches", "log_every")
"""The ``[recipe]`` entries a resolved spec always writes, in this order; any other TrainConfig
setting is written only where it differs from TrainConfig's default, so a setting added to
TrainConfig leaves every spec's text and digest as they were; ``allow_over_max_epochs`` only
where true."""

RECIPE_OWN = ("max_epochs", "allow_over_max_epochs")
"""The ``[recipe]`` entries that are the plan's, not TrainConfig settings."""

NOT_RECIPE = {
    "data": "the study gives every run its data",
    "out": "the study gives every run its folder",
    "threads": "execution.threads_per_run sets it",
    "budget_flops": "[budgets] sets it",
    "seed": "[seeds] sets it",
    "layers": "[grid] sets the model shapes",
    "width": "[grid] sets the model shapes",
    "heads": "grid.heads sets it",
    "latent_queries": "[grid] sets the model shapes (and so every run's FLOPs)",
    "max_steps": "a run's budget sets its steps",
    "warmup_reference_steps": "the plan sets it per band (its shortest run)",
    "eval_every": "the plan sets it per run (one validation pass, at the end)",
    "checkpoint_every": "the plan sets it per run (five checkpoints)",
    "init": "the study trains from scratch (fine-tunes are the closed-loop analysis's)",
    "micro_batch": "the plan sets it per GPU run from a memory estimate ([execution] slurm_gpu / gpu_memory_gb)",
    "activation_checkpointing": "the plan sets it per GPU run from a memory estimate",
}
"""TrainConfig settings ``[recipe]`` refuses, with who sets them instead."""


@dataclass(frozen=True)
class RecipeSpec:
    """The TrainConfig settings every run shares (TrainConfig's defaults: batch 512, AdamW, cosine,
    3000 warm-up steps capped at 10 % of the band's shortest run, unless given) and the plan's
    epoch limit. Checked by TrainConfig itself."""

    train: tuple[tuple[str, Any], ...] = ()
    """``(name, value)`` of the TrainConfig settings that differ from TrainConfig's defaults, by name."""
    max_epochs: float = 4.0
    """The plan refuses runs that would see their unique training data more often than this."""
    allow_over_max_epochs: bool = False
    """Plan such runs anyway (the report's numbers come from runs under one epoch)."""

    def settings(self) -> dict[str, Any]:
        """The TrainConfig settings of every run: the recorded ones (:data:`RECIPE_ENTRIES`) and
        every one given."""
        defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.name in RECIPE_ENTRIES}
        return {**defaults, **dict(self.train)}

    @property
    def batch(self) -> int:
        """Every run's batch."""
        return self.settings()["batch"]

    @property
    def precision(self) -> str:
        """Every run's precision: auto (per model size, bf16 autocast where a measured step is
        faster, else fp32), fp32 or bf16."""
        return self.settings()["precision"]

    def to_dict(self) -> dict[str, Any]:
        """The ``[recipe]`` table: :data:`RECIPE_ENTRIES`, then the other settings given."""
        values = {**self.settings(), "max_epochs": self.max_epochs}
        return {**{name: values[name] for name in RECIPE_ENTRIES}, **dict(self.train),
                **({"allow_over_max_epochs": True} if self.allow_over_max_epochs else {})}


@dataclass(frozen=True)
class EvaluationSpec:
    """Validation loss (overall and per agent group) is always measured at the end of a run;
    ``open_loop`` picks the runs also evaluated with rollouts (``motionscale evaluate``)."""

    open_loop: str = "all"
    """all: every run (needed for minADE-/wADE-optimal sizes); none; or largest-budget (the runs
    of the largest budget only)."""
    rollouts: int = 16
    modes: int = 6
    max_examples: int = 64
    plot_examples: int = 1
    score_temperature: float = 1.0
    """Mode probabilities ``mass^(1/T)``, renormalised; 1: the plain shares of rollouts (the
    report's), which every study number uses unless this is set."""

    def to_dict(self) -> dict[str, Any]:
        """The ``[evaluation]`` table: :data:`EVALUATION_ENTRIES`, then the other settings where given."""
        return _table(self, EVALUATION_ENTRIES)


EVALUATION_ENTRIES = ("open_loop", "rollouts", "modes", "max_examples", "plot_examples")
"""The ``[evaluation]`` entries a resolved spec always writes; the others only where given."""


@dataclass(frozen=True)
class SeedsSpec:
    """Seeds; every planned run is trained once per seed."""

    seeds: tuple[int, ...] = (0,)


@dataclass(frozen=True)
class ExecutionSpec:
    """How runs are executed (``study run --executor`` overrides ``executor``); docs/study.md
    "Execution" and docs/training.md "SLURM" describe the slurm settings."""

    executor: str = "local"
    threads_per_run: int = 1
    """torch threads per run (0: every core for one run at a time); the local executor runs
    ``cores // threads_per_run`` runs at once, or one per GPU. A slurm job's runs use its CPUs."""
    slurm_partition: str = ""
    slurm_account: str = ""
    slurm_timeout_min: int = 240
    """The time limit of one job; a run that needs longer is requeued from its checkpoint."""
    slurm_cpus_per_run: int = 8
    """CPUs per GPU of a job (a job of G GPUs per node asks for G x this per node), or of the
    whole job when it has no GPU."""
    slurm_gpus_per_run: int = 1
    """GPUs per node of a run's job (0: a CPU job)."""
    slurm_array_parallelism: int = 64
    slurm_max_requeues: int = 3
    """Requeues after the time limit (preemptions requeue without limit)."""
    slurm_nodes: int = 1
    """Nodes per run: above 1, every node runs ``torch.distributed.run`` with its GPUs, rendezvous
    at the job's first node."""
    slurm_mem_gb: int = 0
    """Host memory per node in GB (0: :data:`MEM_GB_PER_CPU` per CPU asked)."""
    slurm_constraint: str = ""
    """sbatch ``--constraint`` (e.g. the feature naming the GPU type on the cluster)."""
    slurm_gpu: str = "h100"
    """The GPU type the jobs get (motionscale.study.gpus.GPUS): its peak FLOP/s, memory and
    native bf16 plan the runs' time estimates, precision and micro-batches."""
    gpu_mfu: float = 0.3
    """Model FLOP utilisation assumed for the GPU time estimates (bench/gpu_check.py measures it)."""
    gpu_peak_flops: float = 0.0
    """Dense peak FLOP/s at the runs' precision (0: the slurm_gpu type's)."""
    gpu_memory_gb: float = 0.0
    """Memory of one GPU in GB (0: the slurm_gpu type's)."""

    def to_dict(self) -> dict[str, Any]:
        """The ``[execution]`` table: :data:`EXECUTION_ENTRIES`, then the other settings where given."""
        return _table(self, EXECUTION_ENTRIES)


EXECUTION_ENTRIES = ("executor", "threads_per_run", "slurm_partition", "slurm_account", "slurm_timeout_min",
                     "slurm_cpus_per_run", "slurm_gpus_per_run", "slurm_array_parallelism", "slurm_max_requeues")
"""The ``[execution]`` entries a resolved spec always writes; the others only where given."""

MEM_GB_PER_CPU = 4
"""Host memory per CPU a slurm job asks for when ``execution.slurm_mem_gb`` is 0."""


def _table(section: Any, always: tuple[str, ...]) -> dict[str, Any]:
    """A section's table: the ``always`` entries, then every other field where it differs from its
    default, so a field added to a section leaves the text and digest of specs without it as
    they were."""
    values = dataclasses.asdict(section)
    return {**{name: values[name] for name in always},
            **{f.name: values[f.name] for f in dataclasses.fields(section)
               if f.name not in always and values[f.name] != f.default}}


TRANSFER_READINGS = ("demonstrated", "all_miles")
"""The abscissae of the with-AV curve (``transfer.abscissa``): the AV's own miles it saw, or every mile."""
TRANSFER_POINTS = ("bracketed", "all")
"""Which budgets' compute-optimal points the transfer fits use (``transfer.points``)."""
TRANSFER_ENTRIES = ("enabled", "levels")
"""The ``[transfer]`` entries a resolved spec always writes; the others only where given."""


@dataclass(frozen=True)
class TransferSpec:
    """Cross-agent transfer (report §8, SPEC §8): per budget the main study's compute-optimal shape
    trained again, once per seed, on examples of the same scenarios with the AV excluded from the
    targets (it stays in the context), both variants evaluated zero-shot on the AV-included
    validation split, and each variant's AV loss fitted against its training miles for iso-loss
    ratios (docs/study.md, "Cross-agent transfer")."""

    enabled: bool = False
    """``study run`` also runs the analysis (``study transfer DIR`` runs it either way)."""
    levels: int = 5
    """Iso-loss levels (>= 2), evenly spaced over the AV-loss range both variants reach."""
    abscissa: str = "demonstrated"
    """The reading the headline takes (both are fitted and reported): ``demonstrated``, the with-AV
    curve against the demonstrated (AV) miles it saw, or ``all_miles``, against every mile it saw.
    ``demonstrated`` is the default because it is the report's and SPEC §8's question: what one
    mile driven by the AV is worth in observed miles, the other agents' miles recorded with it
    counted as part of what a demonstrated mile brings."""

    points: str = "bracketed"
    """The budgets the fits use: ``bracketed``, those whose compute-optimal shape sits at a bracketed
    iso-FLOP vertex (the report's compute-optimal models; a band whose lowest loss is at its smallest
    size has none, its runs are still early in training), or ``all``. The runs of every budget are
    trained either way, and the equal-compute excess covers every budget."""

    def to_dict(self) -> dict[str, Any]:
        """The ``[transfer]`` table: :data:`TRANSFER_ENTRIES`, then the other settings where given."""
        return _table(self, TRANSFER_ENTRIES)


@dataclass(frozen=True)
class ClosedLoopSpec:
    """Closed-loop scaling (report §5.2, docs/closedloop.md): the chosen runs fine-tuned into
    planners, alpha calibrated on ``calibration`` scenes mined for interest, eta measured on
    ``evaluation`` others and fitted against pretraining compute. The study's own settings are
    defined here (``study closedloop``'s flags take their defaults from them); the alpha search's
    defaults are :class:`~motionscale.closedloop.calibration.AlphaSearch`'s and the simulation's
    :class:`~motionscale.closedloop.settings.SimSettings`' (the report's setting)."""

    enabled: bool = False
    """``study run`` also runs the analysis (``study closedloop DIR`` runs it either way)."""
    scenes: tuple[str, ...] = ()
    """Closed-loop scenes, any source; empty: SUMO scenes of the study's synth preset made for the loop."""
    synth_scenarios: int = 80
    """Scenes made when ``scenes`` is empty: enough for both sets."""
    calibration: int = 32
    """Scenes for alpha, mined for interest (standing starts, junction turns, lead vehicles first)."""
    evaluation: int = 48
    """Scenes for eta: the first of the others, in order."""
    finetune_flops: float = 0.0
    """Fine-tune budget of every model (0: a tenth of the study's smallest budget)."""
    alphas: tuple[float, ...] = AlphaSearch.alphas
    alpha_max: float = AlphaSearch.alpha_max
    alpha_evaluations: int = AlphaSearch.alpha_evaluations
    target: float = AlphaSearch.target
    agents: str = SimSettings.agents
    rollouts: int = SimSettings.rollouts
    replan_every: int = SimSettings.replan_every
    seconds: float = SimSettings.seconds
    seed: int = SimSettings.seed
    relative: float = SimSettings.relative
    margin: float = SimSettings.margin
    collisions: str = SimSettings.collisions

    def check(self, name: Callable[[str], str]) -> None:
        """Refuse a value out of range, naming its field as ``name(field)`` (the spec's
        ``closedloop.FIELD``, ``study closedloop``'s ``--flag``): the scene counts and budget here,
        each search and simulation field by its own class, the others at their defaults, so the
        error is that field's."""
        for count in ("synth_scenarios", "calibration", "evaluation"):
            if getattr(self, count) < 1:
                raise ConfigError(f"{name(count)} must be >= 1, got {getattr(self, count)}")
        if self.finetune_flops < 0:
            raise ConfigError(f"{name('finetune_flops')} must be >= 0 (0: a tenth of the study's smallest budget), "
                              f"got {self.finetune_flops}")
        if self.synth_scenarios < self.calibration + self.evaluation and not self.scenes:
            raise ConfigError(f"{name('synth_scenarios')} {self.synth_scenarios} is fewer than {name('calibration')} "
                              f"{self.calibration} + {name('evaluation')} {self.evaluation}")
        for cls in (AlphaSearch, SimSettings):
            for f in dataclasses.fields(cls):
                if f.name not in self.__dataclass_fields__:
                    continue
                try:
                    cls(**{f.name: getattr(self, f.name)})
                except ConfigError as exc:
                    flag, text = "--" + f.name.replace("_", "-"), str(exc)
                    raise ConfigError(text.replace(flag, name(f.name)) if flag in text else
                                      f"{name(f.name)}: {text}") from None


SECTIONS: dict[str, type] = {
    "data": DataSpec, "grid": GridSpec, "budgets": BudgetsSpec, "window": WindowSpec, "recipe": RecipeSpec,
    "evaluation": EvaluationSpec, "seeds": SeedsSpec, "execution": ExecutionSpec, "transfer": TransferSpec,
    "closedloop": ClosedLoopSpec,
}


@dataclass(frozen=True)
class StudySpec:
    """A whole study: one dataclass per section, plus the preset it started from and its name."""

    name: str = "study"
    preset: str = ""
    data: DataSpec = field(default_factory=DataSpec)
    grid: GridSpec = field(default_factory=GridSpec)
    budgets: BudgetsSpec = field(default_factory=BudgetsSpec)
    window: WindowSpec = field(default_factory=WindowSpec)
    recipe: RecipeSpec = field(default_factory=RecipeSpec)
    evaluation: EvaluationSpec = field(default_factory=EvaluationSpec)
    seeds: SeedsSpec = field(default_factory=SeedsSpec)
    execution: ExecutionSpec = field(default_factory=ExecutionSpec)
    transfer: TransferSpec = field(default_factory=TransferSpec)
    closedloop: ClosedLoopSpec = field(default_factory=ClosedLoopSpec)

    def to_dict(self) -> dict[str, Any]:
        """Every field, sections as tables (JSON-ready); ``[closedloop]`` only with the fields that
        differ from their defaults, and only where one does, so a spec without it keeps its text
        and digest."""
        values = dataclasses.asdict(self)
        for section in ("data", "grid", "recipe", "evaluation", "execution", "transfer"):
            values[section] = getattr(self, section).to_dict()
        values["closedloop"] = _table(self.closedloop, ())
        if not values["closedloop"]:
            del values["closedloop"]
        return json.loads(json.dumps(values))

    def to_toml(self) -> str:
        """The resolved spec as TOML that :func:`load_spec` reads back to an equal spec."""
        values = self.to_dict()
        lines = [f"name = {_toml_value(values.pop('name'))}", f"preset = {_toml_value(values.pop('preset'))}"]
        for section, table in values.items():
            lines.append(f"\n[{section}]")
            lines += [f"{key} = {_toml_value(value)}" for key, value in table.items()]
        return "\n".join(lines) + "\n"

    def digest(self) -> str:
        """Hash of the resolved spec (sections only: renaming a study changes nothing)."""
        values = {k: v for k, v in self.to_dict().items() if k not in ("name", "preset")}
        return hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()[:16]


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return str(value)
    return json.dumps(str(value))


def _recipe(values: dict[str, Any], source: str) -> RecipeSpec:
    """The ``[recipe]`` table as a :class:`RecipeSpec`: each setting checked against its
    TrainConfig type, then the whole by TrainConfig (its messages name ``recipe.FIELD``)."""
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    known = [*RECIPE_OWN, *(name for name in fields if name not in NOT_RECIPE)]
    unknown = sorted(set(values) - set(fields) - set(RECIPE_OWN))
    if unknown:
        raise ConfigError(f"{source}: unknown field(s) {', '.join(f'recipe.{u}' for u in unknown)}; "
                          f"[recipe] has {', '.join(known)}")
    refused = sorted(set(values) & set(NOT_RECIPE))
    if refused:
        raise ConfigError(f"{source}: recipe.{refused[0]} is not the recipe's to set: {NOT_RECIPE[refused[0]]}")
    given = {name: _scalar(f"{source}: recipe.{name}", fields[name].type, value)
             for name, value in values.items() if name not in RECIPE_OWN}
    try:
        config = TrainConfig(**given)
    except ConfigError as exc:
        # TrainConfig names its fields train.NAME; here they were given as recipe.NAME.
        raise ConfigError(f"{source}: {str(exc).replace('train.', 'recipe.')}") from None
    max_epochs = _scalar(f"{source}: recipe.max_epochs", "float", values.get("max_epochs", RecipeSpec.max_epochs))
    if not max_epochs > 0:
        raise ConfigError(f"{source}: recipe.max_epochs must be > 0, got {max_epochs}")
    allow = _scalar(f"{source}: recipe.allow_over_max_epochs", "bool",
                    values.get("allow_over_max_epochs", RecipeSpec.allow_over_max_epochs))
    train = tuple((name, getattr(config, name)) for name in sorted(given) if getattr(config, name) != fields[name].default)
    return RecipeSpec(train=train, max_epochs=max_epochs, allow_over_max_epochs=allow)


def _coerce(section: str, cls: type, values: dict[str, Any], source: str) -> Any:
    if cls is RecipeSpec:
        return _recipe(values, source)
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"{source}: unknown field(s) {', '.join(f'{section}.{u}' for u in unknown)}; "
                          f"[{section}] has {', '.join(known)}")
    out = {}
    for name, value in values.items():
        kind = known[name].type
        where = f"{source}: {section}.{name}"
        if kind.startswith("tuple"):
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{where} must be a list, got {value!r}")
            inner = kind[len("tuple["):-len(", ...]")]
            value = tuple(_scalar(where, inner, v) for v in value)
        else:
            value = _scalar(where, kind, value)
        out[name] = value
    return cls(**out)


def _scalar(where: str, kind: str, value: Any) -> Any:
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{where} must be a finite number, got {value!r}")
        return float(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    raise AssertionError(f"spec field type {kind} not handled")


def _check(spec: StudySpec, source: str) -> StudySpec:
    """Range checks, each naming its field."""
    def bad(name: str, why: str) -> ConfigError:
        return ConfigError(f"{source}: {name} {why}")

    d, g, b, w, e, x = spec.data, spec.grid, spec.budgets, spec.window, spec.evaluation, spec.execution
    if d.shards and d.sources:
        raise bad("data.shards", "and data.sources are exclusive: give prepared shards or sources to prepare")
    if d.synth_av_fleet_share or d.synth_av_driver:
        from motionscale.synth.engine import SynthConfig
        from motionscale.synth.presets import parse_av_drivers

        if d.shards or d.sources:
            raise bad("data.synth_av_fleet_share", "applies to SUMO data the study makes, not to data.shards or "
                                                   "data.sources (make those with data synth --av-fleet-share)")
        try:
            SynthConfig(scenarios=1, av_fleet_share=d.synth_av_fleet_share,
                        av_driver=parse_av_drivers(d.synth_av_driver))
        except ConfigError as exc:
            raise bad("data.synth_av_fleet_share/synth_av_driver", f"refused: {exc}") from None
    for name in ("synth_scenarios",):
        if getattr(d, name) < 1:
            raise bad(f"data.{name}", f"must be >= 1, got {getattr(d, name)}")
    for name in ("max_agents", "max_roadgraph_segments", "max_traffic_lights", "workers", "synth_seed"):
        if getattr(d, name) < 0:
            raise bad(f"data.{name}", f"must be >= 0, got {getattr(d, name)}")
    if not d.synth_segment_seconds >= 1.2:
        raise bad("data.synth_segment_seconds", f"must be >= 1.2, got {d.synth_segment_seconds}")
    if not d.window_stride_s >= 0:
        raise bad("data.window_stride_s", f"must be >= 0 (0: one example per scene), got {d.window_stride_s}")
    if not 0 < d.val_fraction < 1:
        raise bad("data.val_fraction", f"must be in (0, 1), got {d.val_fraction}")
    from motionscale.examples.config import PRESETS
    if d.example_preset not in PRESETS:
        raise bad("data.example_preset", f"must be one of {sorted(PRESETS)}, got {d.example_preset!r}")
    for name in ("ratio", "width_multiple", "min_layers", "sizes_per_budget"):
        if getattr(g, name) < 1:
            raise bad(f"grid.{name}", f"must be >= 1, got {getattr(g, name)}")
    if g.max_layers < g.min_layers:
        raise bad("grid.max_layers", f"({g.max_layers}) must be >= grid.min_layers ({g.min_layers})")
    if g.sizes_per_budget < 3:
        raise bad("grid.sizes_per_budget", f"must be >= 3 (a parabola needs 3 sizes), got {g.sizes_per_budget}")
    if g.heads < 0:
        raise bad("grid.heads", f"must be >= 0, got {g.heads}")
    if any(r < 1 for r in g.exact_ratios) or len(set(g.exact_ratios)) != len(g.exact_ratios):
        raise bad("grid.exact_ratios", f"must be distinct integers >= 1, got {list(g.exact_ratios)}")
    if not b.flops:
        raise bad("budgets.flops", "must list at least one budget")
    if any(not c > 0 for c in b.flops) or len(set(b.flops)) != len(b.flops):
        raise bad("budgets.flops", f"must be distinct numbers > 0, got {list(b.flops)}")
    for name in ("guess_params", "guess_compute", "half_width_decades"):
        if not getattr(w, name) > 0:
            raise bad(f"window.{name}", f"must be > 0, got {getattr(w, name)}")
    if w.widen_sizes < 0 or w.max_widenings < 0:
        raise bad("window.widen_sizes" if w.widen_sizes < 0 else "window.max_widenings", "must be >= 0")
    if e.open_loop not in OPEN_LOOP_CHOICES:
        raise bad("evaluation.open_loop", f"must be one of {', '.join(OPEN_LOOP_CHOICES)}, got {e.open_loop!r}")
    if e.rollouts < 1 or e.modes < 1 or e.max_examples < 1 or e.plot_examples < 0:
        raise bad("evaluation.rollouts/modes/max_examples", "must be >= 1 (plot_examples >= 0)")
    if e.modes > e.rollouts:
        raise bad("evaluation.modes", f"({e.modes}) must not exceed evaluation.rollouts ({e.rollouts})")
    if not e.score_temperature > 0:
        raise bad("evaluation.score_temperature", f"must be > 0 (1: the plain shares), got {e.score_temperature}")
    if not spec.seeds.seeds or len(set(spec.seeds.seeds)) != len(spec.seeds.seeds) or min(spec.seeds.seeds) < 0:
        raise bad("seeds.seeds", f"must be distinct integers >= 0, got {list(spec.seeds.seeds)}")
    if x.executor not in EXECUTORS:
        raise bad("execution.executor", f"must be one of {', '.join(EXECUTORS)}, got {x.executor!r}")
    for name in ("threads_per_run",):
        if getattr(x, name) < 0:
            raise bad(f"execution.{name}", "must be >= 0")
    for name in ("slurm_timeout_min", "slurm_cpus_per_run", "slurm_array_parallelism"):
        if getattr(x, name) < 1:
            raise bad(f"execution.{name}", f"must be >= 1, got {getattr(x, name)}")
    if x.slurm_gpus_per_run < 0 or x.slurm_max_requeues < 0:
        raise bad("execution.slurm_gpus_per_run/slurm_max_requeues", "must be >= 0")
    if x.slurm_nodes < 1:
        raise bad("execution.slurm_nodes", f"must be >= 1, got {x.slurm_nodes}")
    if x.slurm_nodes > 1 and x.slurm_gpus_per_run < 1:
        raise bad("execution.slurm_nodes", f"({x.slurm_nodes}) > 1 needs GPUs (execution.slurm_gpus_per_run >= 1)")
    if x.slurm_mem_gb < 0:
        raise bad("execution.slurm_mem_gb", f"must be >= 0 (0: {MEM_GB_PER_CPU} GB per CPU), got {x.slurm_mem_gb}")
    from motionscale.study.gpus import gpu_type
    gpu_type(x.slurm_gpu, f"{source}: execution.slurm_gpu")
    if not 0 < x.gpu_mfu <= 1:
        raise bad("execution.gpu_mfu", f"must be in (0, 1], got {x.gpu_mfu}")
    if x.gpu_peak_flops < 0 or x.gpu_memory_gb < 0:
        raise bad("execution.gpu_peak_flops/gpu_memory_gb", "must be >= 0 (0: the slurm_gpu type's)")
    if spec.transfer.levels < 2:
        raise bad("transfer.levels", f"must be >= 2 (a ratio at two AV-loss levels), got {spec.transfer.levels}")
    if spec.transfer.points not in TRANSFER_POINTS:
        raise bad("transfer.points", f"must be one of {', '.join(TRANSFER_POINTS)}, got {spec.transfer.points!r}")
    if spec.transfer.abscissa not in TRANSFER_READINGS:
        raise bad("transfer.abscissa",
                  f"must be one of {', '.join(TRANSFER_READINGS)}, got {spec.transfer.abscissa!r}")
    if spec.transfer.enabled and len(b.flops) < MIN_TRANSFER_BUDGETS:
        raise bad("transfer.enabled", f"needs at least {MIN_TRANSFER_BUDGETS} budgets (a power law with a constant "
                                      f"through each variant's compute-optimal runs), budgets.flops has {len(b.flops)}")
    try:
        spec.closedloop.check(lambda name: f"closedloop.{name}")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    if spec.closedloop.enabled and (d.shards or d.sources) and not spec.closedloop.scenes:
        raise bad("closedloop.scenes", "must be given with closedloop.enabled: this study's data are not synthesised "
                                       "(scenario files or folders of any source)")
    return spec


OPEN_LOOP_CHOICES = ("all", "none", "largest-budget")
MIN_TRANSFER_BUDGETS = 4
EXECUTORS = ("local", "slurm")

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # A CPU mini-study sized for <= 20 minutes on 2 cores: tiny models (1k-20k params), small scene
    # inputs (E = 169), batch 16 (at batch 32 the larger models got too few steps: every band's
    # minimum sat at its smallest size), three budgets an octave apart, SUMO data for <= 5 epochs.
    "cpu-mini": {
        "data": {"synth_scenarios": 360, "synth_segment_seconds": 30.0},
        "grid": {"ratio": 16, "width_multiple": 2, "sizes_per_budget": 6, "max_layers": 4},
        "budgets": {"flops": [1.25e11, 2.5e11, 5e11]},
        "window": {"guess_params": 4e3, "guess_compute": 2.5e11, "guess_exponent": 0.63, "half_width_decades": 0.55,
                   "widen_sizes": 1, "max_widenings": 1},
        "recipe": {"batch": 16, "peak_lr": 2e-3, "min_lr": 2e-4, "warmup_steps": 3000, "max_epochs": 5.0,
                   "precision": "auto"},
        "evaluation": {"open_loop": "all", "rollouts": 16, "modes": 6, "max_examples": 32, "plot_examples": 1},
        "execution": {"threads_per_run": 1},
    },
    # The transfer study (§8) on CPU: cpu-mini's data and recipe, eight budgets an octave apart (2.1
    # decades, past cpu-mini's largest: the lower three bands' optimum lies below their smallest
    # size, so the fits' compute-optimal points are the upper five or six, and the chosen runs of
    # all eight span a decade of miles) x 5 sizes over ±0.4 decades about the same guessed optimum,
    # two seeds (each point the mean of two runs, paired by seed across the variants), no widening
    # and no open-loop metrics (only the AV loss is used): 80 runs with the AV in the targets, and
    # 16 without (each budget's compute-optimal shape, once per seed). The smallest size of the
    # largest band sees its 13.4k training examples 5.7 times (max_epochs 6).
    "cpu-mini-transfer": {
        "data": {"synth_scenarios": 360, "synth_segment_seconds": 30.0},
        "grid": {"ratio": 16, "width_multiple": 2, "sizes_per_budget": 5, "max_layers": 4},
        "budgets": {"flops": [7.8125e9, 1.5625e10, 3.125e10, 6.25e10, 1.25e11, 2.5e11, 5e11, 1e12]},
        "window": {"guess_params": 4e3, "guess_compute": 2.5e11, "guess_exponent": 0.63, "half_width_decades": 0.4,
                   "widen_sizes": 0, "max_widenings": 0},
        "recipe": {"batch": 16, "peak_lr": 2e-3, "min_lr": 2e-4, "warmup_steps": 3000, "max_epochs": 6.0,
                   "precision": "auto"},
        "evaluation": {"open_loop": "none"},
        "seeds": {"seeds": [0, 1]},
        "execution": {"threads_per_run": 1},
        "transfer": {"enabled": True, "levels": 5},
    },
    # The report's grid and recipe (§4): 7 budgets over two decades, 12 sizes each (84 models,
    # 0.90M-115M params), every model L layers of width 8 L or 16 L in both stacks (its two
    # width/depth ratios, together dense enough for 12 sizes a band), batch 512, 3000 warm-up steps
    # in every run (no cap), peak 2e-4 -> 2e-5, the paper examples (5 s history, 11 s future, 1.5 s
    # stride). The report lists neither its budgets nor its windows: these span its sizes with its
    # exponent. Its data, 541M training examples: a 30 s scenario gives 10 windows at the 1.5 s
    # stride, one example each (its 8 modeled agents are in it, not examples of their own), and 90 %
    # of the scenarios train, so 541M / (10 x 0.9) = 60.1M scenarios (docs/study.md, "The paper
    # preset's data", says what that costs). With fewer, the runs see their data more than
    # max_epochs times and the plan is refused unless recipe.allow_over_max_epochs.
    "paper": {
        "data": {"example_preset": "paper", "window_stride_s": 1.5, "max_agents": 0, "max_roadgraph_segments": 0,
                 "max_traffic_lights": 0, "synth_scenarios": 60_111_112, "synth_segment_seconds": 30.0},
        "grid": {"exact_ratios": [8, 16], "sizes_per_budget": 12, "max_layers": 48},
        "budgets": {"flops": [1e17, 2.3e17, 5.4e17, 1.26e18, 2.9e18, 6.9e18, 1.6e19]},
        "window": {"guess_params": 2.1e6, "guess_compute": 1e17, "guess_exponent": 0.63, "half_width_decades": 0.36,
                   "widen_sizes": 2, "max_widenings": 2},
        "recipe": {"batch": 512, "peak_lr": 2e-4, "min_lr": 2e-5, "warmup_steps": 3000, "warmup_cap": 0.0,
                   "max_epochs": 4.0, "precision": "bf16"},
        "evaluation": {"open_loop": "all", "rollouts": 64, "modes": 12, "max_examples": 2000, "plot_examples": 2},
        "execution": {"executor": "slurm", "threads_per_run": 0, "slurm_gpus_per_run": 1},
    },
    # One GPU, its data built beforehand on a CPU and carried (docs/study.md, "gpu-quick"): the
    # 360 SUMO scenarios of cpu-mini with smaller scene inputs (E = 85 tokens, so the packed shards
    # stay under 64 MiB), three budgets an octave apart x 5 sizes, each band's window narrow enough
    # that its smallest model sees its data at most 5 times, no widening (a widened size past the
    # small edge would exceed that), validation loss only (the open-loop metrics re-read the raw
    # scenarios, which are not carried), one run at a time with every core.
    "gpu-quick": {
        "data": {"synth_scenarios": 360, "synth_segment_seconds": 30.0, "max_agents": 16, "max_roadgraph_segments": 64,
                 "max_traffic_lights": 4},
        "grid": {"ratio": 16, "width_multiple": 2, "sizes_per_budget": 5, "max_layers": 4},
        "budgets": {"flops": [8.75e10, 1.75e11, 3.5e11]},
        "window": {"guess_params": 5e3, "guess_compute": 2.5e11, "guess_exponent": 0.63, "half_width_decades": 0.4,
                   "widen_sizes": 0, "max_widenings": 0},
        "recipe": {"batch": 16, "peak_lr": 2e-3, "min_lr": 2e-4, "max_epochs": 5.0, "precision": "auto"},
        "evaluation": {"open_loop": "none"},
        "execution": {"executor": "local", "threads_per_run": 0},
    },
}


def build_spec(values: dict[str, Any], source: str = "spec") -> StudySpec:
    """A checked spec from a parsed TOML table (``preset`` first, then the tables field by field)."""
    values = dict(values)
    name = values.pop("name", "study")
    preset = values.pop("preset", "")
    if not isinstance(name, str) or not isinstance(preset, str):
        raise ConfigError(f"{source}: name and preset must be strings")
    unknown = sorted(set(values) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) or field(s) {', '.join(unknown)}; "
                          f"sections are name, preset, {', '.join(f'[{s}]' for s in SECTIONS)}")
    base: dict[str, dict[str, Any]] = {}
    if preset:
        if preset not in PRESETS:
            raise ConfigError(f"{source}: preset must be one of {', '.join(PRESETS)}, got {preset!r}")
        base = {k: dict(v) for k, v in PRESETS[preset].items()}
    sections = {}
    for section, cls in SECTIONS.items():
        table = values.get(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: [{section}] must be a table")
        sections[section] = _coerce(section, cls, {**base.get(section, {}), **table}, source)
    return _check(StudySpec(name=name, preset=preset, **sections), source)


def load_spec(path: str | os.PathLike) -> StudySpec:
    """Read and check a study spec TOML file (:class:`ConfigError` naming the file and field)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the study spec: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        values = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return build_spec(values, str(path))


def preset_spec(name: str) -> StudySpec:
    """The preset ``name`` as a spec."""
    if name not in PRESETS:
        raise ConfigError(f"--preset must be one of {', '.join(PRESETS)}, got {name!r}")
    return build_spec({"name": name, "preset": name}, f"preset {name}")
