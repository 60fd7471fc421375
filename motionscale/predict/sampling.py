"""Sample R joint rollouts of motion tokens per example, step by step through the KV cache.

One rule on every device: the uniforms come from CPU generators (moved to the model's device once
per call), and the nucleus token is chosen by the same steps on the CPU (numpy, the fast path)
and elsewhere (torch, :func:`_nucleus_token_torch`), tested token-identical on the CPU. A GPU
can still differ from the CPU where its logits round differently and a uniform falls within that
rounding of a boundary of the distribution.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from motionscale.errors import ConfigError
from motionscale.model.config import ModelConfig
from motionscale.model.motionlm import ModeledInputs, MotionLM, SceneEncoding, SceneInputs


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
    exponential per vocabulary entry): ``uniform [...]`` when given, else drawn from ``generator``
    (on the generator's device, default the CPU, then moved to the logits').
    """
    flat = logits.reshape(-1, logits.shape[-1]).float()
    if cfg.temperature != 1.0:
        flat = flat / cfg.temperature
    probs = torch.softmax(flat, dim=-1)
    if uniform is None:
        uniform = torch.rand(probs.shape[0], generator=generator, device=_generator_device(generator))
    uniform = uniform.reshape(-1).to(probs.device, probs.dtype)
    if cfg.top_p >= 1.0:
        tokens = _invert_cdf(probs, uniform)
    elif probs.device.type == "cpu":
        tokens = torch.from_numpy(_nucleus_token_cpu(probs.numpy(), cfg.top_p, uniform.numpy()))
    else:
        tokens = _nucleus_token_torch(probs, cfg.top_p, uniform)
    return tokens.view(logits.shape[:-1])


def _generator_device(generator: torch.Generator | None) -> torch.device:
    return generator.device if generator is not None else torch.device("cpu")


def _nucleus_token_cpu(probs: np.ndarray, top_p: float, uniform: np.ndarray) -> np.ndarray:
    """The nucleus rule of :func:`top_p_sample` on CPU arrays ``probs [N, V]``, ``uniform [N]``.

    ``torch.sort`` always computes the permutation, and at V = 169 that costs ~18x numpy's
    values-only sort; so the probabilities are sorted alone, the CDF is inverted on them, and the
    token is the one holding the sampled probability (the lowest index among exact ties, where a
    sort's order is arbitrary anyway). One cumulative sum serves both the nucleus and its CDF:
    summed in order over descending probabilities, the mass before each token never decreases
    (rounding is monotone), so the nucleus is the first ``size`` tokens, and its CDF is the
    cumulative mass up to its last token: the very float32 sums that a second cumulative sum over
    the kept tokens gives."""
    ranked = np.sort(probs, axis=-1)[:, ::-1]
    mass = np.cumsum(ranked, axis=-1)
    size = (mass - ranked < top_p).sum(axis=-1)
    rows = np.arange(probs.shape[0])
    total = mass[rows, size - 1]
    # uniform < 1 puts the index inside the nucleus; the clamp only guards uniform = 1
    index = np.minimum((mass <= (uniform * total)[:, None]).sum(axis=-1), size - 1)
    value = ranked[rows, index]
    return np.argmax(probs == value[:, None], axis=-1)


def _nucleus_token_torch(probs: Tensor, top_p: float, uniform: Tensor) -> Tensor:
    """The rule of :func:`_nucleus_token_cpu` in torch, on any device (no host sync), as defined:
    sorted probabilities, the nucleus (a token stays when the mass before it is below ``top_p``),
    the inverted CDF of the kept ones by a second cumulative sum (torch's sums are not ordered
    float32 sums, which the CPU path's one-sum shortcut relies on), and the lowest token index
    holding the sampled probability."""
    ranked = probs.sort(dim=-1, descending=True).values
    kept = torch.where(ranked.cumsum(dim=-1) - ranked < top_p, ranked, 0.0)
    cdf = kept.cumsum(dim=-1)
    index = (cdf <= uniform[:, None] * cdf[:, -1:]).sum(dim=-1).clamp_max(probs.shape[-1] - 1)
    value = ranked.gather(-1, index[:, None])
    return (probs == value).to(torch.uint8).argmax(dim=-1)


