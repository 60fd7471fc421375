"""Discrete motion tokens: MotionLM's Verlet-wrapped per-step displacement deltas.

:class:`VerletTokenizer` turns agent trajectories into tokens (greedy, error-minimising) and
back (exactly, on the grid); :func:`motion_targets` cuts what it needs out of scene tracks.
"""

from motionscale.tokens.tokenizer import (
    FRAMES,
    Encoded,
    MotionTargets,
    TokenizerConfig,
    VerletTokenizer,
    action_stride,
    motion_targets,
    previous_displacement,
)

__all__ = [
    "FRAMES", "Encoded", "MotionTargets", "TokenizerConfig", "VerletTokenizer", "action_stride",
    "motion_targets", "previous_displacement",
]
