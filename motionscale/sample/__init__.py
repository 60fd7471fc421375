"""Joint rollout sampling with the decoder's KV cache."""

from motionscale.sample.rollouts import SamplingConfig, sample_rollouts, top_p_sample

__all__ = ["SamplingConfig", "sample_rollouts", "top_p_sample"]
