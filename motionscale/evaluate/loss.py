"""The cross-entropy of any checkpoint on any shards, overall and per agent group, with and
without parts of the scene (ablations).

The shards may be built with another example config than the run's — the AV modeled when the run
excluded it (cross-agent transfer), another window stride, other data — as long as the model can
read them: the same token grid, horizon and modeled-agent count, and the same scene input sizes.
Anything else is refused naming the field.

An ablation hides inputs from the model by turning their validity off (never by zeroing
features, which a model reads as "an agent at the origin"):

- ``roadgraph``, ``traffic_lights`` (or any scene input by name): every element of that input;
- ``other_agents``: the context agents that are not modeled (the modeled agents' own rows stay,
  their decoder slots are bound to them);
- ``scene``: all of the above at once.

The AV flag of the modeled agents (the decoder's AV embedding) is presented as the data has it,
except to a run trained without the AV among its targets: that run never trained the flag's AV
row, so it reads the AV as the ordinary vehicle it learned from (``av_flag="auto"``; ``"data"``
and ``"hidden"`` force either). The agent groups, and so the AV loss, are the data's either way.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from motionscale.errors import ConfigError

OTHER_AGENTS = "other_agents"
WHOLE_SCENE = "scene"


def check_readable(run_examples, shard_examples, model_cfg, shard_inputs: dict) -> None:
    """Refuse shards the model cannot read, naming the first field that differs."""
    tokens_run, tokens_shards = dataclasses.asdict(run_examples.tokens), dataclasses.asdict(shard_examples.tokens)
    for name in tokens_run:
        if tokens_run[name] != tokens_shards[name]:
            raise ConfigError(f"examples.tokens.{name}: the run has {tokens_run[name]!r}, the shards "
                              f"{tokens_shards[name]!r}; the model predicts another token grid")
    for name in ("future_steps", "num_modeled_agents", "scene_steps_per_second"):
        if getattr(run_examples, name) != getattr(shard_examples, name):
            raise ConfigError(f"examples.{name}: the run has {getattr(run_examples, name)!r}, the shards "
                              f"{getattr(shard_examples, name)!r}")
    if set(shard_inputs) != set(model_cfg.modalities):
        raise ConfigError(f"examples.modalities: the model reads {sorted(model_cfg.modalities)}, the shards hold "
                          f"{sorted(shard_inputs)}")
    for name, spec in model_cfg.modalities.items():
        if shard_inputs[name] != dataclasses.replace(spec, scales=None):  # sizes only: the scales are the model's
            raise ConfigError(f"the scene input {name!r} of the shards is {shard_inputs[name]}, the model's is {spec}")


def ablate(batch, names: list[str]):
    """A copy of a :class:`~motionscale.model.inputs.ModelBatch` with the named inputs hidden."""
    scene = dict(batch.scene)
    hidden = set(names)
    if WHOLE_SCENE in hidden:
        hidden = (set(scene) - {"agents"}) | {OTHER_AGENTS}
    for name in hidden - {OTHER_AGENTS}:
        features, valid = scene[name]
        if name == "agents":
            raise ConfigError("ablate other_agents, not agents: the modeled agents' own rows are part of the task")
        scene[name] = (features, valid.clone().fill_(False))
    if OTHER_AGENTS in hidden:
        features, valid = scene["agents"]
        valid = valid.clone()
        valid[:, batch.agents.valid.shape[1]:] = False
        scene["agents"] = (features, valid)
    return dataclasses.replace(batch, scene=scene)


AV_FLAG_CHOICES = ("auto", "data", "hidden")


def hide_av_flag(batch):
    """A copy of a :class:`~motionscale.model.inputs.ModelBatch` whose modeled agents all carry the
    non-AV flag (groups unchanged, so the AV's loss is still reported as the AV's)."""
    agents = dataclasses.replace(batch.agents, is_av=batch.agents.is_av.clone().fill_(False))
    return dataclasses.replace(batch, agents=agents)


def resolve_av_flag(av_flag: str, run_examples) -> str:
    """``data`` or ``hidden`` for ``av_flag`` (``auto``: hidden when the run excluded the AV)."""
    if av_flag not in AV_FLAG_CHOICES:
        raise ConfigError(f"av_flag must be one of {', '.join(AV_FLAG_CHOICES)}, got {av_flag!r}")
    if av_flag == "auto":
        return "data" if run_examples.include_av else "hidden"
    return av_flag


def ablation_names(model_cfg) -> list[str]:
    """What can be ablated for this model."""
    return [WHOLE_SCENE, OTHER_AGENTS, *(n for n in model_cfg.modalities if n != model_cfg.agent_modality)]


def evaluate_loss(run_dir, shards_dir, *, split: str = "validation", ablations: list[str] = (), batch_size: int = 32,
                  device: str = "cpu", av_flag: str = "auto") -> dict[str, Any]:
    """``{"loss": {val_loss, val_loss_<group>...}, "ablations": {name: {...}}, "examples": n,
    "av_flag": "data"|"hidden"}`` of the run's checkpoint on ``split`` of the shards: the trainer's
    validation pass, once per ablation (``av_flag``: see the module docstring)."""
    import torch

    from motionscale.model.inputs import modalities_for
    from motionscale.shards import open_shards
    from motionscale.shards.loader import ShardLoader
    from motionscale.train.checkpoint import load_run
    from motionscale.train.runtime import Distributed
    from motionscale.train.step import validation_loss

    run = load_run(run_dir, device)
    flag = resolve_av_flag(av_flag, run.examples)
    shards = open_shards(shards_dir)
    check_readable(run.examples, shards.config, run.model.cfg, modalities_for(shards.config))
    unknown = [a for a in ablations if a not in ablation_names(run.model.cfg)]
    if unknown:
        raise ConfigError(f"--ablate {','.join(unknown)}: choose among {', '.join(ablation_names(run.model.cfg))}")
    loader = ShardLoader(shards, split=split, batch_size=batch_size, seed=0, shuffle=False, remainder="pad")
    alone = Distributed(rank=0, world_size=1, device=torch.device(device))

    def loss(names=()) -> dict[str, float]:
        def transform(batch):
            batch = ablate(batch, list(names)) if names else batch
            return hide_av_flag(batch) if flag == "hidden" else batch

        return validation_loss(run.model, loader, list(run.model.cfg.modalities), precision="fp32", max_batches=0,
                               dist_info=alone, transform=transform)

    return {"examples": int(shards.split(split).size), "split": split, "av_flag": flag, "loss": loss(),
            "ablations": {name: loss([name]) for name in ablations}}
