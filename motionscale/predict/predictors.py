"""Predictors: a trained model (sampled joint rollouts aggregated into modes) and the kinematic
baselines (one mode of probability 1), behind one :class:`Predictor` protocol.

Both map a batch of :class:`~motionscale.examples.SceneExample` and its stacked example arrays to
per-agent :class:`~motionscale.predict.aggregate.AgentModes` in the **world** frame at the action
rate, for each requested number of modes, so everything after prediction (evaluation, and next
the closed-loop planner) is shared.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from motionscale.errors import ConfigError
from motionscale.examples import ExampleConfig, SceneExample
from motionscale.predict.aggregate import AgentModes, AggregationConfig, aggregate
from motionscale.predict.frames import decode_rollouts
from motionscale.tokens.tokenizer import VerletTokenizer


class Predictor(Protocol):
    """What evaluation needs of a predictor."""

    def predict(self, items: Sequence[SceneExample], arrays: dict[str, np.ndarray],
                num_modes: Sequence[int]) -> list[AgentModes]:
        """Per-agent world-frame modes of a batch, once per entry of ``num_modes``."""

    def settings(self, modes: int, womd_modes: int, rollout_counts: Sequence[int]) -> dict[str, Any]:
        """What this predictor does when asked for ``modes`` (distance metrics) and ``womd_modes``
        (WOMD metrics) modes over the sorted ``rollout_counts``, under the names of an evaluation
        report's settings: ``modes``, ``womd_modes``, ``rollout_counts`` (the nested sweep it
        evaluates, None for one prediction per batch) and those of its own it has among
        ``rollouts``, ``inference_flops_per_example``, ``top_p``, ``temperature``, ``seed``,
        ``threshold``, ``iterations``, ``aggregation``, ``mode_scores``, ``score_temperature``,
        ``memory_mb``."""


BASELINES = ("constant-velocity", "ctrv")


def example_seed(seed: int, example: int) -> int:
    """The sampling seed of the ``example``-th predicted example of a run seeded ``seed``."""
    return (seed * 1_000_003 + example) % (2**63)


def rollout_bytes(model_cfg) -> int:
    """Estimated memory of one rollout row while sampling: the per-layer self-attention K/V cache
    plus one step's attention scores, float32. (The cross-attention K/V are stored once per
    example and shared by its rollouts, so they do not grow with the rollouts.)"""
    tokens = model_cfg.scene_tokens + model_cfg.decoder_tokens
    heads = model_cfg.num_heads
    return 4 * (2 * model_cfg.layers * model_cfg.width * model_cfg.decoder_tokens
                + heads * model_cfg.num_agents * tokens)


CPU_SAMPLING_MB = 1024.0
"""The sampling memory budget on the CPU (``memory_mb`` None)."""
GPU_SAMPLING_SHARE = 0.5
"""Share of a GPU's free memory (at the predictor's start) a sampling call may take (``memory_mb`` None)."""


def sampling_memory_mb(device) -> float:
    """The default sampling budget on ``device``: :data:`CPU_SAMPLING_MB` on the CPU,
    :data:`GPU_SAMPLING_SHARE` of a CUDA device's free memory."""
    import torch

    device = torch.device(device)
    if device.type != "cuda":
        return CPU_SAMPLING_MB
    return GPU_SAMPLING_SHARE * torch.cuda.mem_get_info(device)[0] / 2**20


