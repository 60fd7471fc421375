"""Parameters and FLOPs, counted the way the report counts them (its Appendix A).

Conventions: a multiply-add is 2 FLOPs; N ("non-embedding parameters") counts the attention and
FFN matrices of the encoder and decoder stacks only — not embeddings, LayerNorms, the
per-modality input projections or the output head; the forward FLOPs formula counts the same
matrices plus the attention score/value products. Training compute is ``C = 3 x forward FLOPs x
examples seen`` (forward + backward at twice the forward), the convention used wherever C appears.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode

from motionscale.errors import ConfigError
from motionscale.model.config import STATE_FEATURES, ModelConfig
from motionscale.model.motionlm import ModeledInputs, MotionLM

TRAIN_FLOPS_MULTIPLIER = 3


def params_formula(n: int, m: int, d: int) -> int:
    """Non-embedding parameters ``(12 n + 16 m) d^2`` for n encoder and m decoder layers."""
    return (12 * n + 16 * m) * d * d


def forward_flops_formula(n: int, m: int, d: int, scene_tokens: int, decoder_tokens: int) -> int:
    """Forward FLOPs per example ``n (24 E d^2 + 4 d E^2) + m (28 D d^2 + 4 d D^2 + 4 E d^2 + 4 d D E)``."""
    e, dd = scene_tokens, decoder_tokens
    return n * (24 * e * d * d + 4 * d * e * e) + m * (28 * dd * d * d + 4 * d * dd * dd + 4 * e * d * d + 4 * d * dd * e)


def sample_flops_per_rollout(cfg: ModelConfig, rollouts: int = 1) -> int:
    """FLOPs of one joint rollout decoded with the KV cache, the encoder counted once per example.

    With ``rollouts`` samples per example the encoder and the cross-attention keys/values are
    shared, so they are divided among them; ``rollouts = 1`` charges them whole.
    The parts are those of :func:`inference_flops`.
    """
    flops = inference_flops(cfg, rollouts)
    return (flops.encoder + flops.cross_kv) // rollouts + flops.decoder_per_rollout


def attention_flops(cfg: ModelConfig) -> int:
    """The attention score and value products of one forward pass: ``4 d E^2`` per encoder
    layer, ``4 d D^2 + 4 d D E`` per decoder layer (part of :func:`forward_flops_formula`)."""
    d, e, dd = cfg.width, cfg.scene_tokens, cfg.decoder_tokens
    return cfg.layers * (4 * d * e * e) + cfg.layers * (4 * d * dd * dd + 4 * d * dd * e)


@dataclass(frozen=True)
class InferenceFlops:
    """FLOPs of sampling R rollouts of one example as the sampler spends them (Appendix A
    conventions: stack matrices and attention products; a multiply-add is 2).

    ``encoder``: the scene encoder, once per example; ``cross_kv``: the decoder layers'
    cross-attention keys and values of the scene tokens, once per example (shared by the
    rollouts); ``decoder_per_rollout``: one KV-cached rollout, per step t (M new positions)
    ``28 M d^2`` of projections and FFN, ``4 d M (t+1) M`` of self-attention and ``4 d M E`` of
    cross-attention scores/values, per layer; ``aggregation``: the NMS + k-means of the modes
    (:func:`aggregation_flops`).
    """

    rollouts: int
    encoder: int
    cross_kv: int
    decoder_per_rollout: int
    aggregation: int

    @property
    def model(self) -> int:
        """What the model spends: encoder and cross K/V once, the decoder per rollout."""
        return self.encoder + self.cross_kv + self.rollouts * self.decoder_per_rollout

    @property
    def total(self) -> int:
        """Model plus aggregation."""
        return self.model + self.aggregation


def aggregation_flops(rollouts: int, modes: int, agents: int, steps: int, iterations: int = 3,
                      marginal: bool = True) -> int:
    """Arithmetic of aggregating R rollouts into K modes: endpoint distances (``8 R^2`` per
    agent: two differences, two squares, a sum, a max), greedy NMS coverage (``2 R^2`` per centre
    per group) and the k-means rounds (``4 R K F`` for the distances and ``2 R K F`` for the means,
    F = 2 T coordinates per agent of a group). Marginal aggregation clusters each agent alone (M
    groups of one agent), joint clusters one group of M agents."""
    groups, per_group = (agents, 1) if marginal else (1, agents)
    r, k = rollouts, min(modes, rollouts)
    features = 2 * steps * per_group
    distances = 8 * r * r * per_group
    nms = k * 2 * r * r
    kmeans = (iterations + 1) * 4 * r * k * features + iterations * 2 * r * k * features
    return groups * (distances + nms + kmeans)


def inference_flops(cfg: ModelConfig, rollouts: int, modes: int = 6, *, iterations: int = 3,
                    marginal: bool = True) -> InferenceFlops:
    """The :class:`InferenceFlops` of ``rollouts`` samples of one example, aggregated into ``modes``."""
    n = m = cfg.layers
    d, e, agents = cfg.width, cfg.scene_tokens, cfg.num_agents
    decoder = m * sum(28 * agents * d * d + 4 * d * agents * (t + 1) * agents + 4 * d * agents * e
                      for t in range(cfg.num_steps))
    return InferenceFlops(rollouts=rollouts, encoder=n * (24 * e * d * d + 4 * d * e * e), cross_kv=m * 4 * e * d * d,
                          decoder_per_rollout=decoder,
                          aggregation=aggregation_flops(rollouts, modes, agents, cfg.num_steps, iterations, marginal))


def _is_stack_matrix(name: str, model: MotionLM) -> bool:
    module_name, _, leaf = name.rpartition(".")
    module = model.get_submodule(module_name) if module_name else model
    if not isinstance(module, torch.nn.Linear) or leaf != "weight":
        return False
    return name.startswith(("encoder.", "decoder."))


def count_parameters(model: MotionLM) -> dict[str, int]:
    """``non_embedding`` (attention + FFN matrices of both stacks, comparable with
    :func:`params_formula`), ``norms``, ``other`` (embeddings, input projections, head, latents)
    and ``total`` parameters of ``model``."""
    stack = norms = total = 0
    for name, p in model.named_parameters():
        total += p.numel()
        if _is_stack_matrix(name, model):
            stack += p.numel()
        elif ".norm" in name or name.startswith(("encoder_norm", "decoder_norm", "latent_norm")):
            norms += p.numel()
    return {"non_embedding": stack, "norms": norms, "other": total - stack - norms, "total": total}


def parameter_counts(cfg: ModelConfig) -> dict[str, int]:
    """The :func:`count_parameters` of ``MotionLM(cfg)`` from the configuration alone, nothing
    built: the stack matrices ``(12 n + 16 m) d^2``; the LayerNorms (2 d each: 2 per encoder block,
    3 per decoder block, the two final ones and the latent one); and the rest: input projections
    (with bias), time, modality, global and latent vectors, the latent attention, the token, step,
    type and AV embeddings, the agent and state bindings and the output head."""
    d, layers = cfg.width, cfg.layers
    per_step = cfg.scene_encoding == "per_step"
    latent = cfg.latent_queries > 0
    stack = params_formula(layers, layers, d)
    norms = 2 * d * (2 * layers + 3 * layers + 2 + latent)
    scene = sum((spec.feature_dim * (1 if per_step else spec.num_steps) + 1) * d
                + (spec.num_steps * d if per_step else 0) for spec in cfg.modalities.values())
    scene += (len(cfg.modalities) + cfg.global_tokens) * d + (cfg.latent_queries * d + 4 * d * d if latent else 0)
    embeddings = (cfg.vocab_size + 1 + cfg.num_steps + cfg.num_agent_types + 2) * d
    decoder_inputs = embeddings + d * d + (STATE_FEATURES + 1) * d
    other = scene + decoder_inputs + d * cfg.vocab_size
    return {"non_embedding": stack, "norms": norms, "other": other, "total": stack + norms + other}


def dummy_batch(cfg: ModelConfig, batch: int = 1, device: str | torch.device = "cpu"):
    """All-valid random inputs of the configured shapes: ``(scene, agents, tokens)`` with
    agent 0 the AV."""
    g = torch.Generator().manual_seed(0)
    scene = {
        name: (torch.randn(batch, s.num_elements, s.num_steps, s.feature_dim, generator=g).to(device),
               torch.ones(batch, s.num_elements, s.num_steps, dtype=torch.bool, device=device))
        for name, s in cfg.modalities.items()
    }
    is_av = torch.zeros(batch, cfg.num_agents, dtype=torch.bool)
    is_av[:, 0] = True
    agents = ModeledInputs(
        types=torch.randint(1, cfg.num_agent_types, (batch, cfg.num_agents), generator=g).to(device),
        valid=torch.ones(batch, cfg.num_agents, dtype=torch.bool, device=device),
        is_av=is_av.to(device),
        state=torch.randn(batch, cfg.num_agents, STATE_FEATURES, generator=g).to(device))
    tokens = torch.randint(0, cfg.vocab_size, (batch, cfg.num_agents, cfg.num_steps), generator=g).to(device)
    return scene, agents, tokens


@dataclass
class MeasuredFlops:
    """A forward pass measured with ``torch.utils.flop_counter`` plus analytic attention.

    ``stack_matmul`` are the counted matrix products inside the encoder/decoder blocks;
    ``attention`` the score and value products (``4 d L_q L_k`` per attention), computed
    analytically because the counter does not see CPU ``scaled_dot_product_attention``;
    ``other_matmul`` the input projections, latent compression and output head, which the
    report's formula leaves out.
    """

    stack_matmul: int
    attention: int
    other_matmul: int

    @property
    def comparable(self) -> int:
        """What the Appendix A formula counts: stack matrices + attention products."""
        return self.stack_matmul + self.attention

    @property
    def total(self) -> int:
        """Everything, including what the formula leaves out."""
        return self.comparable + self.other_matmul


def measure_forward_flops(cfg: ModelConfig) -> MeasuredFlops:
    """Run one forward pass of a batch of one under the FLOP counter, on torch's ``meta`` device:
    shapes only, so no weight or activation is allocated, whatever the size. The counted products
    are those of the ``Linear`` layers (the attention products, which ``meta`` runs as plain
    matrix products and CPU ``scaled_dot_product_attention`` hides, are counted analytically)."""
    with torch.device("meta"):
        model = MotionLM(cfg).eval()
    scene, agents, tokens = dummy_batch(cfg, device="meta")
    counter = FlopCounterMode(display=False, depth=None)
    with counter:  # grad mode on: the module tracker needs autograd-tracked inputs
        model(scene, agents, tokens)
    per_module = counter.get_flop_counts()
    # Leaf Linear layers are attributed by their full path wherever they are called from.
    linear = {name: sum(per_module.get(f"MotionLM.{name}", {}).values())
              for name, module in model.named_modules() if isinstance(module, torch.nn.Linear)}
    stack = sum(flops for name, flops in linear.items() if name.startswith(("encoder.", "decoder.")))
    return MeasuredFlops(stack_matmul=int(stack), attention=int(attention_flops(cfg)),
                         other_matmul=int(sum(linear.values()) - stack))


def model_info(cfg: ModelConfig, *, measure: bool = True) -> dict[str, int | float | str]:
    """The numbers ``motionscale model info`` prints for one configuration, counted from the
    configuration (:func:`parameter_counts`; the measured FLOPs on the ``meta`` device), so no
    size is ever built in memory."""
    counted = parameter_counts(cfg)
    n = m = cfg.layers
    forward = forward_flops_formula(n, m, cfg.width, cfg.scene_tokens, cfg.decoder_tokens)
    info: dict[str, int | float | str] = {
        "layers": cfg.layers, "width": cfg.width, "heads": cfg.num_heads,
        "scene_encoding": cfg.scene_encoding,
        "scene_tokens": cfg.scene_tokens,
        "scene_tokens_by_input": {**{name: cfg.modality_tokens(spec) for name, spec in cfg.modalities.items()},
                                  "global": cfg.global_tokens},
        "decoder_tokens": cfg.decoder_tokens,
        "params_formula": params_formula(n, m, cfg.width),
        "params_counted_non_embedding": counted["non_embedding"],
        "params_norms": counted["norms"],
        "params_embeddings_projections_head": counted["other"],
        "params_total": counted["total"],
        "forward_flops_formula": forward,
        "attention_flops_share": attention_flops(cfg) / forward,
        "train_flops_per_example": TRAIN_FLOPS_MULTIPLIER * forward,
        "train_flops_convention": "3 x forward FLOPs per example (forward + backward = 2 x forward)",
        "sample_flops_per_rollout": sample_flops_per_rollout(cfg),
        "inference_flops_per_example": {str(r): inference_flops(cfg, r).total for r in (1, 16, 64, 1024)},
    }
    if measure:
        measured = measure_forward_flops(cfg)
        info["forward_flops_measured"] = measured.comparable
        info["forward_flops_measured_total"] = measured.total
        info["forward_flops_measured_note"] = (
            "block matmuls counted by torch.utils.flop_counter + attention products counted analytically "
            "(the counter does not see CPU scaled_dot_product_attention); _total adds input projections and head")
        info["forward_flops_relative_difference"] = measured.comparable / forward - 1.0
    return info


BYTES_PER_VALUE = 4
"""Weights, gradients and optimiser moments are counted as fp32 (and activations, unless bf16)."""


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes a model needs (:func:`memory_estimate`), by part; ``total`` is what is checked."""

    weights: int
    gradients: int
    optimizer: int
    activations: int

    @property
    def total(self) -> int:
        """All parts together."""
        return self.weights + self.gradients + self.optimizer + self.activations


