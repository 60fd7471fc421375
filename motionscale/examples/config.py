"""Settings of the training-example builder, with the ``womd`` and ``paper`` presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from motionscale.errors import ConfigError
from motionscale.tokens.tokenizer import TokenizerConfig, action_stride

DEFAULT_MODALITIES: tuple[str, ...] = ("agents", "roadgraph", "traffic_lights")


@dataclass(frozen=True)
class ExampleConfig:
    """How a scene and a current step become one fixed-size example (docs/examples.md)."""

    name: str = "womd"
    """Preset name, recorded for tracing."""
    history_steps: int = 11
    """Scene steps of agent / traffic-light history, including the current step."""
    future_steps: int = 16
    """Action steps (tokens) to predict after the current step."""
    scene_steps_per_second: float = 10.0
    """Rate the scenes must have (a scene at another rate is skipped)."""
    window_stride_s: float | None = None
    """None: one example per scene at its own ``current_index``; else slide the current step
    over the scene every this many seconds (every window with full history and future)."""
    num_modeled_agents: int = 8
    """M: agents whose future tokens are targets."""
    include_av: bool = True
    """Model the AV (first); False leaves it in the context only (cross-agent transfer study)."""
    max_agents: int = 64
    """S_a: context agents (the modeled ones first, then nearest the AV)."""
    max_roadgraph_segments: int = 512
    """S_r: roadgraph segments nearest the AV."""
    roadgraph_segment_length: float = 5.0
    """Polylines are cut into equal chords no longer than this many metres."""
    max_traffic_lights: int = 16
    """S_tls: signal-controlled lanes nearest the AV."""
    max_route_segments: int = 32
    """S_route: chords of the planning route from the AV's foot point on, in path order (the
    ``route`` input; 32 chords of 5 m reach 160 m, the 8 s horizon at 20 m/s)."""
    route_segment_length: float = 5.0
    """The route is cut into chords of this many metres."""
    modalities: tuple[str, ...] = DEFAULT_MODALITIES
    """Registered featurisers to run (:mod:`motionscale.examples.modalities`), in this order."""
    tokens: TokenizerConfig = field(default_factory=TokenizerConfig)
    """The motion tokenizer producing the targets."""

    def __post_init__(self) -> None:
        positive_ints = ("history_steps", "future_steps", "num_modeled_agents", "max_agents",
                         "max_roadgraph_segments", "max_traffic_lights", "max_route_segments")
        for name in positive_ints:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"examples.{name} must be a positive integer, got {value!r}")
        if self.num_modeled_agents > self.max_agents:
            raise ConfigError(
                f"examples.num_modeled_agents ({self.num_modeled_agents}) must not exceed "
                f"examples.max_agents ({self.max_agents}): modeled agents are context agents too"
            )
        if not self.roadgraph_segment_length > 0:
            raise ConfigError(f"examples.roadgraph_segment_length must be positive, got {self.roadgraph_segment_length}")
        if not self.route_segment_length > 0:
            raise ConfigError(f"examples.route_segment_length must be positive, got {self.route_segment_length}")
        if self.window_stride_s is not None and not self.window_stride_s > 0:
            raise ConfigError(f"examples.window_stride_s must be positive or None, got {self.window_stride_s}")
        if not isinstance(self.tokens, TokenizerConfig):
            raise ConfigError("examples.tokens must be a TokenizerConfig")
        action_stride(self.tokens, self.scene_steps_per_second)
        from motionscale.examples.modalities import MODALITIES

        unknown = [m for m in self.modalities if m not in MODALITIES]
        if unknown or len(set(self.modalities)) != len(self.modalities):
            raise ConfigError(
                f"examples.modalities must be distinct names among {sorted(MODALITIES)}, got {list(self.modalities)}"
            )

    @property
    def action_stride(self) -> int:
        """Scene steps per action (token) step."""
        return action_stride(self.tokens, self.scene_steps_per_second)

    @property
    def future_span(self) -> int:
        """Scene steps from the current step to the last target."""
        return self.future_steps * self.action_stride

    def planner(self) -> ExampleConfig:
        """The examples of the route-conditioned planner fine-tune (the report §5.2): these
        settings with the ``route`` input added and the AV as the one modeled agent (M = 1)."""
        modalities = self.modalities if "route" in self.modalities else (*self.modalities, "route")
        return self.replace(modalities=modalities, num_modeled_agents=1, include_av=True)

    def replace(self, **changes: Any) -> ExampleConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, ExampleConfig] = {
    # WOMD: 1 s of history + the current step at 10 Hz, 8 s future = 16 tokens at 2 Hz.
    "womd": ExampleConfig(name="womd"),
    # The report: 5 s of history + the current step, 11 s future = 22 tokens; windows slide
    # every 1.5 s over 30 s segments. Its 673 context tokens: 128 agents + 512 roadgraph
    # segments + 32 traffic lights + 1 global token (one token per element).
    "paper": ExampleConfig(name="paper", history_steps=51, future_steps=22, window_stride_s=1.5,
                           max_agents=128, max_traffic_lights=32),
}


def preset(name: str, **changes: Any) -> ExampleConfig:
    """The preset ``name`` (``womd`` or ``paper``), optionally with fields changed."""
    try:
        base = PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown examples preset {name!r}; presets are {sorted(PRESETS)}") from None
    return base.replace(**changes) if changes else base
