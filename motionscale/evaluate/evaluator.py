"""The evaluation loop: batches of examples -> predicted modes (world frame) -> metrics.

Two populations of modes come from the same prediction (docs/evaluate.md): ``modes`` (K = 12) for minADE,
minFDE and wADE, ``womd_modes`` (K = 6) for the WOMD motion metrics. Both are evaluated for the
*evaluated agents* of every example: its modeled agents (``modeled/valid``), or only those that
are also in the scene's ``tracks_to_predict`` (``agents="tracks-to-predict"``, WOMD's challenge
population). The AV is its own group in the displacement metrics and a vehicle in the WOMD
breakdowns (as in the official op, which knows no AV).

Modes are per agent (:class:`~motionscale.predict.aggregate.AgentModes`): by default each agent's own
(marginal) modes; with joint aggregation, the joint modes seen per agent. The WOMD metrics see each
evaluated agent as one prediction of one object, scored by its modes' probabilities, so their miss
rate, mAP and overlap are the standard per-agent WOMD Motion Prediction numbers.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from motionscale.predict.aggregate import AgentModes
from motionscale.data.scene import AGENT_GROUPS, agent_group
from motionscale.errors import ConfigError
from motionscale.evaluate.truth import future_truth, womd_ground_truth
from motionscale.evaluate.results import GroupDisplacement, Metrics, WomdMetrics
from motionscale.examples import SceneExample, stack_arrays
from motionscale.metrics import MotionMetricsAccumulator, average_displacement
from motionscale.metrics.womd import REPORTED_OBJECT_TYPES

GROUPS = ("all", *AGENT_GROUPS)
"""Agent groups of the displacement metrics: every evaluated agent, then
:data:`~motionscale.data.scene.AGENT_GROUPS` (vehicle excludes the AV; agents of type OTHER/UNSET
count only in ``all``)."""

AGENT_SETS = ("modeled", "tracks-to-predict")


@dataclass
class DisplacementAccumulator:
    """Running sums of minADE, minFDE and wADE per :data:`GROUPS`, averaged over agents.

    minADE / wADE average over each agent's valid future steps (agents with none are left out);
    minFDE is taken at the last action step, for agents valid there.
    """

    sums: np.ndarray = field(default_factory=lambda: np.zeros((len(GROUPS), 3)))
    counts: np.ndarray = field(default_factory=lambda: np.zeros((len(GROUPS), 2), np.int64))

    def update(self, modes: AgentModes, truth_xy: np.ndarray, truth_valid: np.ndarray,
               groups: np.ndarray, evaluated: np.ndarray) -> None:
        """Add a batch: ``modes`` ``[B, M, K, T, 2]``, ``truth_xy [B, M, T, 2]``, ``truth_valid
        [B, M, T]``, ``groups [B, M]`` (:func:`~motionscale.data.scene.agent_group`),
        ``evaluated [B, M]``."""
        prediction = modes.trajectories
        with np.errstate(invalid="ignore"):
            ade = average_displacement(prediction, truth_xy, truth_valid)  # [B, M, K]
        last = np.hypot(*np.moveaxis(prediction[..., -1, :] - truth_xy[:, :, None, -1, :], -1, 0))  # [B, M, K]
        has_steps = evaluated & truth_valid.any(axis=-1)
        has_last = evaluated & truth_valid[..., -1]
        min_ade = np.where(has_steps, np.where(has_steps[..., None], ade, 0.0).min(axis=-1), 0.0)
        wade = np.where(has_steps, np.sum(modes.probabilities * np.where(has_steps[..., None], ade, 0.0), -1), 0.0)
        min_fde = np.where(has_last, last.min(axis=-1), 0.0)
        for g, name in enumerate(GROUPS):
            member = np.ones_like(groups, bool) if name == "all" else groups == g - 1
            self.sums[g] += [min_ade[member & has_steps].sum(), min_fde[member & has_last].sum(),
                             wade[member & has_steps].sum()]
            self.counts[g] += [(member & has_steps).sum(), (member & has_last).sum()]

    def result(self) -> dict[str, dict[str, float | int | None]]:
        """``{group: {"agents", "min_ade", "wade", "agents_at_end", "min_fde"}}``; None where a
        group has no agent."""
        out = {}
        for g, name in enumerate(GROUPS):
            n, n_end = (int(c) for c in self.counts[g])
            out[name] = {
                "agents": n,
                "min_ade": float(self.sums[g, 0] / n) if n else None,
                "wade": float(self.sums[g, 2] / n) if n else None,
                "agents_at_end": n_end,
                "min_fde": float(self.sums[g, 1] / n_end) if n_end else None,
            }
        return out


def womd_inputs(items: Sequence[SceneExample], modes: AgentModes, tracks: np.ndarray,
                evaluated: np.ndarray) -> dict[str, np.ndarray]:
    """The official op's arrays for a batch: every evaluated agent ``(b, m)`` is one joint
    prediction of one object (its scene track), with the K modes as trajectories scored by
    their probabilities; the ground truth of all scene tracks is padded to the batch's largest
    scene (padding tracks are invalid)."""
    truths = [womd_ground_truth(item.scene, item.example.current_index) for item in items]
    num_b, num_a = len(items), max(t["object_type"].shape[0] for t in truths)
    gt = np.zeros((num_b, num_a) + truths[0]["ground_truth_trajectory"].shape[1:], np.float32)
    gt_valid = np.zeros((num_b, num_a, gt.shape[2]), bool)
    types = np.zeros((num_b, num_a), np.int64)
    for b, truth in enumerate(truths):
        a = truth["object_type"].shape[0]
        gt[b, :a], gt_valid[b, :a], types[b, :a] = (
            truth["ground_truth_trajectory"], truth["ground_truth_is_valid"], truth["object_type"])
    return {
        "prediction_trajectory": modes.trajectories[:, :, :, None],  # [B, M, K, 1, T, 2]
        "prediction_score": modes.probabilities,
        "ground_truth_trajectory": gt,
        "ground_truth_is_valid": gt_valid,
        "prediction_ground_truth_indices": np.clip(tracks, 0, None)[..., None],
        "prediction_ground_truth_indices_mask": evaluated[..., None],
        "object_type": types,
    }


def womd_by_type(result: dict) -> dict[str, dict[str, dict[str, float]]]:
    """The accumulator's flat breakdown lists as ``{type: {"3s": {metric: value}}}``."""
    from motionscale.metrics.womd import METRIC_NAMES, MotionMetricsConfig

    cfg = MotionMetricsConfig()
    horizons = [f"{(s.measurement_step + 1) / cfg.prediction_steps_per_second:g}s" for s in cfg.step_configurations]
    out: dict[str, dict[str, dict[str, float]]] = {}
    for t, (_, prefix) in enumerate(REPORTED_OBJECT_TYPES):
        name = prefix.removeprefix("TYPE_").lower()
        out[name] = {h: {m: result[m][t * len(horizons) + s] for m in METRIC_NAMES} for s, h in enumerate(horizons)}
    return out