def memory_estimate(cfg: ModelConfig, batch: int, *, training: bool, activation_bytes: int = BYTES_PER_VALUE,
                    attention_weights: bool = True) -> MemoryEstimate:
    """A simple estimate of the memory of ``cfg``, from its sizes alone (nothing built).

    Training (``training=True``): the fp32 weights, their gradients, AdamW's two moments, and the
    activations a backward pass keeps for ``batch`` examples, ``activation_bytes`` each: per
    encoder layer ``16 E d`` values (plus ``H E^2`` attention weights with ``attention_weights``:
    CPU attention keeps them, the fused GPU kernels do not), per decoder layer ``24 D d`` (plus
    ``H (D^2 + D E)``), and the logits ``2 D V`` with their gradient. On CPU it matches the peak
    memory of a training step within ~10% (fp32, d = 80 to 1024). Inference
    (``training=False``): the weights twice, the model and the checkpoint's state dict being
    loaded into it; sampling has its own budget.
    """
    weights = BYTES_PER_VALUE * parameter_counts(cfg)["total"]
    if not training:
        return MemoryEstimate(weights=2 * weights, gradients=0, optimizer=0, activations=0)
    e, dd, d, heads = cfg.scene_tokens, cfg.decoder_tokens, cfg.width, cfg.num_heads * attention_weights
    per_example = (cfg.layers * (16 * e * d + heads * e * e) + cfg.layers * (24 * dd * d + heads * (dd * dd + dd * e))
                   + 2 * dd * cfg.vocab_size)
    return MemoryEstimate(weights=weights, gradients=weights, optimizer=2 * weights,
                          activations=activation_bytes * batch * per_example)


