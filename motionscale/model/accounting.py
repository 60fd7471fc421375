"""Parameters and FLOPs, counted the way the report counts them (its Appendix A).

Conventions: a multiply-add is 2 FLOPs; N ("non-embedding parameters") counts the attention and
FFN matrices of the encoder and decoder stacks only — not embeddings, LayerNorms, the
per-modality input projections or the output head; the forward FLOPs formula counts the same
matrices plus the attention score/value products. Training compute is ``C = 3 x forward FLOPs x
examples seen`` (forward + backward at twice the forward), the convention used wherever C appears.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode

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
    """Run one forward pass of a batch of one under the FLOP counter."""
    model = MotionLM(cfg).eval()
    scene, agents, tokens = dummy_batch(cfg)
    counter = FlopCounterMode(display=False, depth=None)
    with counter:  # grad mode on: the module tracker needs autograd-tracked inputs
        model(scene, agents, tokens)
    per_module = counter.get_flop_counts()
    total = sum(per_module.get("Global", {}).values())
    # Leaf Linear layers are attributed by their full path wherever they are called from.
    stack = sum(sum(per_module.get(f"MotionLM.{name}", {}).values())
                for name, module in model.named_modules()
                if isinstance(module, torch.nn.Linear) and name.startswith(("encoder.", "decoder.")))
    attention = attention_flops(cfg)
    return MeasuredFlops(stack_matmul=int(stack), attention=int(attention), other_matmul=int(total - stack))


def model_info(cfg: ModelConfig, *, measure: bool = True) -> dict[str, int | float | str]:
    """The numbers ``motionscale model info`` prints for one configuration."""
    model = MotionLM(cfg)
    counted = count_parameters(model)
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
