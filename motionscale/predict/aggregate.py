"""Rollout aggregation: R sampled joint rollouts -> K modes with probabilities (docs/evaluate.md).

Two questions, two aggregations of the same rollouts:

- **marginal** (:func:`aggregate_marginal`, the default of the evaluation): modes *per agent*, as
  the report defines its metrics (§5.1, "modes with associated probabilities, per agent";
  MultiPath++): each agent's R trajectories are clustered on their own, so agent m's K modes and
  their probabilities answer "where will m be", whatever the others do. minADE, minFDE, wADE and
  the WOMD marginal metrics judge these.
- **joint** (:func:`aggregate_rollouts`): a mode is one joint future of all M agents, for joint
  (interactive) metrics. With M = 1 both are the same.

The scheme of MultiPath++ / Wayformer (App. C), as the report uses it (§5.1), applied to the
agents clustered together (all M for joint, one for marginal), with the settings of one
:class:`AggregationConfig`:

1. **Greedy NMS.** Rollout ``r`` *covers* rollout ``s`` when every valid agent's trajectory
   endpoint (the last step) in ``r`` lies within ``threshold`` metres of its endpoint in ``s``
   (joint coverage; Wayformer compares endpoints, and the endpoint is what the miss rate and mAP
   judge). K times, the not-yet-chosen rollout covering the most not-yet-covered rollouts is
   chosen, and what it covers is marked covered. Ties go to the rollout covering most rollouts
   overall for the first pick and to the one farthest from the chosen centres afterwards (so
   that, once every rollout is covered, the remaining modes spread out instead of repeating a
   centre); then to the lowest index.
2. **k-means refinement.** ``iterations`` rounds, initialised at the NMS centres: every rollout
   is assigned to the nearest centre (squared distance over all valid agents and steps), every
   centre with rollouts becomes their mean.
3. **Probabilities** (:data:`MODE_SCORES`): by default the share of rollouts assigned to each
   mode (in the last assignment); ``likelihood`` weighs every member rollout by its likelihood
   under the model (the sampler's summed token log-probabilities); a score temperature T turns
   either mass into ``mass^(1/T)``, renormalised (T = 1: unchanged). Scores re-rank the modes,
   never change them (docs/diagnostics.md measures which earns the best mAP).

With fewer rollouts than modes (``R < K``) the first R modes are the rollouts (k-means cannot
move them) and the remaining ``K - R`` are padding: copies of the most probable mode with
probability 0, flagged in :attr:`AggregatedModes.valid`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from motionscale.errors import ConfigError, SchemaError

MODE_SCORES = ("shares", "likelihood")
"""How a mode's probability is scored from its member rollouts (see the module doc)."""
AGGREGATIONS = ("marginal", "joint")
"""Modes per agent or per joint future of all agents (see the module doc)."""


@dataclass(frozen=True)
class AggregationConfig:
    """How R rollouts become K modes: the NMS coverage radius ``threshold`` (m) of the
    endpoints, the k-means rounds ``iterations`` after NMS (0: the NMS centres), modes per agent
    or per joint future (``kind``, one of :data:`AGGREGATIONS`; :func:`aggregate` reads it), and
    the mode probabilities: ``mode_scores`` (one of :data:`MODE_SCORES`) sharpened by
    ``score_temperature`` (1: unchanged, see :func:`mode_probabilities`). ``memory_mb`` bounds the
    NMS distances, computed a chunk of rows at a time beyond small R (the same picks at any
    budget)."""

    threshold: float = 2.3
    iterations: int = 3
    kind: str = "marginal"
    mode_scores: str = "shares"
    score_temperature: float = 1.0
    memory_mb: float = 1024.0

    def __post_init__(self) -> None:
        if not self.threshold > 0:
            raise ConfigError(f"aggregation.threshold must be positive, got {self.threshold}")
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) or self.iterations < 0:
            raise ConfigError(f"aggregation.iterations must be an integer >= 0, got {self.iterations!r}")
        if self.kind not in AGGREGATIONS:
            raise ConfigError(f"aggregation.kind must be one of {', '.join(AGGREGATIONS)}, got {self.kind!r}")
        if self.mode_scores not in MODE_SCORES:
            raise ConfigError(f"aggregation.mode_scores must be one of {', '.join(MODE_SCORES)}, "
                              f"got {self.mode_scores!r}")
        if not self.score_temperature > 0:
            raise ConfigError(f"aggregation.score_temperature must be positive, got {self.score_temperature}")
        if not 0 < self.memory_mb < math.inf:
            raise ConfigError(f"aggregation.memory_mb must be a finite number > 0, got {self.memory_mb}")


