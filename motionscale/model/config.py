"""Model configuration: one plain dataclass; every size of a sweep is one config away."""

from __future__ import annotations

from dataclasses import dataclass, field

from motionscale.errors import ConfigError


@dataclass(frozen=True)
class ModalitySpec:
    """One scene input: ``[B, num_elements, num_steps, feature_dim]`` features plus a validity mask.

    Time-less inputs (the roadgraph) use ``num_steps = 1``.
    """

    feature_dim: int
    num_elements: int
    num_steps: int = 1

    @property
    def num_tokens(self) -> int:
        """Scene tokens this modality contributes (elements x steps)."""
        return self.num_elements * self.num_steps


def default_modalities() -> dict[str, ModalitySpec]:
    """The three inputs of the report's scene context S, shaped as the ``womd`` example preset
    builds them (64 agents x 11 steps, 512 roadgraph segments, 16 signals x 11 steps: E = 1392;
    ``tests/test_model.py`` checks them against a real example)."""
    return {
        "agents": ModalitySpec(feature_dim=15, num_elements=64, num_steps=11),
        "roadgraph": ModalitySpec(feature_dim=30, num_elements=512, num_steps=1),
        "traffic_lights": ModalitySpec(feature_dim=14, num_elements=16, num_steps=11),
    }


@dataclass(frozen=True)
class ModelConfig:
    """Encoder-decoder sizes. ``layers`` is L, the depth of *each* stack (n = m = L).

    ``heads = 0`` picks heads of size 64 where the width allows: the largest divisor of ``width``
    not above ``width // 64`` (at least one head). Measured on CPU (bench/model_step.py, d = 256):
    size-64 heads train 1.2x faster in fp32 and 2.4x faster in bf16 than size-16 heads, whose
    SDPA backward dominates the step. ``latent_queries
    > 0`` compresses the scene tokens to that many learned queries before the encoder stack
    (Wayformer's latent query option; off by default, as in the report).
    """

    layers: int = 5
    width: int = 80
    heads: int = 0
    vocab_size: int = 169
    num_agents: int = 8
    num_steps: int = 16
    num_agent_types: int = 5
    latent_queries: int = 0
    dropout: float = 0.0
    modalities: dict[str, ModalitySpec] = field(default_factory=default_modalities)

    def __post_init__(self) -> None:
        for name in ("layers", "width", "vocab_size", "num_agents", "num_steps", "num_agent_types"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"model.{name} must be a positive integer, got {value!r}")
        if self.heads < 0 or self.latent_queries < 0:
            raise ConfigError("model.heads and model.latent_queries must be >= 0")
        if self.width % self.num_heads:
            raise ConfigError(f"model.width {self.width} is not divisible by model.heads {self.num_heads}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"model.dropout must be in [0, 1), got {self.dropout}")
        if not self.modalities:
            raise ConfigError("model.modalities must name at least one scene input")

    @property
    def num_heads(self) -> int:
        """Attention heads actually used."""
        if self.heads:
            return self.heads
        heads = max(1, self.width // 64)
        while self.width % heads:
            heads -= 1
        return heads

    @property
    def scene_tokens(self) -> int:
        """E: tokens the encoder stack attends over (latent queries when compression is on)."""
        return self.latent_queries or sum(m.num_tokens for m in self.modalities.values())

    @property
    def input_tokens(self) -> int:
        """Scene tokens before any latent compression."""
        return sum(m.num_tokens for m in self.modalities.values())

    @property
    def decoder_tokens(self) -> int:
        """D = M x T: the flattened agent-time sequence of the decoder."""
        return self.num_agents * self.num_steps

    @classmethod
    def from_ratio(cls, layers: int, ratio: int = 16, **overrides) -> "ModelConfig":
        """A model of depth ``layers`` and width ``ratio * layers`` (the report's ratios: 8, 16)."""
        if ratio < 1:
            raise ConfigError(f"width-to-depth ratio must be a positive integer, got {ratio}")
        return cls(layers=layers, width=ratio * layers, **overrides)
