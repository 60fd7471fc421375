"""The encoder-decoder motion model: Wayformer early-fusion scene encoder + MotionLM joint decoder.

Scene inputs are a dict ``name -> (features [B, N, T_m, F], valid [B, N, T_m])`` named as in
:attr:`ModelConfig.modalities`. The decoder sequence is the ``M x T`` grid of (agent, step)
positions flattened *time-major* (index ``t * M + m``), so one sampling step appends one block
of M positions to the KV cache. The input at (m, t) embeds agent m's action at step t - 1 (a
start token at t = 0) and attends to every agent's inputs at steps <= t: the "blocked
staircase" mask, which makes agents conditionally independent within a step (report eq. 2).

All attention/FFN matrices are bias-free, so the non-embedding parameters are exactly the
report's ``(12 n + 16 m) d^2``; LayerNorms, embeddings, the per-modality input projections and
the output head are the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from motionscale.model.config import STATE_FEATURES, ModelConfig

SceneInputs = dict[str, tuple[Tensor, Tensor]]


class Attention(nn.Module):
    """Multi-head attention through ``scaled_dot_product_attention``; self or cross."""

    def __init__(self, width: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.query = nn.Linear(width, width, bias=False)
        self.key_value = nn.Linear(width, 2 * width, bias=False)
        self.out = nn.Linear(width, width, bias=False)

    def split_heads(self, x: Tensor) -> Tensor:
        """[B, L, d] -> [B, H, L, d / H]."""
        b, length, d = x.shape
        return x.view(b, length, self.heads, d // self.heads).transpose(1, 2)

    def project_key_value(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values ``[B, H, L, d / H]`` of ``x`` (cached for cross-attention)."""
        k, v = self.key_value(x).chunk(2, dim=-1)
        return self.split_heads(k), self.split_heads(v)

    def attend(self, x: Tensor, k: Tensor, v: Tensor, mask: Tensor | None) -> Tensor:
        """Queries from ``x`` against the given keys/values; ``mask`` True = may attend."""
        q = self.split_heads(self.query(x))
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        b, _, length, _ = y.shape
        return self.out(y.transpose(1, 2).reshape(b, length, -1))

    def forward(self, x: Tensor, context: Tensor, mask: Tensor | None) -> Tensor:
        """Attend from ``x`` to ``context`` (pass ``x`` itself for self-attention)."""
        k, v = self.project_key_value(context)
        return self.attend(x, k, v, mask)


class FeedForward(nn.Module):
    """Position-wise MLP with hidden size 4d."""

    def __init__(self, width: int, dropout: float) -> None:
        super().__init__()
        self.up = nn.Linear(width, 4 * width, bias=False)
        self.down = nn.Linear(4 * width, width, bias=False)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.down(F.gelu(self.up(x))))