@dataclass(frozen=True)
class AggregatedModes:
    """K joint modes per example: ``trajectories [B, K, M, T, 2]``, ``probabilities [B, K]``
    (summing to 1 over K) and ``valid [B, K]`` (False for padding modes, whose probability is 0).
    Modes are sorted by descending probability."""

    trajectories: np.ndarray
    probabilities: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class AgentModes:
    """K modes of every agent: ``trajectories [B, M, K, T, 2]``, ``probabilities [B, M, K]``
    (summing to 1 over K) and ``valid [B, M, K]`` (False for padding modes, of probability 0),
    sorted by descending probability per agent. ``joint`` says whether mode k of every agent
    comes from the same joint mode (then the probabilities are equal across agents)."""

    trajectories: np.ndarray
    probabilities: np.ndarray
    valid: np.ndarray
    joint: bool


def per_agent(modes: AggregatedModes) -> AgentModes:
    """Joint modes in the per-agent layout (every agent's mode k is joint mode k, with its
    probability)."""
    num_m = modes.trajectories.shape[2]
    spread = lambda x: np.repeat(x[:, None], num_m, axis=1)  # noqa: E731
    return AgentModes(trajectories=np.moveaxis(modes.trajectories, 1, 2), probabilities=spread(modes.probabilities),
                      valid=spread(modes.valid), joint=True)


BATCHED_NMS_ENTRIES = 2**21
"""Up to this many B x R x R distance entries NMS runs batched over the examples (small R: few
large numpy calls); beyond, one example at a time with incremental coverage counts, the distances
computed a chunk of rows at a time (:data:`NMS_CHUNK_BYTES`), never R x R of them at once."""

NMS_CHUNK_BYTES = 2**22
"""Most bytes of distance buffers one chunk of rows of the incremental NMS takes (less when the
memory budget is smaller). Small chunks stay in cache: at R = 8000, 4 MB chunks ran 4x faster than
the whole R x R matrix on the 2-core development machine."""


def _entry_bytes(dtype: np.dtype) -> int:
    """Bytes per distance entry of the NMS buffers: the distances, two scratch arrays, the coverage."""
    return 3 * np.dtype(dtype).itemsize + 1


def check_aggregation_memory(rollouts: int, memory_bytes: float, dtype: np.dtype = np.float64) -> None:
    """Refuse (:class:`ConfigError`) R rollouts whose aggregation has no bounded way to run in
    ``memory_bytes``: its NMS needs at least one row of R distances at a time (of ``dtype``
    rollouts; float64 is the largest)."""
    row_bytes = rollouts * _entry_bytes(dtype)
    if row_bytes > memory_bytes:
        raise ConfigError(f"aggregation of R = {rollouts} rollouts: one row of R endpoint distances takes "
                          f"{row_bytes / 2**20:.3g} MB, more than the memory budget of {memory_bytes / 2**20:.3g} MB "
                          "(--memory-mb); lower --rollouts or raise --memory-mb")


def _nms_picks(endpoints: np.ndarray, threshold: float, num_centres: int, memory_bytes: float = math.inf) -> np.ndarray:
    """Indices ``[B, num_centres]`` of the rollouts chosen by greedy coverage (see module doc),
    from ``endpoints [B, R, M, 2]`` (invalid agents zeroed in every rollout, so that they add no
    distance). A rollout's distance to another is the largest squared endpoint distance over the
    agents. The distance buffers stay within ``memory_bytes``; both ways of computing them
    (:data:`BATCHED_NMS_ENTRIES`) pick the same rollouts."""
    num_b, num_r = endpoints.shape[:2]
    entries = num_b * num_r * num_r
    if entries <= BATCHED_NMS_ENTRIES and entries * _entry_bytes(endpoints.dtype) <= memory_bytes:
        return _nms_batched(endpoints, threshold, num_centres)
    return _nms_incremental(endpoints, threshold, num_centres, memory_bytes)


