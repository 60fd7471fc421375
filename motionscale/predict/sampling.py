"""Sample R joint rollouts of motion tokens per example, step by step through the KV cache."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from motionscale.errors import ConfigError
from motionscale.model.config import ModelConfig
from motionscale.model.motionlm import ModeledInputs, MotionLM, SceneInputs


@dataclass(frozen=True)
class SamplingConfig:
    """Nucleus sampling settings (the report's defaults: top-p 0.95, temperature 1)."""

    top_p: float = 0.95
    temperature: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.top_p <= 1.0:
            raise ConfigError(f"sampling.top_p must be in (0, 1], got {self.top_p}")
        if self.temperature <= 0.0:
            raise ConfigError(f"sampling.temperature must be > 0, got {self.temperature}")


def top_p_sample(logits: Tensor, cfg: SamplingConfig, generator: torch.Generator | None = None,
                 uniform: Tensor | None = None) -> Tensor:
    """One token per row of ``logits [..., V]`` from the smallest set whose probability >= top_p.

    Sampled by inverting the cumulative distribution of the tokens in descending probability with
    one uniform number per row (cheaper on CPU than ``torch.multinomial``, which draws an
    exponential per vocabulary entry): ``uniform [...]`` when given, else drawn from ``generator``.
    """
    flat = logits.reshape(-1, logits.shape[-1]).float()
    if cfg.temperature != 1.0:
        flat = flat / cfg.temperature
    probs = torch.softmax(flat, dim=-1)
    if uniform is None:
        uniform = torch.rand(probs.shape[0], generator=generator, device=probs.device)
    uniform = uniform.reshape(-1).to(probs.dtype)
    if cfg.top_p >= 1.0:
        tokens = _invert_cdf(probs, None, uniform)
    elif probs.device.type == "cpu":
        tokens = torch.from_numpy(_nucleus_token_cpu(probs.numpy(), cfg.top_p, uniform.numpy()))
    else:
        ranked, order = probs.sort(dim=-1, descending=True)
        tokens = _invert_cdf(_nucleus(ranked, cfg.top_p), order, uniform)
    return tokens.view(logits.shape[:-1])


def _nucleus_token_cpu(probs: np.ndarray, top_p: float, uniform: np.ndarray) -> np.ndarray:
    """The nucleus rule of :func:`top_p_sample` on CPU arrays ``probs [N, V]``, ``uniform [N]``.

    ``torch.sort`` always computes the permutation, and at V = 169 that costs ~18x numpy's
    values-only sort; so the probabilities are sorted alone, the CDF is inverted on them, and the
    token is the one holding the sampled probability (the lowest index among exact ties, where a
    sort's order is arbitrary anyway)."""
    ranked = np.sort(probs, axis=-1)[:, ::-1]
    kept = np.where(np.cumsum(ranked, axis=-1) - ranked < top_p, ranked, 0.0).astype(probs.dtype)
    cdf = np.cumsum(kept, axis=-1)
    index = np.minimum((cdf <= uniform[:, None] * cdf[:, -1:]).sum(axis=-1), probs.shape[-1] - 1)
    value = ranked[np.arange(probs.shape[0]), index]
    return np.argmax(probs == value[:, None], axis=-1)


def _nucleus(ranked: Tensor, top_p: float) -> Tensor:
    """Probabilities in descending order with those outside the nucleus zeroed: a token stays when
    the mass before it is below ``top_p`` (the most likely token always stays)."""
    return ranked * ((ranked.cumsum(dim=-1) - ranked) < top_p)


def _invert_cdf(probs: Tensor, order: Tensor | None, uniform: Tensor) -> Tensor:
    """The token of each row whose cumulative (unnormalised) mass first exceeds ``uniform`` times
    the row's total; ``order`` maps the columns of ``probs`` back to token ids."""
    cdf = probs.cumsum(dim=-1)
    index = torch.searchsorted(cdf, uniform[:, None] * cdf[:, -1:], right=True).clamp_max(cdf.shape[-1] - 1)
    return (index if order is None else order.gather(-1, index))[:, 0]


@torch.no_grad()
def sample_rollouts(
    model: MotionLM,
    scene: SceneInputs,
    agents: ModeledInputs,
    rollouts: int,
    cfg: SamplingConfig = SamplingConfig(),
    generator: torch.Generator | list[torch.Generator] | None = None,
    log_likelihood: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Tokens ``[B, R, M, T]`` of ``rollouts`` joint samples per example; with ``log_likelihood``
    also each agent's summed log-probability of its sampled tokens ``[B, R, M]`` under the model
    (temperature 1, no nucleus cut), conditioned as sampled, so summed over the agents it is the
    rollout's joint log-likelihood.

    The scene is encoded once per example; every step costs one cached decoder pass over the
    ``B x R x M`` new positions. Deterministic for a seeded ``generator`` on a fixed device, and
    nested: with the same generator state, the first r rollouts of a call for R are the rollouts
    of a call for r (so are those of consecutive calls for r and R - r). ``generator`` may be a
    list of one generator per example: each example's rollouts then depend on its own generator
    only, not on the batch it is in.
    """
    if rollouts < 1:
        raise ConfigError(f"rollouts must be >= 1, got {rollouts}")
    was_training = model.training
    model.eval()  # no dropout while sampling; the caller's mode is restored below
    try:
        tokens, total = _sample(model, scene, agents, rollouts, cfg, generator, log_likelihood)
        return (tokens, total) if log_likelihood else tokens
    finally:
        model.train(was_training)


def _sample(model: MotionLM, scene: SceneInputs, agents: ModeledInputs, rollouts: int, cfg: SamplingConfig,
            generator, log_likelihood: bool) -> tuple[Tensor, Tensor | None]:
    state = model.start_decode(model.encode(scene), agents, rollouts)
    b, m, steps = agents.types.shape[0], model.cfg.num_agents, model.cfg.num_steps
    device = agents.types.device
    # All uniforms up front, rollout-major: rollout r of every example takes the same numbers
    # whatever R is and however the rollouts are split into calls, so the first r rollouts of a
    # sample of R are exactly a sample of r (nested prefixes, for inference-compute sweeps).
    if isinstance(generator, (list, tuple)):
        if len(generator) != b:
            raise ConfigError(f"{len(generator)} generators for {b} examples")
        uniform = torch.stack([torch.rand(rollouts, steps, m, generator=g, device=device) for g in generator])
    else:
        uniform = torch.rand(rollouts, b, steps, m, generator=generator, device=device).transpose(0, 1)
    uniform = uniform.reshape(b * rollouts, steps, m)
    tokens = torch.empty(b * rollouts, m, steps, dtype=torch.long, device=device)
    total = torch.zeros(b * rollouts, m, device=device) if log_likelihood else None
    previous = None
    for t in range(steps):
        logits = model.decode_step(state, previous)
        previous = top_p_sample(logits, cfg, uniform=uniform[:, t])
        tokens[:, :, t] = previous
        if log_likelihood:
            total += torch.log_softmax(logits.float(), dim=-1).gather(-1, previous[..., None])[..., 0]
    return tokens.view(b, rollouts, m, steps), None if total is None else total.view(b, rollouts, m)


def measure_sampling_flops(cfg: ModelConfig, rollouts: int) -> int:
    """The model FLOPs of sampling ``rollouts`` rollouts of one example, measured: every call of a
    stack matrix while :func:`sample_rollouts` runs is counted from its real input shape by a
    forward hook (``2 x rows x in x out``; the sampler runs without autograd, where the FLOP
    counter cannot attribute modules), plus the attention products as the cached decode computes
    them (analytic, as for training). Comparable with
    :attr:`motionscale.model.accounting.InferenceFlops.model`."""
    from motionscale.model.accounting import dummy_batch

    model = MotionLM(cfg).eval()
    scene, agents, _ = dummy_batch(cfg)
    counted = [0]

    def count(module, inputs, output):
        counted[0] += 2 * inputs[0].numel() * module.out_features

    hooks = [module.register_forward_hook(count) for name, module in model.named_modules()
             if isinstance(module, torch.nn.Linear) and name.startswith(("encoder.", "decoder."))]
    try:
        sample_rollouts(model, scene, agents, rollouts, generator=torch.Generator().manual_seed(0))
    finally:
        for hook in hooks:
            hook.remove()
    stack = counted[0]
    d, e, agents_m = cfg.width, cfg.scene_tokens, cfg.num_agents
    attention = cfg.layers * 4 * d * e * e + rollouts * cfg.layers * sum(
        4 * d * agents_m * (t + 1) * agents_m + 4 * d * agents_m * e for t in range(cfg.num_steps))
    return int(stack + attention)