def available_memory(device: str | torch.device = "cpu") -> int | None:
    """Bytes free for a new allocation on ``device``: a CUDA device's free memory, else the
    machine's ``MemAvailable`` (``/proc/meminfo``; ``os.sysconf`` where there is none); None when
    neither can be read."""
    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _size(count: int) -> str:
    """Bytes in GiB, or MiB below one GiB."""
    return f"{count / 2**30:.3g} GiB" if count >= 2**30 else f"{count / 2**20:.3g} MiB"


def check_memory(cfg: ModelConfig, *, batch: int = 0, training: bool, device: str | torch.device = "cpu",
                 bf16: bool = False, extra_bytes: int = 0, what: str = "the model") -> MemoryEstimate:
    """Refuse (:class:`ConfigError`) a model whose :func:`memory_estimate` on ``device`` (bf16
    activations with ``bf16``) plus ``extra_bytes`` (another budget of the same process) exceeds
    :func:`available_memory` there, naming the estimate, its parts and what is available, before
    anything is built. Returns the estimate."""
    device = torch.device(device)
    estimate = memory_estimate(cfg, batch, training=training, activation_bytes=2 if bf16 else BYTES_PER_VALUE,
                               attention_weights=device.type != "cuda")
    available = available_memory(device)
    needed = estimate.total + int(extra_bytes)
    if available is not None and needed > available:
        parts = [f"weights {_size(estimate.weights)}" if training else
                 f"weights and the checkpoint's copy {_size(estimate.weights)}"]
        if training:
            parts += [f"gradients {_size(estimate.gradients)}", f"AdamW state {_size(estimate.optimizer)}",
                      f"activations at batch {batch} {_size(estimate.activations)}"]
        if extra_bytes:
            parts.append(f"memory budget {_size(int(extra_bytes))}")
        raise ConfigError(f"{what}: a model of {cfg.layers} layers x width {cfg.width} needs an estimated "
                          f"{_size(needed)} ({', '.join(parts)}), more than the {_size(available)} available on "
                          f"{device}")
    return estimate