class EncoderBlock(nn.Module):
    """Pre-LN self-attention + FFN block (12 d^2 parameters)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.norm_attn = nn.LayerNorm(cfg.width)
        self.attn = Attention(cfg.width, cfg.num_heads, cfg.dropout)
        self.norm_ffn = nn.LayerNorm(cfg.width)
        self.ffn = FeedForward(cfg.width, cfg.dropout)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        h = self.norm_attn(x)
        x = x + self.attn(h, h, mask)
        return x + self.ffn(self.norm_ffn(x))


class DecoderBlock(nn.Module):
    """Pre-LN causal self-attention + cross-attention to the scene + FFN (16 d^2 parameters)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.norm_self = nn.LayerNorm(cfg.width)
        self.self_attn = Attention(cfg.width, cfg.num_heads, cfg.dropout)
        self.norm_cross = nn.LayerNorm(cfg.width)
        self.cross_attn = Attention(cfg.width, cfg.num_heads, cfg.dropout)
        self.norm_ffn = nn.LayerNorm(cfg.width)
        self.ffn = FeedForward(cfg.width, cfg.dropout)

    def forward(self, x: Tensor, self_mask: Tensor | None, cross_k: Tensor, cross_v: Tensor,
                cross_mask: Tensor | None, rollouts: int = 1,
                cache: tuple[Tensor, Tensor, int] | None = None) -> Tensor:
        """One block; ``x`` attends to itself, or with ``cache = (keys, values, start)`` of an
        incremental decode, its keys/values are written into the buffers at positions ``start``
        onwards and ``x`` attends to every position before their end. Masks: True = may attend,
        ``None`` = every key.

        With ``rollouts = R > 1``, ``x`` holds ``B * R`` sequences (R rollouts per example, in
        order) and the cross-attention keys/values hold B: the R rollouts' queries attend to
        their example's scene together, so the scene keys are stored and read once per example.
        """
        h = self.norm_self(x)
        k, v = self.self_attn.project_key_value(h)
        if cache is not None:
            keys, values, start = cache
            end = start + x.shape[1]
            keys[:, :, start:end] = k
            values[:, :, start:end] = v
            k, v = keys[:, :, :end], values[:, :, :end]
        x = x + self.self_attn.attend(h, k, v, self_mask)
        queries = self.norm_cross(x)
        if rollouts > 1:
            b_r, length, d = queries.shape
            grouped = queries.reshape(b_r // rollouts, rollouts * length, d)
            x = x + self.cross_attn.attend(grouped, cross_k, cross_v, cross_mask).reshape(b_r, length, d)
        else:
            x = x + self.cross_attn.attend(queries, cross_k, cross_v, cross_mask)
        return x + self.ffn(self.norm_ffn(x))


POSITION_SCALE = 50.0
"""Metres per unit of a modeled agent's position in its state vector (the frame is ~100 m across)."""
DELTA_SCALE = 5.0
"""Metres per unit of the reference delta (one action step; 5 m per 0.5 s is 10 m/s)."""


def modeled_state(current_xy: Tensor, current_heading: Tensor, reference_delta: Tensor) -> Tensor:
    """The state vector ``[..., STATE_FEATURES]`` of modeled agents that their decoder slots see:
    position in the example frame / :data:`POSITION_SCALE`, cos and sin of the heading in that
    frame, and the reference delta (the previous displacement per action step, in the agent's
    own frame, that the "same delta" token repeats) / :data:`DELTA_SCALE`."""
    return torch.cat([current_xy / POSITION_SCALE, torch.cos(current_heading)[..., None],
                      torch.sin(current_heading)[..., None], reference_delta / DELTA_SCALE], dim=-1)


@dataclass
class ModeledInputs:
    """What the decoder knows of its M modeled agents, each bound to row ``m`` of the agent
    modality: ``types [B, M]`` (WOMD codes), ``valid [B, M]``, ``is_av [B, M]`` and ``state
    [B, M, STATE_FEATURES]`` (:func:`modeled_state`)."""

    types: Tensor
    valid: Tensor
    is_av: Tensor
    state: Tensor

    def repeat(self, rollouts: int) -> "ModeledInputs":
        """Every example repeated ``rollouts`` times (adjacent), for batched sampling."""
        return ModeledInputs(*(x.repeat_interleave(rollouts, dim=0) for x in (self.types, self.valid, self.is_av, self.state)))


@dataclass
class SceneEncoding:
    """Encoder output: ``tokens [B, E, d]``, ``valid [B, E]`` and ``agents [B, M, d]``, the
    encoding of each modeled agent's own scene token (see :meth:`MotionLM.encode`)."""

    tokens: Tensor
    valid: Tensor
    agents: Tensor


@dataclass
class DecodeState:
    """KV cache of an incremental decode: per-layer self K/V buffers ``[B * R, ...]``, cross
    K/V ``[B, ...]`` shared by the R rollouts of each example, and the per-agent part of the
    decoder inputs ``[B * R, M, d]`` (bound agent, type, AV flag), fixed over the steps.
    ``agents_all_valid``: every slot of the batch holds an agent, so the staircase mask of a
    decode step (which then allows every cached position) is skipped; likewise ``cross_mask``
    is ``None`` when every scene token of the batch is valid (an all-true mask only adds zeros
    to the scores: the same logits without it, for less work per step)."""

    self_k: list[Tensor]
    self_v: list[Tensor]
    cross_k: list[Tensor]
    cross_v: list[Tensor]
    cross_mask: Tensor | None
    agent_inputs: Tensor
    agent_valid: Tensor
    agents_all_valid: bool
    rollouts: int
    step: int = 0


def staircase_mask(agent_valid: Tensor, query_steps: Tensor, key_steps: int) -> Tensor:
    """Decoder self-attention mask ``[B, 1, Q*M, key_steps*M]`` (True = may attend).

    Position (m, t) sees (m', t') when t' <= t and agent m' exists; it always sees itself, so a
    padded agent's row is never empty.
    """
    b, m = agent_valid.shape
    device = agent_valid.device
    q_step = query_steps.to(device).repeat_interleave(m)
    q_agent = torch.arange(m, device=device).repeat(query_steps.numel())
    k_step = torch.arange(key_steps, device=device).repeat_interleave(m)
    k_agent = torch.arange(m, device=device).repeat(key_steps)
    causal = k_step[None, :] <= q_step[:, None]
    itself = (k_step[None, :] == q_step[:, None]) & (k_agent[None, :] == q_agent[:, None])
    exists = agent_valid[:, k_agent]  # [B, K]
    return ((causal[None] & exists[:, None, :]) | itself[None])[:, None]


class MotionLM(nn.Module):
    """Joint motion-token model: ``logits = model(scene, agents, tokens)`` with ``agents`` the
    :class:`ModeledInputs` of the M modeled agents."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.width
        per_step = cfg.scene_encoding == "per_step"
        self.input_proj = nn.ModuleDict({
            name: nn.Linear(spec.feature_dim if per_step else spec.feature_dim * spec.num_steps, d)
            for name, spec in cfg.modalities.items()})
        # Inputs with declared scales are read as features / scale: one multiply here serves the
        # training forward, the loss evaluation and the sampler alike. Not persistent: the scales
        # live in the config, so state dicts are the same with and without them.
        for name, spec in cfg.modalities.items():
            if spec.scales is not None:
                self.register_buffer(f"inverse_scale_{name}", 1.0 / torch.tensor(spec.scales), persistent=False)
        # Index tables of the agent slots and decoder steps, on the model's device with it: a
        # forward or decode step indexes them instead of copying a fresh host tensor to the GPU.
        self.register_buffer("agent_slots", torch.arange(cfg.num_agents), persistent=False)
        self.register_buffer("step_index", torch.arange(cfg.num_steps), persistent=False)
        if per_step:
            self.input_time = nn.ParameterDict(
                {name: nn.Parameter(torch.zeros(spec.num_steps, d)) for name, spec in cfg.modalities.items()})
        self.modality_type = nn.Parameter(torch.zeros(len(cfg.modalities), d))
        if cfg.global_tokens:
            self.global_tokens = nn.Parameter(torch.randn(cfg.global_tokens, d) * 0.02)
        if cfg.latent_queries:
            self.latents = nn.Parameter(torch.randn(cfg.latent_queries, d) * 0.02)
            self.latent_norm = nn.LayerNorm(d)
            self.latent_attn = Attention(d, cfg.num_heads, cfg.dropout)
        self.encoder = nn.ModuleList(EncoderBlock(cfg) for _ in range(cfg.layers))
        self.encoder_norm = nn.LayerNorm(d)

        self.token_embedding = nn.Embedding(cfg.vocab_size + 1, d)  # last index: start token
        self.step_embedding = nn.Embedding(cfg.num_steps, d)
        self.type_embedding = nn.Embedding(cfg.num_agent_types, d)
        self.av_embedding = nn.Embedding(2, d)
        self.bind_agent = nn.Linear(d, d, bias=False)
        self.bind_state = nn.Linear(STATE_FEATURES, d)
        self.decoder = nn.ModuleList(DecoderBlock(cfg) for _ in range(cfg.layers))
        self.decoder_norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, cfg.vocab_size, bias=False)
        self.apply(self._init_weights)
        # Raw state features would shift every decoder input at initialisation; start from zero.
        nn.init.zeros_(self.bind_state.weight)
        nn.init.zeros_(self.bind_state.bias)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, std=0.02)
            if getattr(module, "bias", None) is not None:
                nn.init.zeros_(module.bias)

    def parameter_groups(self, weight_decay: float) -> list[dict]:
        """AdamW groups: weight decay on the matrices of linear layers and embedding tables; none
        on LayerNorms, biases and the free learned vectors (time, modality, global, latent)."""
        decay_ids = {id(m.weight) for m in self.modules() if isinstance(m, (nn.Linear, nn.Embedding))}
        decay = [p for p in self.parameters() if id(p) in decay_ids]
        rest = [p for p in self.parameters() if id(p) not in decay_ids]
        return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]

    @property
    def start_token(self) -> int:
        """Token index fed at step 0."""
        return self.cfg.vocab_size

    # -- encoder ---------------------------------------------------------------------------
    def embed_scene(self, scene: SceneInputs) -> tuple[Tensor, Tensor, Tensor]:
        """Scene tokens ``[B, E_in, d]`` with their validity ``[B, E_in]``, and the index ``[M]``
        of each modeled agent's own token among them.

        ``per_element``: a row's features over its steps ``[T, F]`` are flattened into one
        vector and projected, the row is valid when any of its steps is; ``per_step``: every
        (row, step) is a token with a learned time embedding, and agent ``m`` is bound to its
        current (last) step's token.
        """
        cfg = self.cfg
        tokens, valid = [], []
        offset, agent_index = 0, None
        for index, (name, spec) in enumerate(cfg.modalities.items()):
            try:
                features, mask = scene[name]
            except KeyError:
                raise KeyError(f"scene input {name!r} missing; the model expects {list(cfg.modalities)}") from None
            if spec.scales is not None:
                features = features * getattr(self, f"inverse_scale_{name}")
            b, rows = features.shape[:2]
            if cfg.scene_encoding == "per_step":
                x = self.input_proj[name](features) + self.input_time[name]
                x, mask = x.reshape(b, rows * spec.num_steps, -1), mask.reshape(b, rows * spec.num_steps)
                row_token = self.agent_slots * spec.num_steps + spec.num_steps - 1
            else:
                x = self.input_proj[name](features.reshape(b, rows, -1))
                mask = mask.reshape(b, rows, -1).any(dim=-1)
                row_token = self.agent_slots
            if name == cfg.agent_modality:
                agent_index = offset + row_token
            tokens.append(x + self.modality_type[index])
            valid.append(mask.bool())
            offset += x.shape[1]
        if cfg.global_tokens:
            tokens.append(self.global_tokens.expand(tokens[0].shape[0], -1, -1))
            valid.append(torch.ones(tokens[-1].shape[:2], dtype=torch.bool, device=tokens[0].device))
        return torch.cat(tokens, dim=1), torch.cat(valid, dim=1), agent_index

    def encode(self, scene: SceneInputs) -> SceneEncoding:
        """Embed the scene and run the encoder stack.

        :attr:`SceneEncoding.agents` are the modeled agents' own tokens after the encoder (with
        latent-query compression, which has no per-agent outputs, their input embeddings).
        """
        x, key_valid, agent_index = self.embed_scene(scene)
        # An example with no valid input would give all-masked rows (NaN); let it see token 0.
        empty = ~key_valid.any(dim=1, keepdim=True)
        key_valid = key_valid.clone()
        key_valid[:, :1] |= empty
        if self.cfg.latent_queries:
            agents = x[:, agent_index]
            latents = self.latents.expand(x.shape[0], -1, -1)
            x = latents + self.latent_attn(self.latent_norm(latents), x, key_valid[:, None, None, :])
            key_valid = torch.ones(x.shape[:2], dtype=torch.bool, device=x.device)
        mask = key_valid[:, None, None, :]
        for block in self.encoder:
            x = block(x, mask)
        x = self.encoder_norm(x)
        if not self.cfg.latent_queries:
            agents = x[:, agent_index]
        return SceneEncoding(x, key_valid, agents)

    # -- decoder ---------------------------------------------------------------------------
    def agent_inputs(self, enc: SceneEncoding, agents: ModeledInputs) -> Tensor:
        """The step-independent part of each slot's decoder input ``[B, M, d]``: its bound scene
        agent's encoding, its current state and reference delta, its type and AV flag. Nothing
        here depends on the slot's index, so permuting the modeled agents permutes the outputs."""
        types = agents.types.long().clamp(0, self.cfg.num_agent_types - 1)
        return (self.bind_agent(enc.agents) + self.bind_state(agents.state.to(enc.agents.dtype))
                + self.type_embedding(types) + self.av_embedding(agents.is_av.long()))

    def embed_inputs(self, prev_tokens: Tensor, steps: Tensor, agent_inputs: Tensor) -> Tensor:
        """Decoder inputs ``[B, S*M, d]`` (time-major) at ``steps`` given the previous actions
        ``[B, M, S]`` and the per-agent inputs ``[B, M, d]``."""
        b, m, s = prev_tokens.shape
        x = self.token_embedding(prev_tokens) + self.step_embedding(steps)[None, None] + agent_inputs[:, :, None]
        return x.transpose(1, 2).reshape(b, s * m, -1)

    def shift_right(self, tokens: Tensor) -> Tensor:
        """Decoder inputs for teacher forcing: the start token, then the targets of steps < T-1."""
        start = torch.full_like(tokens[..., :1], self.start_token)
        return torch.cat([start, tokens[..., :-1]], dim=-1)

    def forward(self, scene: SceneInputs, agents: ModeledInputs, tokens: Tensor) -> Tensor:
        """Teacher-forced logits ``[B, M, T, V]`` for target tokens ``[B, M, T]``."""
        enc = self.encode(scene)
        b, m, t = tokens.shape
        steps = torch.arange(t, device=tokens.device)
        x = self.embed_inputs(self.shift_right(tokens), steps, self.agent_inputs(enc, agents))
        self_mask = staircase_mask(agents.valid.bool(), steps, t)
        cross_mask = enc.valid[:, None, None, :]
        for block in self.decoder:
            ck, cv = block.cross_attn.project_key_value(enc.tokens)
            x = block(x, self_mask, ck, cv, cross_mask)
        logits = self.head(self.decoder_norm(x))
        return logits.view(b, t, m, -1).transpose(1, 2)

    # -- incremental decoding --------------------------------------------------------------
    def start_decode(self, enc: SceneEncoding, agents: ModeledInputs, rollouts: int = 1) -> DecodeState:
        """A KV cache for ``rollouts`` joint samples of each example (batch becomes B * rollouts,
        the rollouts of an example adjacent).

        Cross-attention keys/values are computed and stored once per example, shared by its rollouts.
        """
        cfg = self.cfg
        b = enc.tokens.shape[0]
        heads, head_dim = cfg.num_heads, cfg.width // cfg.num_heads
        cross_k, cross_v = [], []
        for block in self.decoder:
            k, v = block.cross_attn.project_key_value(enc.tokens)
            cross_k.append(k)
            cross_v.append(v)
        shape = (b * rollouts, heads, cfg.decoder_tokens, head_dim)
        dtype = cross_k[0].dtype
        agent_valid = agents.valid.bool()
        # Uninitialised: a step reads only the positions of the steps already written.
        return DecodeState(
            self_k=[enc.tokens.new_empty(shape, dtype=dtype) for _ in self.decoder],
            self_v=[enc.tokens.new_empty(shape, dtype=dtype) for _ in self.decoder],
            cross_k=cross_k, cross_v=cross_v,
            cross_mask=None if bool(enc.valid.all()) else enc.valid[:, None, None, :],
            agent_inputs=self.agent_inputs(enc, agents).repeat_interleave(rollouts, dim=0),
            agent_valid=agent_valid.repeat_interleave(rollouts, dim=0),
            agents_all_valid=bool(agent_valid.all()),
            rollouts=rollouts,
        )

    def decode_step(self, state: DecodeState, prev_tokens: Tensor | None) -> Tensor:
        """Logits ``[B', M, V]`` for the next step; ``prev_tokens [B', M]`` are the actions just
        taken (``None`` at step 0). Costs O(t) in the step index thanks to the cache."""
        t, m = state.step, self.cfg.num_agents
        if t >= self.cfg.num_steps:
            raise ValueError(f"all {self.cfg.num_steps} steps are already decoded")
        b = state.agent_inputs.shape[0]
        if prev_tokens is None:
            if t != 0:
                raise ValueError("prev_tokens is required after step 0")
            prev_tokens = torch.full((b, m), self.start_token, dtype=torch.long, device=state.agent_inputs.device)
        steps = self.step_index[t:t + 1]
        x = self.embed_inputs(prev_tokens[:, :, None], steps, state.agent_inputs)
        self_mask = None if state.agents_all_valid else staircase_mask(state.agent_valid, steps, t + 1)
        for i, block in enumerate(self.decoder):
            x = block(x, self_mask, state.cross_k[i], state.cross_v[i], state.cross_mask, state.rollouts,
                      cache=(state.self_k[i], state.self_v[i], t * m))
        state.step += 1
        return self.head(self.decoder_norm(x))
