"""Training examples: a scene and a current step as fixed-size arrays in the AV-centred frame.

:func:`build_examples` turns a scene into examples (or typed :class:`Skipped` results);
:class:`ExampleConfig` and :func:`preset` (``womd``, ``paper``) say how; new input modalities
are added with :func:`register_modality`.
"""

from motionscale.examples.builder import (
    Example,
    ModeledAgents,
    SceneExample,
    Skipped,
    SkipReason,
    build_example,
    build_examples,
    stack_arrays,
    window_currents,
)
from motionscale.examples.config import PRESETS, ExampleConfig, preset
from motionscale.examples.modalities import MODALITIES, FrameContext, Modality, register_modality

__all__ = [
    "MODALITIES", "PRESETS", "Example", "ExampleConfig", "FrameContext", "Modality", "ModeledAgents",
    "SceneExample", "SkipReason", "Skipped", "build_example", "build_examples", "preset", "register_modality",
    "stack_arrays", "window_currents",
]