@dataclass
class Evaluation:
    """Everything accumulated by :func:`run_evaluation`."""

    displacement: DisplacementAccumulator = field(default_factory=DisplacementAccumulator)
    womd: MotionMetricsAccumulator = field(default_factory=MotionMetricsAccumulator)
    examples: int = 0
    scenes: set = field(default_factory=set)
    plotted: list = field(default_factory=list)
    by_rollouts: dict = field(default_factory=dict)
    """R -> :class:`Evaluation` of the modes from the first R rollouts (a nested sweep), for
    every R of ``rollout_counts`` but the largest, which is this evaluation itself."""


def batches(items: Iterable[SceneExample], size: int, limit: int | None) -> Iterator[list[SceneExample]]:
    """``items`` in lists of ``size`` (the last one shorter), stopping after ``limit`` items."""
    batch: list[SceneExample] = []
    for n, item in enumerate(items):
        if limit is not None and n >= limit:
            break
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def run_evaluation(items: Iterable[SceneExample], predictor, *, config, modes: int = 12, womd_modes: int = 6,
                   batch_size: int = 8, max_examples: int | None = None, agents: str = "modeled",
                   keep_for_plots: int = 0, progress=None, rollout_counts: Sequence[int] | None = None) -> Evaluation:
    """Predict and score every item; the first ``keep_for_plots`` items are kept in
    :attr:`Evaluation.plotted` as ``(item, womd_modes_of_its_batch, row_in_batch, evaluated [M])``. ``progress`` (a tqdm bar or
    None) is advanced per example. ``rollout_counts`` (a model predictor's ``predict_nested``)
    also scores the modes of the first R rollouts for each R, from the same samples, in
    :attr:`Evaluation.by_rollouts`; the largest R is the main result."""
    if agents not in AGENT_SETS:
        raise ConfigError(f"--agents must be one of {', '.join(AGENT_SETS)}, got {agents!r}")
    if modes < 1 or womd_modes < 1 or batch_size < 1:
        raise ConfigError("--modes, --womd-modes and --batch must be >= 1")
    if max_examples is not None and max_examples < 1:
        raise ConfigError(f"--max-examples must be >= 1, got {max_examples}")
    needed = MotionMetricsAccumulator().config.num_prediction_steps
    if config.future_steps < needed or config.tokens.steps_per_second != 2.0 or config.scene_steps_per_second != 10.0:
        raise ConfigError(f"the WOMD metrics need >= {needed} action steps at 2 Hz on 10 Hz scenes; the example config "
                          f"{config.name!r} has {config.future_steps} at {config.tokens.steps_per_second:g} Hz")
    result = Evaluation()
    nested = sorted(set(rollout_counts)) if rollout_counts else []
    result.by_rollouts = {r: Evaluation() for r in nested[:-1]}
    stride = config.action_stride
    for batch in batches(items, batch_size, max_examples):
        arrays = stack_arrays(batch)
        tracks = arrays["modeled/track_index"].astype(np.int64)
        evaluated = arrays["modeled/valid"].astype(bool) & (tracks >= 0)
        if agents == "tracks-to-predict":
            evaluated &= np.stack([np.isin(tracks[b], item.scene.tracks_to_predict) for b, item in enumerate(batch)])
        truth = [future_truth(item.scene, item.example.current_index, tracks[b], config.future_steps, stride)
                 for b, item in enumerate(batch)]
        truth_xy, truth_valid = np.stack([t[0] for t in truth]), np.stack([t[1] for t in truth])
        groups = agent_group(arrays["modeled/is_av"], arrays["modeled/object_type"])
        if nested:
            predictions = predictor.predict_nested(batch, arrays, (modes, womd_modes), nested)
        else:
            predictions = {None: predictor.predict(batch, arrays, (modes, womd_modes))}
        for r, (ade_modes, metric_modes) in predictions.items():
            target = result.by_rollouts.get(r, result)  # the largest R (or the only one) is the result itself
            target.displacement.update(ade_modes, truth_xy, truth_valid, groups, evaluated)
            target.womd.update(**womd_inputs(batch, metric_modes, tracks, evaluated))
            if target is not result:
                target.examples += len(batch)
        for b, item in enumerate(batch):
            if len(result.plotted) < keep_for_plots:
                result.plotted.append((item, predictions[nested[-1] if nested else None][1], b, evaluated[b]))
            result.scenes.add(item.scene.scenario_id)
        result.examples += len(batch)
        if progress is not None:
            progress.update(len(batch))
    return result


def summarize(result: Evaluation, *, wall_s: float) -> Metrics:
    """The metrics of a finished evaluation (and of each R of a nested rollout sweep)."""
    womd = result.womd.result()
    by_rollouts = {str(r): summarize(dataclasses.replace(sub, scenes=result.scenes), wall_s=wall_s)
                   for r, sub in sorted(result.by_rollouts.items())}
    return Metrics(by_rollouts=by_rollouts,
        examples=result.examples, scenes=len(result.scenes),
        displacement={group: GroupDisplacement(**values) for group, values in result.displacement.result().items()},
        womd={kind: {h: WomdMetrics(**values) for h, values in horizons.items()}
              for kind, horizons in womd_by_type(womd).items()},
        womd_flat={k: [float(x) for x in v] if k != "breakdown_names" else list(v) for k, v in womd.items()},
        wall_s=wall_s, examples_per_s=result.examples / wall_s if wall_s > 0 else None)