def _invert_cdf(probs: Tensor, uniform: Tensor) -> Tensor:
    """The token of each row whose cumulative (unnormalised) mass first exceeds ``uniform`` times
    the row's total."""
    cdf = probs.cumsum(dim=-1)
    return torch.searchsorted(cdf, uniform[:, None] * cdf[:, -1:], right=True).clamp_max(cdf.shape[-1] - 1)[:, 0]


@torch.no_grad()
def sample_rollouts(
    model: MotionLM,
    scene: SceneInputs,
    agents: ModeledInputs,
    rollouts: int,
    cfg: SamplingConfig = SamplingConfig(),
    generator: torch.Generator | list[torch.Generator] | None = None,
    log_likelihood: bool = False,
    encoding: SceneEncoding | None = None,
) -> Tensor | tuple[Tensor, Tensor]:
    """Tokens ``[B, R, M, T]`` of ``rollouts`` joint samples per example; with ``log_likelihood``
    also each agent's summed log-probability of its sampled tokens ``[B, R, M]`` under the model
    (temperature 1, no nucleus cut), conditioned as sampled, so summed over the agents it is the
    rollout's joint log-likelihood.

    The scene is encoded once per example (``encoding``: its :func:`encode_scene`, for a caller
    sampling the same scenes in several calls); every step costs one cached decoder pass over the
    ``B x R x M`` new positions. Deterministic for a seeded ``generator``, and nested: with the
    same generator state, the first r rollouts of a call for R are the rollouts of a call for r
    (so are those of consecutive calls for r and R - r). ``generator`` may be a list of one
    generator per example: each example's rollouts then depend on its own generator only, not on
    the batch it is in. The uniforms are drawn on the generators' device (the CPU for CPU
    generators, whatever the model's) and moved to the model's once, so a CPU generator gives a
    model on a GPU the random numbers it gives one on the CPU.
    """
    if rollouts < 1:
        raise ConfigError(f"rollouts must be >= 1, got {rollouts}")
    with _evaluating(model):
        tokens, total = _sample(model, encoding if encoding is not None else model.encode(scene), agents, rollouts, cfg, generator,
                                log_likelihood)
    return (tokens, total) if log_likelihood else tokens


@torch.no_grad()
def encode_scene(model: MotionLM, scene: SceneInputs) -> SceneEncoding:
    """The scene's encoding as :func:`sample_rollouts` makes it (eval mode, no autograd; the
    model's mode restored), to pass to several calls on the same scenes."""
    with _evaluating(model):
        return model.encode(scene)


@contextmanager
def _evaluating(model: MotionLM) -> Iterator[None]:
    """``model`` without dropout inside: its modules in training mode switched to eval, and back
    after. A model already in eval mode (a planner, every replan) is left as it is: a scan of its
    modules costs ~8x less than ``eval()`` and ``train()``, which set every module's mode."""
    training = [module for module in model.modules() if module.training]
    for module in training:
        module.training = False
    try:
        yield
    finally:
        for module in training:
            module.training = True


def _sample(model: MotionLM, encoding: SceneEncoding, agents: ModeledInputs, rollouts: int, cfg: SamplingConfig,
            generator, log_likelihood: bool) -> tuple[Tensor, Tensor | None]:
    state = model.start_decode(encoding, agents, rollouts)
    b, m, steps = agents.types.shape[0], model.cfg.num_agents, model.cfg.num_steps
    device = agents.types.device
    # All uniforms up front, rollout-major: rollout r of every example takes the same numbers
    # whatever R is and however the rollouts are split into calls, so the first r rollouts of a
    # sample of R are exactly a sample of r (nested prefixes, for inference-compute sweeps).
    if isinstance(generator, (list, tuple)):
        if len(generator) != b:
            raise ConfigError(f"{len(generator)} generators for {b} examples")
        uniform = torch.stack([torch.rand(rollouts, steps, m, generator=g, device=g.device) for g in generator])
    else:
        uniform = torch.rand(rollouts, b, steps, m, generator=generator,
                             device=_generator_device(generator)).transpose(0, 1)
    uniform = uniform.reshape(b * rollouts, steps, m).to(device)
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
