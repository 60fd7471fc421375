"""Fine-tuning a pretrained multi-agent run into a route-conditioned planner (``train --init RUN``).

The report (§5.2) turns each model of its scaling series into an AV policy: the model is
fine-tuned to predict the AV alone (M = 1) with an extra input, the planning route, on the same
compute budget for every size (1e15 FLOPs; :data:`FINETUNE_BUDGETS`; the budget when none is
given is :func:`finetune_budget`). Here the fine-tune is an ordinary budgeted run whose model
starts from the init run's weights:

- the data are shards prepared for the planner (``data prepare --planner``: the ``route``
  modality added, the AV the one modeled agent); everything else the weights depend on (token
  grid, horizon, sizes of the other scene inputs, model sizes) must be the init run's, and is
  refused by name otherwise; ``train --init`` takes the model sizes and the batch from the init
  run unless given;
- parameters are matched by name: same name and shape are loaded; the route's input projection
  is new (initialised as in any run); the modality-type table is loaded row by row for the
  inputs both models have, the route's row new; a parameter of the init run the new model lacks
  is dropped. What was loaded, new, partly loaded and dropped is printed and kept in config.json;
- the summary records both budgets: the init run's pretraining budget and FLOPs next to this
  run's (fine-tune) budget and FLOPs, and the init run's path.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from motionscale.errors import ConfigError, MotionscaleError
from motionscale.io import read_json

FINETUNE_BUDGETS: dict[str, float] = {"report": 1e15, "cpu": 1e12}
"""Fine-tune budgets, the same for every model size: the report's, and the CPU preset
(:func:`finetune_budget`)."""

MODEL_SIZES = ("layers", "width", "heads", "latent_queries", "input_scaling")
"""Train settings that shape the weights: a fine-tune must have its init run's."""

INHERITED = (*MODEL_SIZES, "batch")
"""Train settings ``train --init`` takes from the init run unless given: its model sizes and batch."""

_MODALITY_TYPE = "modality_type"