def _worst_distance(x_rows: np.ndarray, y_rows: np.ndarray, x: np.ndarray, y: np.ndarray, out: np.ndarray,
                    dx: np.ndarray, dy: np.ndarray) -> None:
    """``out [N, R]`` = the largest squared distance over agents between the rollouts of
    ``x_rows, y_rows [M, N]`` and those of ``x, y [M, R]`` (one example's endpoint coordinates);
    ``dx``, ``dy`` are scratch buffers of ``out``'s shape."""
    out.fill(0)
    for m in range(x.shape[0]):
        np.subtract(x_rows[m, :, None], x[m, None, :], out=dx)
        np.multiply(dx, dx, out=dx)
        np.subtract(y_rows[m, :, None], y[m, None, :], out=dy)
        np.multiply(dy, dy, out=dy)
        dx += dy
        np.maximum(out, dx, out=out)


def _nms_batched(endpoints: np.ndarray, threshold: float, num_centres: int) -> np.ndarray:
    num_b, num_r = endpoints.shape[:2]
    x = np.ascontiguousarray(endpoints[..., 0].transpose(0, 2, 1))  # [B, M, R]
    y = np.ascontiguousarray(endpoints[..., 1].transpose(0, 2, 1))
    worst = np.empty((num_b, num_r, num_r), endpoints.dtype)
    dx, dy = np.empty_like(worst[0]), np.empty_like(worst[0])
    for b in range(num_b):
        _worst_distance(x[b], y[b], x[b], y[b], worst[b], dx, dy)
    cover = (worst <= threshold * threshold).astype(np.float32)
    density = cover.sum(axis=2) / (num_r + 1)  # in [0, 1): breaks ties of the first pick
    covered = np.zeros((num_b, num_r), np.float32)
    nearest = np.full((num_b, num_r), np.inf, dtype=worst.dtype)
    chosen = np.zeros((num_b, num_r), bool)
    centres = np.zeros((num_b, num_centres), np.int64)
    rows = np.arange(num_b)
    for k in range(num_centres):
        fresh = np.matmul(cover, (1.0 - covered)[..., None])[..., 0]
        # Once nothing new can be covered, spread out: prefer the rollout farthest from the centres.
        tie_break = density if k == 0 else nearest / (nearest.max(axis=1, keepdims=True) + 1.0)
        key = np.where(chosen, -1.0, fresh + 0.5 * tie_break)
        pick = np.argmax(key, axis=1)
        centres[:, k] = pick
        chosen[rows, pick] = True
        np.maximum(covered, cover[rows, pick], out=covered)
        np.minimum(nearest, worst[rows, pick], out=nearest)
    return centres


