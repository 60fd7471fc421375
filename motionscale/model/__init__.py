"""The motion model: early-fusion scene encoder, joint motion-token decoder, exact accounting.

``MotionLM``, ``ModeledInputs`` and the loss are imported on first use, so that the CLI (which imports
``motionscale.model.commands``) starts without loading torch.
"""

from motionscale.model.config import ModalitySpec, ModelConfig

__all__ = ["ModalitySpec", "ModelConfig", "ModeledInputs", "MotionLM", "loss_sums", "token_loss"]


def __getattr__(name: str):
    if name in ("MotionLM", "ModeledInputs"):
        from motionscale.model import motionlm

        return getattr(motionlm, name)
    if name in ("loss_sums", "token_loss"):
        from motionscale.model import loss

        return getattr(loss, name)
    raise AttributeError(f"module 'motionscale.model' has no attribute {name!r}")