@dataclass(frozen=True)
class InitReport:
    """How a model's parameters were filled from an init run's checkpoint."""

    loaded: list[str] = field(default_factory=list)
    new: list[str] = field(default_factory=list)
    partial: dict[str, str] = field(default_factory=dict)
    dropped: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON: the names (and, for partial loads, what was loaded)."""
        return {"loaded": self.loaded, "new": self.new, "partial": self.partial, "dropped": self.dropped}

    def lines(self) -> list[str]:
        """One line per kind, for the terminal."""
        return [f"loaded {len(self.loaded)} tensors",
                f"new: {', '.join(self.new) or 'none'}",
                *(f"partly loaded: {name} ({what})" for name, what in self.partial.items()),
                f"dropped: {', '.join(self.dropped) or 'none'}"]


def finetune_budget(pretraining_budgets: Iterable[float] | None = None) -> float:
    """The fine-tune budget in FLOPs when none is given, the same for every model size.

    - One fine-tune (``train --init RUN``, no ``pretraining_budgets``): ``FINETUNE_BUDGETS["cpu"]``,
      1e12, one decade below the smallest CPU study budget (1e13; 1e12 FLOPs are ~290 steps of
      batch 16 for the demo's L2 d64 planner).
    - A study's fine-tunes (``pretraining_budgets``: the budgets of its runs): a tenth of the
      smallest, one decade below it.

    The report fine-tunes on 1e15 FLOPs, three decades below its smallest pretraining budget; three
    decades below a CPU budget would leave a handful of optimiser steps.
    """
    if pretraining_budgets is None:
        return FINETUNE_BUDGETS["cpu"]
    budgets = [float(b) for b in pretraining_budgets]
    if not budgets:
        raise ConfigError("no pretraining budget to take the fine-tune budget from (no finished run)")
    return min(budgets) / 10


def finetune_settings(init_dir: str | os.PathLike, values: dict[str, Any]) -> dict[str, Any]:
    """The train settings of a fine-tune from ``init_dir``: the init run's :data:`INHERITED`
    settings and the default budget (:func:`finetune_budget`), overridden by ``values``."""
    return {**init_settings(init_dir), "budget_flops": finetune_budget(), **values, "init": os.fspath(init_dir)}


def init_settings(init_dir: str | os.PathLike) -> dict[str, Any]:
    """The :data:`INHERITED` settings of the init run's saved train config."""
    from motionscale.train.checkpoint import load_run_config

    saved = load_run_config(init_dir).to_dict()
    return {name: saved[name] for name in INHERITED if name in saved}


def check_planner_examples(examples, source: str) -> None:
    """Refuse example configs that are not the planner's: ``route`` among the inputs and the AV
    as the only modeled agent."""
    if "route" not in examples.modalities:
        raise ConfigError(f"{source}: train --init fine-tunes a route-conditioned planner, but the examples have no "
                          f"route input (modalities {list(examples.modalities)}); prepare them with "
                          "`motionscale data prepare --planner`")
    if examples.num_modeled_agents != 1 or not examples.include_av:
        raise ConfigError(f"{source}: a planner models the AV only (examples.num_modeled_agents = 1, include_av), "
                          f"the examples have num_modeled_agents = {examples.num_modeled_agents}, include_av = "
                          f"{examples.include_av}; prepare them with `motionscale data prepare --planner`")


def check_compatible(config, init_dir: str | os.PathLike, init_examples, examples, init_model, model) -> None:
    """Refuse a fine-tune whose weights could not be the init run's: other model sizes, token
    grid, horizon, step rate or sizes of a scene input both have, naming the first that differs."""
    init_train = init_settings(init_dir)
    for name, value in ((n, v) for n, v in init_train.items() if n in MODEL_SIZES):
        if getattr(config, name, value) != value:
            raise ConfigError(f"train.{name} is {getattr(config, name)!r}, the init run {init_dir} has {value!r}: "
                              "a fine-tune keeps its init run's model sizes (leave the setting out)")
    tokens_init, tokens_now = dataclasses.asdict(init_examples.tokens), dataclasses.asdict(examples.tokens)
    for name in tokens_init:
        if tokens_init[name] != tokens_now[name]:
            raise ConfigError(f"examples.tokens.{name}: the init run has {tokens_init[name]!r}, the shards "
                              f"{tokens_now[name]!r}")
    for name in ("future_steps", "scene_steps_per_second"):
        if getattr(init_examples, name) != getattr(examples, name):
            raise ConfigError(f"examples.{name}: the init run has {getattr(init_examples, name)!r}, the shards "
                              f"{getattr(examples, name)!r}")
    for name, spec in init_model.modalities.items():
        mine = model.modalities.get(name)
        if mine is None or (mine.feature_dim, mine.num_elements, mine.num_steps) != (
                spec.feature_dim, spec.num_elements, spec.num_steps):
            raise ConfigError(f"the scene input {name!r} of the init run is {spec}, the shards' is {mine}: prepare "
                              "the planner shards with the init run's sizes (--max-agents, --max-roadgraph-segments, "
                              "--max-traffic-lights, the same preset)")


def load_init_weights(model: torch.nn.Module, init_state: dict[str, torch.Tensor], init_modalities: list[str],
                      modalities: list[str]) -> InitReport:
    """Fill ``model`` from an init run's ``state_dict`` by name (module docstring); a tensor of
    the same name and another shape is refused by name."""
    report = InitReport()
    own = model.state_dict()
    with torch.no_grad():
        for name, tensor in own.items():
            if name not in init_state:
                report.new.append(name)
            elif name == _MODALITY_TYPE:
                rows = [(modalities.index(m), init_modalities.index(m)) for m in modalities if m in init_modalities]
                for mine, theirs in rows:
                    tensor[mine] = init_state[name][theirs]
                fresh = [m for m in modalities if m not in init_modalities]
                report.partial[name] = (f"rows of {', '.join(m for m in modalities if m in init_modalities)} loaded"
                                        + (f", {', '.join(fresh)} new" if fresh else ""))
            elif init_state[name].shape != tensor.shape:
                raise ConfigError(f"parameter {name}: the init run's is {tuple(init_state[name].shape)}, this model's "
                                  f"{tuple(tensor.shape)}")
            else:
                tensor.copy_(init_state[name])
                report.loaded.append(name)
    report.dropped.extend(name for name in init_state if name not in own)
    return report


def init_record(init_dir: str | os.PathLike, report: InitReport) -> dict[str, Any]:
    """What config.json and the summary keep of the init run: its path, its pretraining budget
    and FLOPs (from its summary.json: the init run must have finished) and the load report."""
    root = Path(init_dir).resolve()
    summary_path = root / "summary.json"
    if not summary_path.exists():
        raise MotionscaleError(f"{root}: the init run has no summary.json; finish it first "
                               f"(`motionscale train --resume {init_dir}`)")
    summary = read_json(summary_path, "the init run's summary")
    return {"run": str(root), "pretrain_budget_flops": summary["budget_flops"],
            "pretrain_flops": summary["flops_spent"], "pretrain_params": summary["params"],
            "parameters": report.as_dict()}


def print_report(init_dir: str | os.PathLike, report: InitReport) -> None:
    """The load report on stderr."""
    print(f"motionscale: fine-tuning from {init_dir}:", file=sys.stderr)
    for line in report.lines():
        print(f"  {line}", file=sys.stderr)