def _nms_incremental(endpoints: np.ndarray, threshold: float, num_centres: int,
                     memory_bytes: float = math.inf) -> np.ndarray:
    num_b, num_r, num_m, _ = endpoints.shape
    x = np.ascontiguousarray(endpoints[..., 0].transpose(0, 2, 1))  # [B, M, R]
    y = np.ascontiguousarray(endpoints[..., 1].transpose(0, 2, 1))
    check_aggregation_memory(num_r, memory_bytes, endpoints.dtype)
    row_bytes = num_r * _entry_bytes(endpoints.dtype)
    chunk = int(max(1, min(num_r, min(memory_bytes, NMS_CHUNK_BYTES) // row_bytes)))
    worst = np.empty((chunk, num_r), endpoints.dtype)
    dx, dy = np.empty_like(worst), np.empty_like(worst)
    cover = np.empty((chunk, num_r), bool)
    centres = np.zeros((num_b, num_centres), np.int64)
    limit = threshold * threshold

    def coverage(b: int, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances and coverage ``[len(rows), R]`` of the rollouts ``rows`` (at most ``chunk``)
        of example ``b`` to all its rollouts, in the shared buffers."""
        n = len(rows)
        _worst_distance(x[b][:, rows], y[b][:, rows], x[b], y[b], worst[:n], dx[:n], dy[:n])
        np.less_equal(worst[:n], limit, out=cover[:n])
        return worst[:n], cover[:n]

    def row_counts(b: int) -> np.ndarray:
        """How many rollouts each rollout of example ``b`` covers, chunk by chunk."""
        return np.concatenate([coverage(b, np.arange(i, min(i + chunk, num_r)))[1].sum(axis=1, dtype=np.int64)
                               for i in range(0, num_r, chunk)])

    def column_counts(b: int, rows: np.ndarray) -> np.ndarray:
        """How many of the rollouts ``rows`` of example ``b`` cover each rollout, chunk by chunk."""
        total = np.zeros(num_r, np.int64)
        for i in range(0, len(rows), chunk):
            total += coverage(b, rows[i:i + chunk])[1].sum(axis=0, dtype=np.int64)
        return total

    for b in range(num_b):
        # fresh[i]: rollouts i would newly cover. Coverage is symmetric, so when a pick covers the
        # set N, fresh drops by the column counts of N = the row counts of cover[N]: each rollout
        # is subtracted once in all, R^2 work for every mode instead of R^2 per mode.
        fresh = row_counts(b)
        density = fresh / (num_r + 1)  # in [0, 1): breaks ties of the first pick
        uncovered = np.ones(num_r, bool)
        nearest = np.full(num_r, np.inf, dtype=worst.dtype)
        chosen = np.zeros(num_r, bool)
        for k in range(num_centres):
            # Once nothing new can be covered, spread out: prefer the rollout farthest from the centres.
            tie_break = density if k == 0 else nearest / (nearest.max() + 1.0)
            key = np.where(chosen, -1.0, fresh + 0.5 * tie_break)
            pick = int(np.argmax(key))
            centres[b, k] = pick
            chosen[pick] = True
            pick_worst, pick_cover = coverage(b, np.array([pick]))
            np.minimum(nearest, pick_worst[0], out=nearest)
            newly = np.flatnonzero(pick_cover[0] & uncovered)
            fresh -= column_counts(b, newly)
            uncovered[newly] = False
    return centres


def _checked_inputs(rollouts, agent_valid) -> tuple[np.ndarray, np.ndarray]:
    """``rollouts [B, R, M, T, 2]`` as floats and ``agent_valid [B, M]`` (default all), or a
    :class:`SchemaError` naming the array."""
    rollouts = np.asarray(rollouts)
    if rollouts.ndim != 5 or rollouts.shape[-1] != 2:
        raise SchemaError(f"expected [B, R, M, T, 2], got shape {rollouts.shape}", field="rollouts")
    if not np.issubdtype(rollouts.dtype, np.floating):
        rollouts = rollouts.astype(np.float64)
    num_b, _, num_m = rollouts.shape[:3]
    agent_valid = np.ones((num_b, num_m), bool) if agent_valid is None else np.asarray(agent_valid, bool)
    if agent_valid.shape != (num_b, num_m):
        raise SchemaError(f"shape {agent_valid.shape}, expected {(num_b, num_m)}", field="agent_valid")
    return rollouts, agent_valid


def mode_probabilities(assignment: np.ndarray, log_likelihood: np.ndarray | None = None,
                       temperature: float = 1.0) -> np.ndarray:
    """Mode probabilities ``[B, C]`` from the one-hot ``assignment [B, R, C]`` of R rollouts to C
    modes: each mode's mass is its rollouts' share, or with ``log_likelihood [B, R]`` the sum of
    its rollouts' likelihoods (relative to the example's most likely rollout); then ``mass^(1 /
    temperature)``, normalised over the modes. A mode without rollouts keeps probability 0."""
    if not temperature > 0:
        raise ConfigError(f"score temperature must be positive, got {temperature}")
    weight = np.ones(assignment.shape[:2]) if log_likelihood is None else np.exp(
        log_likelihood - log_likelihood.max(axis=1, keepdims=True))
    mass = np.einsum("br,brc->bc", weight, assignment)
    if temperature != 1.0:
        with np.errstate(divide="ignore"):
            # In log space: a small mass to a large power would underflow before the normalisation.
            log_mass = np.log(mass) / temperature
        mass = np.exp(log_mass - log_mass.max(axis=1, keepdims=True))
    return mass / mass.sum(axis=1, keepdims=True)


def aggregate_rollouts(rollouts: np.ndarray, agent_valid: np.ndarray | None = None, num_modes: int = 6, *,
                       aggregation: AggregationConfig = AggregationConfig(),
                       log_likelihood: np.ndarray | None = None) -> AggregatedModes:
    """Aggregate ``rollouts [B, R, M, T, 2]`` (R joint samples of M agents over T steps) into
    ``num_modes`` joint modes per example (see the module doc for the algorithm), with the NMS
    threshold, k-means rounds and mode scores of ``aggregation`` (its ``kind`` is for
    :func:`aggregate`: these are joint modes).

    ``agent_valid [B, M]`` (default: all valid) masks agents that are padding or absent: they
    neither count in the distances nor need to be finite. Invalid agents come back as zeros in
    the modes. ``log_likelihood [B, R]`` (each joint rollout's) is what ``likelihood`` mode
    scores weigh the rollouts by (:func:`mode_probabilities`); shares ignore it.
    """
    rollouts, agent_valid = _checked_inputs(rollouts, agent_valid)
    num_b, num_r, num_m, num_t, _ = rollouts.shape
    weights = _likelihood_weights(aggregation, log_likelihood, (num_b, num_r))
    if num_modes < 1:
        raise ConfigError(f"num_modes must be at least 1, got {num_modes}")
    if num_r < 1:
        raise SchemaError("at least one rollout is needed", field="rollouts")
    threshold, iterations = aggregation.threshold, aggregation.iterations

    mask = agent_valid[:, None, :, None, None]
    # Invalid agents become zeros, so they add no distance. World coordinates (kilometres from
    # the origin in WOMD) are taken relative to each agent's mean so that squared distances keep
    # their precision; the modes get the offset back at the end.
    samples = np.where(mask, rollouts, 0)
    offset = samples.mean(axis=(1, 3), keepdims=True)  # [B, 1, M, 1, 2]
    centred = np.subtract(samples, offset, dtype=np.float64)
    num_centres = min(num_modes, num_r)
    endpoints = centred[:, :, :, -1].astype(rollouts.dtype)
    picks = _nms_picks(endpoints, threshold, num_centres, aggregation.memory_mb * 2**20)

    flat = centred.reshape(num_b, num_r, -1)
    flat_centres = flat[np.arange(num_b)[:, None], picks]  # [B, C, F]
    sq_norm = np.einsum("brf,brf->br", flat, flat)
    for round_ in range(iterations + 1):
        dist = (
            sq_norm[:, :, None]
            - 2.0 * np.matmul(flat, flat_centres.transpose(0, 2, 1))
            + np.einsum("bcf,bcf->bc", flat_centres, flat_centres)[:, None, :]
        )
        one_hot = (np.argmin(dist, axis=2)[..., None] == np.arange(num_centres)).astype(np.float64)
        if round_ == iterations:
            break
        members = one_hot.sum(axis=1)  # [B, C]
        means = np.matmul(one_hot.transpose(0, 2, 1), flat) / np.maximum(members, 1)[..., None]
        # An empty cluster keeps its centre.
        flat_centres = np.where(members[..., None] > 0, means, flat_centres)
    centres = (flat_centres.reshape(num_b, num_centres, num_m, num_t, 2) + offset).astype(rollouts.dtype)

    probabilities = mode_probabilities(one_hot, weights, aggregation.score_temperature)  # [B, C]
    rows = np.arange(num_b)[:, None]
    order = np.argsort(-probabilities, axis=1, kind="stable")
    probabilities = np.take_along_axis(probabilities, order, axis=1)
    centres = centres[rows, order]
    valid = np.ones((num_b, num_centres), bool)
    if num_centres < num_modes:
        pad = num_modes - num_centres
        centres = np.concatenate([centres, np.repeat(centres[:, :1], pad, axis=1)], axis=1)
        probabilities = np.concatenate([probabilities, np.zeros((num_b, pad), probabilities.dtype)], axis=1)
        valid = np.concatenate([valid, np.zeros((num_b, pad), bool)], axis=1)
    return AggregatedModes(trajectories=centres, probabilities=probabilities, valid=valid)


def _likelihood_weights(aggregation: AggregationConfig, log_likelihood, shape: tuple[int, ...]) -> np.ndarray | None:
    """The rollouts' log-likelihoods ``shape`` the mode scores of ``aggregation`` weigh by (None:
    shares), or a :class:`ConfigError` / :class:`SchemaError` when likelihood scores lack them."""
    if aggregation.mode_scores != "likelihood":
        return None
    if log_likelihood is None:
        raise ConfigError("likelihood mode scores need the rollouts' log-likelihoods")
    if np.shape(log_likelihood) != shape:
        raise SchemaError(f"shape {np.shape(log_likelihood)}, expected {shape}", field="log_likelihood")
    return np.asarray(log_likelihood, np.float64)


def aggregate_marginal(rollouts: np.ndarray, agent_valid: np.ndarray | None = None, num_modes: int = 6, *,
                       aggregation: AggregationConfig = AggregationConfig(),
                       log_likelihood: np.ndarray | None = None) -> AgentModes:
    """Aggregate ``rollouts [B, R, M, T, 2]`` into ``num_modes`` modes **per agent**: the NMS +
    k-means of :func:`aggregate_rollouts` run on each agent's R trajectories alone (coverage by
    that agent's endpoint only). ``agent_valid [B, M]`` marks the agents to aggregate; others
    come back as zeros. ``log_likelihood [B, R, M]`` holds each agent's own part of each
    rollout's log-likelihood, which likelihood mode scores weigh that agent's modes by."""
    rollouts, agent_valid = _checked_inputs(rollouts, agent_valid)
    num_b, num_r, num_m, num_t, _ = rollouts.shape
    # Every (example, agent) becomes an example of one agent.
    single = np.moveaxis(rollouts, 2, 1).reshape(num_b * num_m, num_r, 1, num_t, 2)
    weights = _likelihood_weights(aggregation, log_likelihood, (num_b, num_r, num_m))
    if weights is not None:
        weights = np.moveaxis(weights, 2, 1).reshape(num_b * num_m, num_r)
    modes = aggregate_rollouts(single, agent_valid.reshape(-1, 1), num_modes, aggregation=aggregation,
                               log_likelihood=weights)
    k = modes.probabilities.shape[1]
    return AgentModes(trajectories=modes.trajectories.reshape(num_b, num_m, k, num_t, 2),
                      probabilities=modes.probabilities.reshape(num_b, num_m, k),
                      valid=modes.valid.reshape(num_b, num_m, k), joint=False)


def aggregate(rollouts: np.ndarray, agent_valid: np.ndarray | None = None, num_modes: int = 6, *,
              aggregation: AggregationConfig = AggregationConfig(),
              log_likelihood: np.ndarray | None = None) -> AgentModes:
    """Modes of ``rollouts [B, R, M, T, 2]`` in the per-agent layout, by ``aggregation``: per agent
    (:func:`aggregate_marginal`) or per joint future (:func:`aggregate_rollouts`) as its ``kind``
    says. Likelihood mode scores need the rollouts' per-agent ``log_likelihood [B, R, M]``, summed
    over the valid agents for joint modes."""
    if aggregation.kind == "marginal":
        return aggregate_marginal(rollouts, agent_valid, num_modes, aggregation=aggregation,
                                  log_likelihood=log_likelihood)
    rollouts, agent_valid = _checked_inputs(rollouts, agent_valid)
    weights = _likelihood_weights(aggregation, log_likelihood, agent_valid.shape[:1] + rollouts.shape[1:3])
    if weights is not None:
        weights = np.where(agent_valid[:, None], weights, 0.0).sum(axis=2)
    return per_agent(aggregate_rollouts(rollouts, agent_valid, num_modes, aggregation=aggregation,
                                        log_likelihood=weights))
