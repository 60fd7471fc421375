"""Model configuration: one plain dataclass; every size of a sweep is one config away."""

from __future__ import annotations

from dataclasses import dataclass, field

from motionscale.errors import ConfigError


@dataclass(frozen=True)
class ModalitySpec:
    """One scene input: ``[B, num_elements, num_steps, feature_dim]`` features plus a validity mask.

    Time-less inputs (the roadgraph) use ``num_steps = 1``. ``scales`` (one per feature) turn
    the input normalisation on: the model reads ``features / scales``; ``None`` (the configs of
    runs saved before this field existed) reads the raw features.
    """

    feature_dim: int
    num_elements: int
    num_steps: int = 1
    scales: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.scales is None:
            return
        scales = tuple(float(s) for s in self.scales)  # JSON gives a list back
        if len(scales) != self.feature_dim or not all(s > 0 for s in scales):
            raise ConfigError(f"model.modalities: {len(scales)} scales for {self.feature_dim} features, all must be "
                              f"positive; got {scales}")
        object.__setattr__(self, "scales", scales)


SCENE_ENCODINGS = ("per_element", "per_step")
"""``per_element``: one scene token per agent, roadgraph segment and traffic light, its whole
history folded into its features by the input projection (the report's 673 context tokens);
``per_step``: one token per element and history step (E grows with the history length)."""

STATE_FEATURES = 6
"""Width of a modeled agent's state vector (:func:`motionscale.model.motionlm.modeled_state`)."""

MAX_LAYERS = 1024
MAX_WIDTH = 16384
MAX_TOKENS = 2**20
"""Largest depth per stack, width, and scene or decoder sequence a :class:`ModelConfig` accepts:
far beyond any model this toolkit trains (the largest language models use ~100 layers of width
~12 000), so a size above them is a typo, refused by field before anything is counted or built."""


def default_modalities() -> dict[str, ModalitySpec]:
    """The three inputs of the report's scene context S, shaped as the ``womd`` example preset
    builds them (64 agents x 11 steps, 512 roadgraph segments, 16 signals x 11 steps: with one
    token per element and one global token, E = 593; ``tests/test_model.py`` checks them
    against a real example)."""
    return {
        "agents": ModalitySpec(feature_dim=15, num_elements=64, num_steps=11),
        "roadgraph": ModalitySpec(feature_dim=30, num_elements=512, num_steps=1),
        "traffic_lights": ModalitySpec(feature_dim=14, num_elements=16, num_steps=11),
    }


@dataclass(frozen=True)
class ModelConfig:
    """Encoder-decoder sizes. ``layers`` is L, the depth of *each* stack (n = m = L).

    ``scene_encoding`` is one of :data:`SCENE_ENCODINGS`. ``global_tokens`` learned tokens join
    the scene tokens (always valid, so a query never meets an all-masked scene). The rows of
    ``agent_modality`` are the context agents with the M modeled agents first: decoder slot ``m``
    is bound to row ``m`` (its encoded token and its current state reach the slot's inputs).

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
    scene_encoding: str = "per_element"
    global_tokens: int = 1
    agent_modality: str = "agents"
    modalities: dict[str, ModalitySpec] = field(default_factory=default_modalities)

    def __post_init__(self) -> None:
        for name in ("layers", "width", "vocab_size", "num_agents", "num_steps", "num_agent_types"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"model.{name} must be a positive integer, got {value!r}")
        if self.heads < 0 or self.latent_queries < 0 or self.global_tokens < 0:
            raise ConfigError("model.heads, model.latent_queries and model.global_tokens must be >= 0")
        for name, bound in (("layers", MAX_LAYERS), ("width", MAX_WIDTH), ("heads", MAX_WIDTH),
                            ("latent_queries", MAX_TOKENS), ("num_agents", MAX_TOKENS), ("num_steps", MAX_TOKENS)):
            if getattr(self, name) > bound:
                raise ConfigError(f"model.{name} {getattr(self, name)} is above the largest accepted, {bound}")
        if self.scene_encoding not in SCENE_ENCODINGS:
            raise ConfigError(f"model.scene_encoding must be one of {SCENE_ENCODINGS}, got {self.scene_encoding!r}")
        if self.width % self.num_heads:
            raise ConfigError(f"model.width {self.width} is not divisible by model.heads {self.num_heads}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"model.dropout must be in [0, 1), got {self.dropout}")
        if not self.modalities:
            raise ConfigError("model.modalities must name at least one scene input")
        agents = self.modalities.get(self.agent_modality)
        if agents is None:
            raise ConfigError(f"model.agent_modality {self.agent_modality!r} is not among the scene inputs "
                              f"{list(self.modalities)}: the modeled agents must be bound to their scene rows")
        for fields, name, tokens in (("model.modalities", "scene tokens E", self.input_tokens),
                                     ("model.num_agents x model.num_steps", "decoder tokens D", self.decoder_tokens)):
            if tokens > MAX_TOKENS:
                raise ConfigError(f"{fields}: {tokens} {name} is above the largest accepted, {MAX_TOKENS}")
        if agents.num_elements < self.num_agents:
            raise ConfigError(f"model.modalities[{self.agent_modality!r}] has {agents.num_elements} rows, fewer than "
                              f"the {self.num_agents} modeled agents bound to its first rows")

    def modality_tokens(self, spec: ModalitySpec) -> int:
        """Scene tokens one modality contributes under :attr:`scene_encoding`."""
        return spec.num_elements * (spec.num_steps if self.scene_encoding == "per_step" else 1)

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
        return self.latent_queries or self.input_tokens

    @property
    def input_tokens(self) -> int:
        """Scene tokens before any latent compression (global tokens included)."""
        return sum(self.modality_tokens(m) for m in self.modalities.values()) + self.global_tokens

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
