"""From a batch of example arrays (flat names as in ``Example.arrays()``) to model inputs and losses.

A batch is ``dict[str, Tensor]`` with a leading batch axis: ``<modality>/features [B, N, T, F]``
and ``<modality>/valid [B, N, T]`` for every scene input, and ``modeled/*`` for the M modeled
agents (``tokens``, ``token_valid``, ``valid``, ``object_type``, ``is_av`` ...).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Mapping

import torch
from torch import Tensor

from motionscale.data.scene import agent_group
from motionscale.errors import SchemaError
from motionscale.examples.config import ExampleConfig
from motionscale.model.config import ModalitySpec, ModelConfig
from motionscale.model.loss import loss_sums
from motionscale.model.motionlm import ModeledInputs, SceneInputs, modeled_state


def modality_names(arrays: Mapping[str, object]) -> list[str]:
    """Scene inputs present in a batch or example, in key order."""
    return [key[: -len("/features")] for key in arrays if key.endswith("/features") and not key.startswith("modeled/")]


def model_config_for(example: Mapping[str, object], *, vocab_size: int, input_scaling: bool = False,
                     **sizes) -> ModelConfig:
    """A :class:`ModelConfig` whose inputs match one example's arrays (no batch axis).

    ``input_scaling`` gives every input the fixed per-feature scales declared with its modality
    (:func:`motionscale.examples.modalities.register_modality`), which the model divides by.
    ``sizes`` are ModelConfig fields such as ``layers``, ``width``, ``heads``, ``latent_queries``.
    """
    from motionscale.examples.modalities import MODALITIES

    modalities = {}
    for name in modality_names(example):
        shape = tuple(example[f"{name}/features"].shape)
        n, t, f = shape if len(shape) == 3 else (shape[0], 1, shape[1])
        scales = None
        if input_scaling:
            if name not in MODALITIES:
                raise SchemaError(f"input scaling: the examples hold {name!r}, which is not a registered modality",
                                  field=f"{name}/features")
            scales = MODALITIES[name].scales
        modalities[name] = ModalitySpec(feature_dim=int(f), num_elements=int(n), num_steps=int(t), scales=scales)
    agents, steps = tuple(example["modeled/tokens"].shape)
    return ModelConfig(vocab_size=vocab_size, num_agents=int(agents), num_steps=int(steps),
                       modalities=modalities, **sizes)


def modalities_for(config: ExampleConfig) -> dict[str, ModalitySpec]:
    """The scene inputs (rows, steps, feature width) that examples built with ``config`` hold, in
    order: what a model for them takes, without building an example."""
    from motionscale.examples.modalities import MODALITIES

    specs = {}
    for name in config.modalities:
        rows, steps, features = MODALITIES[name].shape(config)
        specs[name] = ModalitySpec(feature_dim=features, num_elements=rows, num_steps=steps)
    return specs


@dataclass
class ModelBatch:
    """Tensors the model and the loss consume: ``scene``, the modeled ``agents``, target
    ``tokens [B, M, T]``, the loss ``mask [B, M, T]`` (valid targets of real agents) and the
    agent ``groups [B, M]`` (:func:`~motionscale.data.scene.agent_group`)."""

    scene: SceneInputs
    agents: ModeledInputs
    tokens: Tensor
    mask: Tensor
    groups: Tensor

    @property
    def size(self) -> int:
        """Examples in the batch."""
        return self.tokens.shape[0]


def to_model_batch(batch: Mapping[str, Tensor], modalities: list[str], device: torch.device | str = "cpu") -> ModelBatch:
    """Move a loader batch to ``device`` and cast it to what the model expects. The agent groups
    are looked up where the batch is (the host, for a loader's batch) and moved with it, so the
    group table is never copied to the device."""
    def raw(key: str) -> Tensor:
        try:
            return batch[key]
        except KeyError:
            raise SchemaError(f"the examples have no {key!r}: they were prepared by an older motionscale; "
                              f"run `motionscale data prepare` again", field=key) from None

    def get(key: str) -> Tensor:
        return raw(key).to(device, non_blocking=True)

    scene = {}
    for name in modalities:
        features, valid = get(f"{name}/features").float(), get(f"{name}/valid").bool()
        if features.dim() == 3:  # a time-less modality stored as [B, N, F]
            features, valid = features[:, :, None], valid[:, :, None]
        scene[name] = (features, valid)
    agent_valid = get("modeled/valid").bool()
    if "example_index" in batch:  # padding examples of a padded last batch (index -1) carry no loss
        agent_valid = agent_valid & (get("example_index") >= 0)[:, None]
    types, is_av = get("modeled/object_type").long(), get("modeled/is_av").bool()
    agents = ModeledInputs(
        types=types, valid=agent_valid, is_av=is_av,
        state=modeled_state(get("modeled/current_xy").float(), get("modeled/current_heading").float(),
                            get("modeled/reference_delta").float()))
    groups = agent_group(raw("modeled/is_av"), raw("modeled/object_type")).to(device, non_blocking=True)
    return ModelBatch(scene=scene, agents=agents, tokens=get("modeled/tokens").long(),
                      mask=get("modeled/token_valid").bool() & agent_valid[:, :, None], groups=groups)


def drop_av_history(batch: ModelBatch, drop: Tensor, agent_modality: str = "agents") -> ModelBatch:
    """``batch`` with the AV's past hidden in the examples where ``drop [B]`` (bool) is True: in
    the agent modality, the AV's row (row ``m`` is modeled slot ``m``, and the AV is the slot with
    ``is_av``) is zero — its ``valid`` feature column included — and invalid at every history step
    before the current (last) one. Kept: the current step (the AV's pose and velocity now), every
    other row, the other inputs and the modeled agents' states (with the reference delta that the
    Verlet targets are offsets from), so the targets stay predictable. An example whose modeled
    agents hold no AV is kept whole. A new batch: the tensors of ``batch`` are not written to."""
    features, valid = batch.scene[agent_modality]
    steps, slots = valid.shape[2], batch.agents.is_av.shape[1]
    av_slot = batch.agents.is_av & drop.to(valid.device)[:, None]
    hidden = av_slot[:, :, None] & (torch.arange(steps, device=valid.device) < steps - 1)  # [B, M, T]
    # Only the modeled slots' rows can be the AV's: masking just those, in a copy, costs under
    # half of a mask over every row (batch 512, one CPU thread).
    features, valid = features.clone(), valid.clone()
    features[:, :slots].masked_fill_(hidden[..., None], 0.0)
    valid[:, :slots] &= ~hidden
    return replace(batch, scene={**batch.scene, agent_modality: (features, valid)})


def batch_loss_sums(logits: Tensor, batch: ModelBatch) -> dict[str, Tensor]:
    """:func:`motionscale.model.loss.loss_sums` of a batch's logits."""
    return loss_sums(logits, batch.tokens, batch.mask, batch.groups)