def rollout_chunks(examples: int, rollouts: int, row_bytes: int, memory_bytes: int) -> list[int]:
    """Sizes of the rollout chunks sampled per call for ``examples`` examples so that ``examples
    x chunk`` rows fit in ``memory_bytes`` (at least one rollout per call)."""
    per_call = max(1, int(memory_bytes // max(row_bytes * examples, 1)))
    full, rest = divmod(rollouts, min(per_call, rollouts))
    return [min(per_call, rollouts)] * full + ([rest] if rest else [])


class ModelPredictor:
    """R joint rollouts per example from a :class:`~motionscale.model.motionlm.MotionLM`, decoded
    to the world frame and aggregated (NMS + k-means) into modes as ``aggregation`` says (an
    :class:`~motionscale.predict.aggregate.AggregationConfig`: per agent by default, threshold,
    rounds and mode scores).

    Every example gets its own CPU ``torch.Generator``, seeded from ``seed`` and the example's
    position in the order examples are predicted, so a run is deterministic for a seed whatever
    the batch size and memory budget (which sets the rollout chunks) and draws the same random
    numbers on every device, and the first R rollouts of an example are the same for every larger
    R (nested sweeps). The scenes of a batch are encoded once for all its rollout chunks.
    ``memory_mb`` (one sampling call's budget) defaults by device (:func:`sampling_memory_mb`).
    """

    def __init__(self, model, config: ExampleConfig, *, rollouts: int = 64, top_p: float = 0.95,
                 temperature: float = 1.0, seed: int = 0, device: str = "cpu", memory_mb: float | None = None,
                 aggregation: AggregationConfig = AggregationConfig()) -> None:
        import torch

        from motionscale.predict.sampling import SamplingConfig

        if rollouts < 1:
            raise ConfigError(f"--rollouts must be >= 1, got {rollouts}")
        memory_mb = sampling_memory_mb(device) if memory_mb is None else memory_mb
        if not memory_mb > 0:
            raise ConfigError(f"--memory-mb must be positive, got {memory_mb}")
        on_device = next(model.parameters()).device == torch.device(device)
        # The caller's model stays where it is: sampling runs on a copy when devices differ.
        self.model = model if on_device else copy.deepcopy(model).to(device)
        self.config = config
        self.tokenizer = VerletTokenizer(config.tokens)
        self.rollouts = rollouts
        self.sampling = SamplingConfig(top_p=top_p, temperature=temperature)
        self.device = torch.device(device)
        self.seed = seed
        self.examples_drawn = 0
        self.memory_mb = memory_mb
        self.aggregation = aggregation

    def settings(self, modes: int, womd_modes: int, rollout_counts: Sequence[int]) -> dict[str, Any]:
        """Every setting :meth:`Predictor.settings` names: the modes asked for, the largest R
        sampled and the sweep's counts (None for one R), the model's and the aggregation's FLOPs
        per example for each R (docs/evaluate.md), the sampling and aggregation settings."""
        from motionscale.model.accounting import inference_flops

        flops = {str(r): inference_flops(self.model.cfg, r, womd_modes, iterations=self.aggregation.iterations,
                                         marginal=self.aggregation.kind == "marginal") for r in rollout_counts}
        return {"modes": modes, "womd_modes": womd_modes, "rollouts": self.rollouts,
                "rollout_counts": list(rollout_counts) if len(rollout_counts) > 1 else None,
                "inference_flops_per_example": {r: {"model": f.model, "aggregation": f.aggregation, "total": f.total}
                                                for r, f in flops.items()},
                "top_p": self.sampling.top_p, "temperature": self.sampling.temperature, "seed": self.seed,
                "threshold": self.aggregation.threshold, "iterations": self.aggregation.iterations,
                "aggregation": self.aggregation.kind, "mode_scores": self.aggregation.mode_scores,
                "score_temperature": self.aggregation.score_temperature, "memory_mb": self.memory_mb}

    def sample_tokens(self, arrays: dict[str, np.ndarray], rollouts: int | None = None, log_likelihood: bool = False):
        """Rollout tokens ``[B, R, M, T]`` (torch, on the device) for stacked example arrays,
        ``rollouts`` of them (default: the predictor's), sampled in rollout chunks that fit the
        memory budget; with ``log_likelihood`` also each agent's log-likelihood ``[B, R, M]``
        (:func:`~motionscale.predict.sampling.sample_rollouts`)."""
        import torch

        from motionscale.model.inputs import modality_names, to_model_batch
        from motionscale.predict.sampling import encode_scene, sample_rollouts

        batch = to_model_batch({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()},
                               modality_names(arrays), self.device)
        chunks = rollout_chunks(batch.size, rollouts or self.rollouts, rollout_bytes(self.model.cfg),
                                 self.memory_mb * 2**20)
        first, self.examples_drawn = self.examples_drawn, self.examples_drawn + batch.size
        generators = [torch.Generator().manual_seed(example_seed(self.seed, first + b)) for b in range(batch.size)]
        encoding = encode_scene(self.model, batch.scene)
        parts = [sample_rollouts(self.model, batch.scene, batch.agents, n, self.sampling, generators,
                                 log_likelihood=log_likelihood, encoding=encoding) for n in chunks]
        if not log_likelihood:
            return torch.cat(parts, dim=1)
        return tuple(torch.cat([part[i] for part in parts], dim=1) for i in range(2))

    def rollouts_world(self, arrays: dict[str, np.ndarray], rollouts: int | None = None) -> np.ndarray:
        """World positions ``[B, R, M, T, 2]`` of freshly sampled rollouts (``rollouts`` of them,
        default the predictor's)."""
        return decode_rollouts(self.sample_tokens(arrays, rollouts), arrays, self.tokenizer)

    def predict(self, items: Sequence[SceneExample], arrays: dict[str, np.ndarray],
                num_modes: Sequence[int]) -> list[AgentModes]:
        """One :class:`AgentModes` per entry of ``num_modes``, all from the same rollouts."""
        return self.predict_nested(items, arrays, num_modes, [self.rollouts])[self.rollouts]

    def predict_nested(self, items: Sequence[SceneExample], arrays: dict[str, np.ndarray],
                       num_modes: Sequence[int], rollout_counts: Sequence[int]) -> dict[int, list[AgentModes]]:
        """Modes from the first R rollouts for every R of ``rollout_counts`` (each at most
        ``self.rollouts``), all from one sample of ``max(rollout_counts)``: the sampler's rollouts
        are nested, so the first R are exactly what a sample of R would have drawn."""
        counts = sorted(set(int(r) for r in rollout_counts))
        if not counts or counts[0] < 1 or counts[-1] > self.rollouts:
            raise ConfigError(f"rollout counts must lie in 1..{self.rollouts}, got {list(rollout_counts)}")
        tokens, log_likelihood = self.sample_tokens(arrays, counts[-1], log_likelihood=True)
        rollouts = decode_rollouts(tokens, arrays, self.tokenizer)
        log_likelihood = log_likelihood.cpu().numpy()
        valid = np.asarray(arrays["modeled/valid"], bool)
        return {r: [aggregate(rollouts[:, :r], valid, k, aggregation=self.aggregation,
                              log_likelihood=log_likelihood[:, :r]) for k in num_modes] for r in counts}


class BaselinePredictor:
    """A kinematic baseline (:mod:`motionscale.predict.baselines`) for the modeled agents: **one mode of
    probability 1** per example, whatever number of modes is asked for (K identical modes would
    add nothing to minADE/wADE and only tie scores in mAP)."""

    def __init__(self, name: str, config: ExampleConfig) -> None:
        if name not in BASELINES:
            raise ConfigError(f"unknown baseline {name!r}; choose one of {', '.join(BASELINES)}")
        self.name = name
        self.config = config

    def settings(self, modes: int, womd_modes: int, rollout_counts: Sequence[int]) -> dict[str, Any]:
        """One mode whatever is asked, no rollouts and no sweep."""
        return {"modes": 1, "womd_modes": 1, "rollout_counts": None}

    def predict(self, items: Sequence[SceneExample], arrays: dict[str, np.ndarray],
                num_modes: Sequence[int]) -> list[AgentModes]:
        """The baseline's single mode, world frame, ``[B, M, 1, T, 2]``, once per ``num_modes``."""
        from motionscale.predict.baselines import constant_turn_rate_velocity, constant_velocity

        predictor = constant_velocity if self.name == "constant-velocity" else constant_turn_rate_velocity
        tracks = np.asarray(arrays["modeled/track_index"], np.int64)
        valid = np.asarray(arrays["modeled/valid"], bool)
        num_b, num_m = tracks.shape
        steps = self.config.future_steps
        out = np.zeros((num_b, num_m, 1, steps, 2))
        for b, item in enumerate(items):
            scene = dataclasses.replace(item.scene, current_index=item.example.current_index)
            rows = np.flatnonzero(valid[b])
            prediction = predictor(scene, tracks[b, rows], num_steps=steps, rate=self.config.tokens.steps_per_second)
            out[b, rows, 0] = prediction[:, 0]
        modes = AgentModes(trajectories=out, probabilities=np.ones((num_b, num_m, 1)),
                           valid=np.ones((num_b, num_m, 1), bool), joint=False)
        return [modes for _ in num_modes]
