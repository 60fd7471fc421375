"""The motion model: early-fusion scene encoder, joint motion-token decoder, exact accounting."""

from motionscale.model.config import ModalitySpec, ModelConfig
from motionscale.model.motionlm import MotionLM, token_loss

__all__ = ["ModalitySpec", "ModelConfig", "MotionLM", "token_loss"]
