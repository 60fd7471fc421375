"""MotionLM's Verlet-wrapped delta tokens: encode trajectories greedily, decode them exactly.

A trajectory is a sequence of positions at the action rate (2 Hz by default) after an agent's
current pose. In the agent's frame at the current step (origin at its position, +x along its
heading) every per-step displacement is quantised per axis onto a uniform grid of ``num_bins``
values; a token is the *change* of the grid index from the previous step, clipped to
``-max_offset..+max_offset`` per axis, so the vocabulary is ``(2 * max_offset + 1) ** 2`` and the
middle token (84 for the default 13 x 13) means "repeat the previous displacement" (Verlet
integration: constant velocity costs nothing to express).

Grid. ``value(k) = (k - num_bins // 2) * step`` with ``step = 2 * delta_range / num_bins``; for
the default 128 bins over 18 m that is ``-18 .. 17.72`` m in 0.28125 m steps, and ``value(64)
== 0`` exactly, so a parked agent's tokens are all "same delta" rather than an alternation
between two bins either side of zero (a centred grid with 128 values has no zero).

Encoding is greedy and error-minimising: at each step the token is chosen whose reconstructed
position is nearest the ground truth *given the reconstruction so far*, so quantisation errors
do not accumulate. Squared distance separates per axis, so the 2-D search is two independent
1-D roundings, vectorised over all leading (batch, agent) axes.

Decoding: ``index_t = clip(index_{t-1} + offset_t, 0, num_bins - 1)``, ``pos_t = pos_{t-1} +
value(index_t)``, rotated back into the input frame. ``index_{-1}`` (the *initial index*) is
the quantised previous displacement, derived from the history by :func:`previous_displacement`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from motionscale.errors import ConfigError

FRAMES = ("agent", "input")
"""``agent``: displacements in each agent's frame at the current step (MotionLM's choice);
``input``: in whatever frame the positions are given (no rotation)."""


@dataclass(frozen=True)
class TokenizerConfig:
    """Settings of the Verlet delta tokenizer (defaults: MotionLM's, docs/tokens.md)."""

    num_bins: int = 128
    """Grid values per axis for one step's displacement."""
    delta_range: float = 18.0
    """The grid spans ``[-delta_range, delta_range)`` metres per step."""
    max_offset: int = 6
    """Largest change of the grid index per step and axis that one token can express."""
    steps_per_second: float = 2.0
    """Action rate: the trajectory is sampled every ``1 / steps_per_second`` seconds."""
    frame: str = "agent"
    """One of :data:`FRAMES`."""

    def __post_init__(self) -> None:
        if int(self.num_bins) != self.num_bins or self.num_bins < 2:
            raise ConfigError(f"tokens.num_bins must be an integer >= 2, got {self.num_bins}")
        if not np.isfinite(self.delta_range) or self.delta_range <= 0:
            raise ConfigError(f"tokens.delta_range must be a positive number of metres, got {self.delta_range}")
        if int(self.max_offset) != self.max_offset or not 0 <= self.max_offset < self.num_bins:
            raise ConfigError(f"tokens.max_offset must be an integer in 0..num_bins-1, got {self.max_offset}")
        if not np.isfinite(self.steps_per_second) or self.steps_per_second <= 0:
            raise ConfigError(f"tokens.steps_per_second must be positive, got {self.steps_per_second}")
        if self.frame not in FRAMES:
            raise ConfigError(f"tokens.frame must be one of {FRAMES}, got {self.frame!r}")

    @property
    def bin_size(self) -> float:
        """Metres between neighbouring grid values."""
        return 2.0 * self.delta_range / self.num_bins

    @property
    def zero_index(self) -> int:
        """The grid index whose value is 0 m."""
        return self.num_bins // 2

    @property
    def offsets_per_axis(self) -> int:
        """Number of distinct index changes per axis (13 by default)."""
        return 2 * self.max_offset + 1

    @property
    def vocab_size(self) -> int:
        """Number of tokens (169 by default)."""
        return self.offsets_per_axis ** 2

    @property
    def same_delta_token(self) -> int:
        """The token of offset (0, 0): repeat the previous displacement (84 by default)."""
        return self.max_offset * self.offsets_per_axis + self.max_offset

    def bin_values(self) -> np.ndarray:
        """The grid ``[num_bins]`` in metres."""
        return (np.arange(self.num_bins) - self.zero_index) * self.bin_size


@dataclass(frozen=True, eq=False)
class Encoded:
    """The result of :meth:`VerletTokenizer.encode`; leading axes ``[...]`` as in the input.

    ``tokens [..., T]`` int64; ``valid [..., T]`` (the loss mask: ground truth valid at the step
    and the agent valid at the current step); ``initial_index [..., 2]`` (needed to decode);
    ``reconstruction [..., T, 2]`` (decoded positions, input frame); ``clipped [..., T]`` (the
    nearest grid index was out of reach of one token, so the error may exceed half a bin).
    """

    tokens: np.ndarray
    valid: np.ndarray
    initial_index: np.ndarray
    reconstruction: np.ndarray
    clipped: np.ndarray


def _rotation(heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.cos(heading)[..., None], np.sin(heading)[..., None]


def _to_frame(vectors: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """Rotate ``[..., T, 2]`` vectors by ``-heading`` (``cos``/``sin`` are ``[..., 1]``)."""
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([cos * x + sin * y, -sin * x + cos * y], axis=-1)


def _from_frame(vectors: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """Rotate ``[..., T, 2]`` vectors by ``+heading``."""
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([cos * x - sin * y, sin * x + cos * y], axis=-1)


def _fill_targets(local: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Targets for steps whose ground truth is missing.

    A gap between valid steps (or between the current position, step 0, and the first valid
    step) is filled by linear interpolation so the reconstruction stays near the agent and the
    tokens after the gap are as accurate as any; steps after the last valid one have no target
    (``has_target`` False) and get the same-delta token (constant-velocity continuation).
    """
    t_count = local.shape[-2]
    steps = np.arange(1, t_count + 1)
    # Step 0 is the current position (the origin in the agent frame), always an anchor.
    anchor_pos = np.concatenate([np.zeros_like(local[..., :1, :]), local], axis=-2)
    anchor_ok = np.concatenate([np.ones_like(valid[..., :1]), valid], axis=-1)
    times = np.arange(t_count + 1)
    prev = np.maximum.accumulate(np.where(anchor_ok, times, 0), axis=-1)[..., 1:]
    nxt_rev = np.minimum.accumulate(np.where(anchor_ok, times, t_count + 1)[..., ::-1], axis=-1)
    nxt = nxt_rev[..., ::-1][..., 1:]
    has_target = nxt <= t_count
    nxt_c = np.minimum(nxt, t_count)
    p_prev = np.take_along_axis(anchor_pos, prev[..., None], axis=-2)
    p_next = np.take_along_axis(anchor_pos, nxt_c[..., None], axis=-2)
    span = np.maximum(nxt_c - prev, 1)
    w = ((steps - prev) / span)[..., None]
    filled = p_prev + w * (p_next - p_prev)
    return np.where(valid[..., None], local, filled), has_target


class VerletTokenizer:
    """Encode and decode Verlet-wrapped delta tokens for batches of agents (see the module doc)."""

    def __init__(self, config: TokenizerConfig | None = None) -> None:
        self.config = config if config is not None else TokenizerConfig()

    @property
    def vocab_size(self) -> int:
        """Number of tokens."""
        return self.config.vocab_size

    def quantize(self, displacement: np.ndarray) -> np.ndarray:
        """Nearest grid index per axis of ``[..., 2]`` displacements (metres, working frame)."""
        c = self.config
        index = np.rint(np.asarray(displacement, np.float64) / c.bin_size) + c.zero_index
        return np.clip(index, 0, c.num_bins - 1).astype(np.int64)

    def token_offsets(self, tokens: np.ndarray) -> np.ndarray:
        """The per-axis index change ``[..., 2]`` of each token."""
        c = self.config
        tokens = np.asarray(tokens, np.int64)
        if tokens.size and (tokens.min() < 0 or tokens.max() >= c.vocab_size):
            raise ValueError(f"tokens must be in 0..{c.vocab_size - 1}")
        return np.stack([tokens // c.offsets_per_axis, tokens % c.offsets_per_axis], axis=-1) - c.max_offset

    def offsets_to_tokens(self, offsets: np.ndarray) -> np.ndarray:
        """The token of per-axis index changes ``[..., 2]`` (each in ``-max_offset..max_offset``)."""
        c = self.config
        shifted = np.asarray(offsets, np.int64) + c.max_offset
        return shifted[..., 0] * c.offsets_per_axis + shifted[..., 1]

    def encode(
        self,
        future_xy: np.ndarray,
        future_valid: np.ndarray,
        current_xy: np.ndarray,
        current_heading: np.ndarray,
        previous_delta: np.ndarray,
        current_valid: np.ndarray | None = None,
    ) -> Encoded:
        """Greedy, error-minimising tokens for ``future_xy [..., T, 2]`` (input frame, at the
        action rate, step 1 = one action step after the current one).

        ``future_valid [..., T]`` marks real ground truth; ``current_xy [..., 2]`` and
        ``current_heading [...]`` are the pose at the current step; ``previous_delta [..., 2]``
        is the displacement over the action step before it (input frame; see
        :func:`previous_displacement`); ``current_valid [...]`` (default all True) masks agents
        absent at the current step entirely. Invalid steps get a token that keeps the
        reconstruction sensible (see :func:`_fill_targets`) and ``valid`` False.
        """
        c = self.config
        future_xy = np.asarray(future_xy, np.float64)
        future_valid = np.asarray(future_valid, bool)
        current_xy = np.asarray(current_xy, np.float64)
        heading = np.asarray(current_heading, np.float64)
        lead = future_xy.shape[:-2]
        if future_xy.shape[-1] != 2 or future_valid.shape != future_xy.shape[:-1]:
            raise ValueError(
                f"future_xy must be [..., T, 2] with future_valid [..., T]; got {future_xy.shape}, {future_valid.shape}"
            )
        if current_xy.shape != lead + (2,) or heading.shape != lead or np.shape(previous_delta) != lead + (2,):
            raise ValueError(f"current_xy, current_heading, previous_delta must have leading shape {lead}")
        current_valid = np.ones(lead, bool) if current_valid is None else np.asarray(current_valid, bool)
        current_valid = current_valid & np.isfinite(current_xy).all(axis=-1) & np.isfinite(heading)
        # Absent agents get a harmless pose so no NaN reaches the integer casts below.
        current_xy = np.where(current_valid[..., None], current_xy, 0.0)
        heading = np.where(current_valid, heading, 0.0)
        previous_delta = np.asarray(previous_delta, np.float64)
        previous_delta = np.where(np.isfinite(previous_delta) & current_valid[..., None], previous_delta, 0.0)
        valid = future_valid & current_valid[..., None] & np.isfinite(future_xy).all(axis=-1)

        cos, sin = self._frame(heading)
        local = _to_frame(future_xy - current_xy[..., None, :], cos, sin)
        local = np.where(valid[..., None], local, 0.0)
        target, has_target = _fill_targets(local, valid)
        initial_index = self.quantize(_to_frame(previous_delta[..., None, :], cos, sin)[..., 0, :])

        t_count = future_xy.shape[-2]
        chosen = np.empty(lead + (t_count, 2))
        wanted = np.empty(lead + (t_count, 2))
        index = initial_index.astype(np.float64)
        pos = np.zeros(lead + (2,))
        no_target = ~has_target[..., None]
        for t in range(t_count):
            w = np.rint((target[..., t, :] - pos) / c.bin_size) + c.zero_index
            w = np.where(no_target[..., t, :], index, w)
            wanted[..., t, :] = w
            index = np.clip(w, np.maximum(index - c.max_offset, 0), np.minimum(index + c.max_offset, c.num_bins - 1))
            chosen[..., t, :] = index
            pos = pos + (index - c.zero_index) * c.bin_size
        clipped = (chosen != wanted).any(axis=-1)
        steps = np.concatenate([initial_index[..., None, :].astype(np.float64), chosen], axis=-2)
        tokens = self.offsets_to_tokens(np.diff(steps, axis=-2).astype(np.int64))
        recon = np.cumsum((chosen - c.zero_index) * c.bin_size, axis=-2)
        reconstruction = _from_frame(recon, cos, sin) + current_xy[..., None, :]
        return Encoded(tokens=tokens, valid=valid, initial_index=initial_index,
                       reconstruction=reconstruction, clipped=clipped & valid)

    def decode(
        self,
        tokens: np.ndarray,
        current_xy: np.ndarray,
        current_heading: np.ndarray,
        initial_index: np.ndarray,
    ) -> np.ndarray:
        """Positions ``[..., T, 2]`` (input frame) of ``tokens [..., T]`` from the current pose
        and ``initial_index [..., 2]`` (:attr:`Encoded.initial_index`)."""
        c = self.config
        offsets = self.token_offsets(tokens)
        index = np.asarray(initial_index, np.int64)
        local = np.empty(offsets.shape, np.float64)
        pos = np.zeros(offsets.shape[:-2] + (2,))
        for t in range(offsets.shape[-2]):
            index = np.clip(index + offsets[..., t, :], 0, c.num_bins - 1)
            pos = pos + (index - c.zero_index) * c.bin_size
            local[..., t, :] = pos
        cos, sin = self._frame(np.asarray(current_heading, np.float64))
        return _from_frame(local, cos, sin) + np.asarray(current_xy, np.float64)[..., None, :]

    def decode_torch(self, tokens: Any, current_xy: Any, current_heading: Any, initial_index: Any) -> Any:
        """:meth:`decode` on torch tensors (same shapes, same device; positions in ``current_xy``'s float dtype), for
        decoding sampled rollouts without leaving the accelerator."""
        import torch

        c = self.config
        tokens = tokens.long()
        offsets = torch.stack([tokens // c.offsets_per_axis, tokens % c.offsets_per_axis], dim=-1) - c.max_offset
        index = initial_index.long()
        steps = []
        for t in range(offsets.shape[-2]):
            index = torch.clamp(index + offsets[..., t, :], 0, c.num_bins - 1)
            steps.append((index - c.zero_index) * c.bin_size)
        dtype = current_xy.dtype if current_xy.is_floating_point() else torch.float32
        local = torch.cumsum(torch.stack(steps, dim=-2).to(dtype), dim=-2)
        if c.frame == "input":
            return local + current_xy[..., None, :].to(local.dtype)
        cos = torch.cos(current_heading.to(local.dtype))[..., None]
        sin = torch.sin(current_heading.to(local.dtype))[..., None]
        x, y = local[..., 0], local[..., 1]
        world = torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)
        return world + current_xy[..., None, :].to(local.dtype)

    def _frame(self, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.config.frame == "input":
            heading = np.zeros_like(heading)
        return _rotation(heading)


def action_stride(config: TokenizerConfig, scene_steps_per_second: float) -> int:
    """Scene steps per action step (5 for 2 Hz actions on a 10 Hz scene); a
    :class:`ConfigError` if the rates do not divide."""
    ratio = scene_steps_per_second / config.steps_per_second
    stride = int(round(ratio))
    if stride < 1 or abs(ratio - stride) > 1e-6:
        raise ConfigError(
            f"tokens.steps_per_second ({config.steps_per_second}) must divide the scene rate "
            f"({scene_steps_per_second} steps/s)"
        )
    return stride


def step_rate_problem(timestamps: np.ndarray, steps_per_second: float) -> str | None:
    """Why ``timestamps`` (seconds) are not steps at ``steps_per_second`` (within 25 % of the
    period; real logs jitter), or None when they are."""
    dt = np.diff(np.asarray(timestamps, np.float64))
    if dt.size == 0:
        return None
    expected = 1.0 / steps_per_second
    if not np.all(np.isfinite(dt)) or np.max(np.abs(dt - expected)) > 0.25 * expected:
        return f"time steps range {np.min(dt):.4g}..{np.max(dt):.4g} s, expected {expected:.4g} s"
    return None


def previous_displacement(
    xy: np.ndarray, velocity: np.ndarray, valid: np.ndarray, current_index: int, stride: int,
    scene_period: float,
) -> np.ndarray:
    """Each agent's displacement over the action step before ``current_index`` ``[A, 2]``.

    ``xy``/``velocity`` are ``[A, T, 2]``, ``valid`` ``[A, T]`` at the scene rate, ``stride``
    scene steps per action step, ``scene_period`` seconds per scene step. In order of
    preference: ``xy[c] - xy[c - stride]`` when both steps are valid (the last observed
    displacement at the action spacing); else the current velocity times the action period
    (agents that appeared less than one action step ago); else zero (the agent is not valid at
    the current step, or its state is not finite).
    """
    c = int(current_index)
    current_ok = valid[:, c]
    from_velocity = velocity[:, c] * (stride * scene_period)
    if c - stride >= 0:
        both = current_ok & valid[:, c - stride]
        observed = xy[:, c] - xy[:, c - stride]
    else:
        both = np.zeros_like(current_ok)
        observed = np.zeros_like(from_velocity)
    delta = np.where(both[:, None], observed, np.where(current_ok[:, None], from_velocity, 0.0))
    return np.where(np.isfinite(delta), delta, 0.0)


@dataclass(frozen=True, eq=False)
class MotionTargets:
    """What :meth:`VerletTokenizer.encode` needs for some agents of a scene, at the action rate.

    ``future_xy [A, T, 2]`` / ``future_valid [A, T]`` (steps past the end of the scene are
    invalid), ``current_xy [A, 2]``, ``current_heading [A]``, ``current_valid [A]``,
    ``previous_delta [A, 2]``; all in the scene's frame.
    """

    future_xy: np.ndarray
    future_valid: np.ndarray
    current_xy: np.ndarray
    current_heading: np.ndarray
    current_valid: np.ndarray
    previous_delta: np.ndarray


def motion_targets(
    xy: np.ndarray,
    heading: np.ndarray,
    velocity: np.ndarray,
    valid: np.ndarray,
    current_index: int,
    num_future: int,
    stride: int,
    scene_period: float,
) -> MotionTargets:
    """Sample ``num_future`` action steps after ``current_index`` from scene-rate tracks
    (``xy``/``velocity [A, T, 2]``, ``heading``/``valid [A, T]``), ``stride`` scene steps apart."""
    n_steps = xy.shape[1]
    c = int(current_index)
    steps = c + stride * np.arange(1, num_future + 1)
    inside = steps < n_steps
    clamped = np.minimum(steps, n_steps - 1)
    future_valid = valid[:, clamped] & inside
    return MotionTargets(
        future_xy=xy[:, clamped],
        future_valid=future_valid,
        current_xy=xy[:, c],
        current_heading=heading[:, c],
        current_valid=valid[:, c] & np.isfinite(xy[:, c]).all(axis=-1) & np.isfinite(heading[:, c]),
        previous_delta=previous_displacement(xy, velocity, valid, c, stride, scene_period),
    )
