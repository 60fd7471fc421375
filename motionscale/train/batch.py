"""From a batch of example arrays (flat names as in ``Example.arrays()``) to model inputs and losses.

A batch is ``dict[str, Tensor]`` with a leading batch axis: ``<modality>/features [B, N, T, F]``
and ``<modality>/valid [B, N, T]`` for every scene input, and ``modeled/*`` for the M modeled
agents (``tokens``, ``token_valid``, ``valid``, ``object_type``, ``is_av`` ...).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor

from motionscale.data.scene import ObjectType
from motionscale.model.config import ModalitySpec, ModelConfig
from motionscale.model.motionlm import SceneInputs

LOSS_GROUPS = ("av", "vehicle", "pedestrian", "cyclist")
"""Per-type losses reported alongside the overall one (the AV apart from other vehicles)."""


def modality_names(arrays: Mapping[str, object]) -> list[str]:
    """Scene inputs present in a batch or example, in key order."""
    return [key[: -len("/features")] for key in arrays if key.endswith("/features") and not key.startswith("modeled/")]


def model_config_for(example: Mapping[str, object], *, vocab_size: int, **sizes) -> ModelConfig:
    """A :class:`ModelConfig` whose inputs match one example's arrays (no batch axis).

    ``sizes`` are ModelConfig fields such as ``layers``, ``width``, ``heads``, ``latent_queries``.
    """
    modalities = {}
    for name in modality_names(example):
        shape = tuple(example[f"{name}/features"].shape)
        n, t, f = shape if len(shape) == 3 else (shape[0], 1, shape[1])
        modalities[name] = ModalitySpec(feature_dim=int(f), num_elements=int(n), num_steps=int(t))
    agents, steps = tuple(example["modeled/tokens"].shape)
    return ModelConfig(vocab_size=vocab_size, num_agents=int(agents), num_steps=int(steps),
                       modalities=modalities, **sizes)


@dataclass
class ModelBatch:
    """Tensors the model and the loss consume."""

    scene: SceneInputs
    agent_types: Tensor
    agent_valid: Tensor
    tokens: Tensor
    token_valid: Tensor
    is_av: Tensor

    @property
    def size(self) -> int:
        """Examples in the batch."""
        return self.tokens.shape[0]


def to_model_batch(batch: Mapping[str, Tensor], modalities: list[str], device: torch.device | str = "cpu") -> ModelBatch:
    """Move a loader batch to ``device`` and cast it to what the model expects."""
    def get(key: str) -> Tensor:
        return batch[key].to(device, non_blocking=True)

    scene = {}
    for name in modalities:
        features, valid = get(f"{name}/features").float(), get(f"{name}/valid").bool()
        if features.dim() == 3:  # a time-less modality stored as [B, N, F]
            features, valid = features[:, :, None], valid[:, :, None]
        scene[name] = (features, valid)
    agent_valid = get("modeled/valid").bool()
    if "example_index" in batch:  # padding examples of a padded last batch (index -1) carry no loss
        agent_valid = agent_valid & (get("example_index") >= 0)[:, None]
    return ModelBatch(
        scene=scene,
        agent_types=get("modeled/object_type").long().clamp(0, len(ObjectType) - 1),
        agent_valid=agent_valid,
        tokens=get("modeled/tokens").long(),
        token_valid=get("modeled/token_valid").bool(),
        is_av=get("modeled/is_av").bool(),
    )


def loss_sums(logits: Tensor, batch: ModelBatch) -> dict[str, Tensor]:
    """Summed cross-entropy and valid-token counts, overall and per :data:`LOSS_GROUPS`.

    Returned as ``{"all": [sum, count], "av": [...], ...}`` (float tensors) so that sums can be
    all-reduced across ranks before dividing: the mean is then the same for any split of a batch.
    """
    ce = F.cross_entropy(logits.flatten(0, 2).float(), batch.tokens.flatten(), reduction="none").view(batch.tokens.shape)
    valid = batch.token_valid & batch.agent_valid[:, :, None]
    groups = {
        "all": valid,
        "av": valid & batch.is_av[:, :, None],
    }
    for name, code in (("vehicle", ObjectType.VEHICLE), ("pedestrian", ObjectType.PEDESTRIAN), ("cyclist", ObjectType.CYCLIST)):
        groups[name] = valid & ~batch.is_av[:, :, None] & (batch.agent_types == int(code))[:, :, None]
    return {name: torch.stack([(ce * mask).sum(), mask.sum().to(ce.dtype)]) for name, mask in groups.items()}
