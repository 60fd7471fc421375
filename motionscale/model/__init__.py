"""The motion model: early-fusion scene encoder, joint motion-token decoder, exact accounting.

``MotionLM`` and ``token_loss`` are imported on first use, so that the CLI (which imports
``motionscale.model.commands``) starts without loading torch.
"""

from motionscale.model.config import ModalitySpec, ModelConfig

__all__ = ["ModalitySpec", "ModelConfig", "MotionLM", "token_loss"]


def __getattr__(name: str):
    if name in ("MotionLM", "token_loss"):
        from motionscale.model import motionlm

        return getattr(motionlm, name)
    raise AttributeError(f"module 'motionscale.model' has no attribute {name!r}")
