"""The WOMD motion metrics (minADE, minFDE, miss rate, overlap rate, mAP, soft mAP), in numpy.

A drop-in for waymo-open-dataset's ``py_metrics_ops.motion_metrics`` op (2024 rules,
``motion_metrics.cc``): :func:`womd_motion_metrics` takes the op's arrays and returns its outputs,
in the same breakdown order (vehicle, pedestrian, cyclist x each measurement step). The
evaluation set can be fed in batches through :class:`MotionMetricsAccumulator`; mAP is then
computed over all of it, as the official op does when given the whole set in one call, while the
memory stays bounded by one batch plus the per-bucket score lists.

Definitions (see docs/metrics.md for the quirks reproduced; every output agrees with the op to
1e-4 on the golden cases of tests/data/womd_metrics_golden, womd_metrics_rules and
womd_metrics_diff):

- A *joint prediction* is row ``(b, m)``: ``K`` trajectories of the ``N`` objects
  ``prediction_ground_truth_indices[b, m]`` (those whose mask is set), scored by
  ``prediction_score[b, m]``. Only the first ``max_predictions`` trajectories are used, as given
  (the overlap rate normalises the scores over all K first, see below).
- Prediction step ``i`` is track step ``track_history_samples + (i + 1) * r`` with ``r =
  track_steps_per_second / prediction_steps_per_second`` (0.5 s, 1 s, ... after the current step).
- For a measurement step ``s``: ADE averages over the valid steps ``<= s`` of each object, then
  over the objects, and needs every object to have such a step; FDE, miss and mAP need every
  object valid at ``s`` (else the joint prediction is left out of them). A trajectory misses
  when any object's displacement, rotated into its ground-truth heading at ``s`` and divided by
  the speed scale of the object's current state (``speed_scale_lower`` below
  ``speed_lower_bound``, ``speed_scale_upper`` above ``speed_upper_bound``, linear between; the
  current state is read as stored, valid or not), exceeds the lateral or longitudinal threshold;
  the joint prediction misses when every trajectory misses. Config values are rounded to float32,
  as the op's proto holds them.
- Overlap (``ComputeOverlapRate`` / ``PredictionToPolygon`` of 1.6.7), for every joint prediction
  of the type, at every measurement step:

  1. the trajectory tested is the first maximum of ``score / sum(score)`` over all K scores (a
     float32 sum; equal shares if it is 0), among the first ``max_predictions`` — the
     highest-scoring one for positive scores, the *lowest* for scores with a negative sum;
  2. each of its objects is tested at every prediction step ``<= s``, whether or not its own
     ground truth is valid there;
  3. the predicted box is centred on the predicted point; its heading comes from the predicted
     points alone (:func:`prediction_headings`: step 0 along the first segment, the last step
     along the last, interior steps the circular mean of the two segment angles; a zero-length
     segment has angle 0);
  4. its length and width are the object's ground-truth values *at that step's track step* as
     stored: at an invalid step, -1 values (tf.Example) give a 1 m x 1 m box, zeros give no box
     (nor do a length and width of opposite signs);
  5. obstacles are the ground-truth boxes of every other object valid at the current step and at
     that step (the other objects of the joint prediction included, by their ground truth; their
     predictions are never tested against each other);
  6. the joint prediction overlaps when some box intersects an obstacle with a *positive* area
     (:func:`~motionscale.metrics.boxes.boxes_overlap`; above 5e-11 m^2, where the op's polygon
     area stops being 0): boxes that only touch do not count.
- mAP: per (object type, step, trajectory type) bucket, every trajectory is a sample with its
  score; the best-scored non-miss of a joint prediction is a true positive and every other
  trajectory a false positive (soft mAP leaves the later non-misses out instead). The trajectory
  type of a joint prediction is the highest-ranked type among its objects that have one
  (stationary < straight < straight-right < straight-left < right < left < left U-turn < right
  U-turn, then right U-turns folded into right turns); one without any is left out of mAP. The
  precision-recall curve has one point per distinct score (tied samples enter together, as the
  golden outputs require); AP is the area under its precision envelope against recall (recall's
  denominator: the number of joint predictions in the bucket); mAP is the mean over the buckets
  with at least one joint prediction.
- An index to an object without any valid state is taken, as the op does (it only makes tracks
  of objects valid somewhere, and a missing index maps to the first track), as the first object
  of the scenario that has one. Object ids are assumed unique (the op skips the predicted object
  by id).
- A breakdown without any joint prediction of its type reports -1 for every metric; one whose
  accumulators are empty (e.g. the ground truth is invalid at the step) reports 0.
- The type of a joint prediction of mixed types is the rarest: cyclist, then pedestrian, then
  vehicle. Objects of other types are not reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from motionscale.errors import ConfigError, SchemaError
from motionscale.metrics.boxes import boxes_overlap
from motionscale.metrics.trajectory_types import (
    NUM_TRAJECTORY_TYPES,
    RIGHT_TURN,
    RIGHT_U_TURN,
    TYPE_PRIORITY,
    classify_tracks,
)

# Columns of ground_truth_trajectory.
GT_X, GT_Y, GT_LENGTH, GT_WIDTH, GT_HEADING, GT_VX, GT_VY = range(7)

REPORTED_OBJECT_TYPES: tuple[tuple[int, str], ...] = ((1, "TYPE_VEHICLE"), (2, "TYPE_PEDESTRIAN"), (3, "TYPE_CYCLIST"))
"""(WOMD object type code, breakdown name prefix), in the official output order."""

# A joint prediction of mixed types gets the type with the highest rank here (the rarest type).
_TYPE_RANK = np.array([0, 1, 2, 3, 0], dtype=np.int8)  # UNSET, VEHICLE, PEDESTRIAN, CYCLIST, OTHER

# Kinds of mAP samples: a miss, the best-scored hit of its joint prediction, a later hit.
_FALSE_POSITIVE, _TRUE_POSITIVE, _LATER_HIT = 0, 1, 2

METRIC_NAMES: tuple[str, ...] = (
    "min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision", "soft_mean_average_precision",
)


@dataclass(frozen=True)
class StepConfig:
    """One measurement step (an index into the 2 Hz prediction) and its miss thresholds (m)."""

    measurement_step: int
    lateral_miss_threshold: float
    longitudinal_miss_threshold: float


@dataclass(frozen=True)
class MotionMetricsConfig:
    """The official ``MotionMetricsConfig`` fields; the defaults are the 2024 challenge's."""

    track_steps_per_second: int = 10
    prediction_steps_per_second: int = 2
    track_history_samples: int = 10
    track_future_samples: int = 80
    speed_lower_bound: float = 1.4
    speed_upper_bound: float = 11.0
    speed_scale_lower: float = 0.5
    speed_scale_upper: float = 1.0
    step_configurations: tuple[StepConfig, ...] = field(
        default_factory=lambda: (StepConfig(5, 1.0, 2.0), StepConfig(9, 1.8, 3.6), StepConfig(15, 3.0, 6.0))
    )
    max_predictions: int = 6

    def __post_init__(self) -> None:
        if self.track_steps_per_second <= 0 or self.prediction_steps_per_second <= 0:
            raise ConfigError("track_steps_per_second and prediction_steps_per_second must be positive")
        if self.track_steps_per_second % self.prediction_steps_per_second:
            raise ConfigError("track_steps_per_second must be a multiple of prediction_steps_per_second")
        if self.speed_upper_bound <= self.speed_lower_bound:
            raise ConfigError("speed_upper_bound must exceed speed_lower_bound")
        if self.max_predictions < 1:
            raise ConfigError("max_predictions must be at least 1")
        if not self.step_configurations:
            raise ConfigError("step_configurations must not be empty")
        for step in self.step_configurations:
            if not 0 <= step.measurement_step < self.num_prediction_steps:
                raise ConfigError(
                    f"measurement_step {step.measurement_step} is outside 0..{self.num_prediction_steps - 1}"
                )

    @property
    def step_ratio(self) -> int:
        """Track steps per prediction step."""
        return self.track_steps_per_second // self.prediction_steps_per_second

    @property
    def num_prediction_steps(self) -> int:
        """Prediction steps covering the future (16 for WOMD)."""
        return self.track_future_samples // self.step_ratio

    @property
    def prediction_track_steps(self) -> np.ndarray:
        """The track step of every prediction step, ``[num_prediction_steps]``."""
        return self.track_history_samples + (np.arange(self.num_prediction_steps) + 1) * self.step_ratio

    def breakdown_names(self) -> list[str]:
        """Output names, e.g. ``TYPE_VEHICLE_5``: object type major, measurement step minor."""
        return [f"{name}_{s.measurement_step}" for _, name in REPORTED_OBJECT_TYPES for s in self.step_configurations]


def _f32(value: float) -> float:
    """A config value as the op sees it: the proto stores it as float32."""
    return float(np.float32(value))


def speed_scale(speed: np.ndarray, config: MotionMetricsConfig) -> np.ndarray:
    """The miss-threshold scale for a current speed (m/s): clamped linear ramp between the bounds
    (the bounds and scales rounded to float32, as the op's config proto holds them)."""
    lower, upper = _f32(config.speed_lower_bound), _f32(config.speed_upper_bound)
    scale_lower, scale_upper = _f32(config.speed_scale_lower), _f32(config.speed_scale_upper)
    fraction = np.clip((np.asarray(speed, np.float64) - lower) / (upper - lower), 0.0, 1.0)
    return scale_lower + (scale_upper - scale_lower) * fraction


def misses(delta: np.ndarray, heading: np.ndarray, scale: np.ndarray, step: StepConfig) -> np.ndarray:
    """The op's miss rule at ``step``: whether displacements ``delta [..., 2]`` (prediction minus
    truth), split along and across the truth's ``heading [...]`` and divided by the
    :func:`speed_scale` ``scale [...]``, exceed the step's longitudinal or lateral threshold."""
    dx, dy = delta[..., 0], delta[..., 1]
    # As the op: displacement divided by the speed scale against the float32 threshold.
    longitudinal = np.abs(np.cos(heading) * dx + np.sin(heading) * dy) / scale
    lateral = np.abs(-np.sin(heading) * dx + np.cos(heading) * dy) / scale
    return (lateral > _f32(step.lateral_miss_threshold)) | (longitudinal > _f32(step.longitudinal_miss_threshold))


def average_precision(scores: np.ndarray, true_positive: np.ndarray, num_ground_truth: int) -> float:
    """AP of samples ``(score, is true positive)`` against ``num_ground_truth`` positives.

    The precision-recall curve has one point per distinct score (the samples scoring at least
    that much), so tied samples enter together and their order does not matter; AP is the area
    under the precision envelope (the running maximum of precision from the right) against recall.
    """
    if num_ground_truth <= 0 or len(scores) == 0:
        return 0.0
    scores = np.asarray(scores, np.float64)
    order = np.argsort(-scores, kind="stable")
    ranked = scores[order]
    hits = np.cumsum(np.asarray(true_positive, bool)[order])
    # The last sample of each run of equal scores closes that threshold's point.
    closes = np.r_[ranked[1:] != ranked[:-1], True]
    hits = hits[closes]
    precision = hits / (np.flatnonzero(closes) + 1)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    recall_gain = np.diff(hits, prepend=0) / num_ground_truth
    return float(np.sum(envelope * recall_gain))


def prediction_headings(trajectory: np.ndarray) -> np.ndarray:
    """Heading of the predicted box at every step of ``trajectory [..., T, 2]``, as the official
    ``PredictionToPolygon`` (1.6.7) takes it from the prediction's own positions: the first step
    along the segment to the second point, the last along the segment from the one before, an
    interior step the circular mean ``atan2(sin a + sin b, cos a + cos b)`` of the angles of its
    incoming and outgoing segments. A zero-length segment has angle 0 (``atan2(0, 0)``), so a
    standing prediction's box points along world x, not along the object. Returns ``[..., T]``.
    """
    step = np.diff(np.asarray(trajectory, np.float64), axis=-2)
    angle = np.arctan2(step[..., 1], step[..., 0])  # [..., T-1]
    incoming, outgoing = angle[..., :-1], angle[..., 1:]
    interior = np.arctan2(np.sin(incoming) + np.sin(outgoing), np.cos(incoming) + np.cos(outgoing))
    return np.concatenate([angle[..., :1], interior, angle[..., -1:]], axis=-1)


def top_trajectory_index(score: np.ndarray, max_predictions: int) -> np.ndarray:
    """Index of the trajectory the op's overlap rate evaluates, ``score [..., K] -> [...]``.

    The op normalises the scores of all K trajectories by their float32 sum (equal shares when the
    sum is 0) and takes the first maximum among the first ``max_predictions``. With a negative sum
    (log-probability scores, say) that is the *lowest*-scoring trajectory; reproduced on purpose.
    """
    score = np.asarray(score, np.float32)
    total = np.zeros(score.shape[:-1], np.float32)
    for k in range(score.shape[-1]):  # in order, in float32, as the op sums
        total = total + score[..., k]
    with np.errstate(divide="ignore", invalid="ignore"):
        normalised = np.where(total[..., None] == 0, np.float32(1.0 / score.shape[-1]), score / total[..., None])
    return np.argmax(normalised[..., :max_predictions], axis=-1)


def _require(name: str, array: np.ndarray, ndim: int) -> np.ndarray:
    if array.ndim != ndim:
        raise SchemaError(f"expected {ndim} dimensions, got shape {array.shape}", field=name)
    return array


@dataclass
class _Sums:
    """Running sums and counts, ``[types, steps]``."""

    total: np.ndarray
    count: np.ndarray

    @classmethod
    def zeros(cls, shape: tuple[int, int]) -> "_Sums":
        return cls(np.zeros(shape), np.zeros(shape, np.int64))

    def add(self, type_slot: np.ndarray, step: int, values: np.ndarray, included: np.ndarray) -> None:
        np.add.at(self.total[:, step], type_slot[included], values[included])
        np.add.at(self.count[:, step], type_slot[included], 1)

    def mean(self) -> np.ndarray:
        return np.divide(self.total, self.count, out=np.zeros_like(self.total), where=self.count > 0)


class MotionMetricsAccumulator:
    """Accumulates the WOMD motion metrics over batches; :meth:`result` gives the official outputs.

    Memory: the running sums plus, for mAP, one (bucket, score, kind) sample per trajectory and
    measurement step — 7 bytes, so 6 modes x 3 steps of the 44k-scenario WOMD validation split's
    ~8 agents each take about 45 MB; nothing of a batch's arrays is kept. :meth:`merge` combines
    accumulators filled in parallel.
    """

    def __init__(self, config: MotionMetricsConfig | None = None) -> None:
        self.config = config if config is not None else MotionMetricsConfig()
        shape = (len(REPORTED_OBJECT_TYPES), len(self.config.step_configurations))
        self._num_predictions = np.zeros(shape[0], np.int64)
        self._ade = _Sums.zeros(shape)
        self._fde = _Sums.zeros(shape)
        self._miss = _Sums.zeros(shape)
        self._overlap = _Sums.zeros(shape)
        self._num_ground_truth = np.zeros(shape + (NUM_TRAJECTORY_TYPES,), np.int64)
        self._samples: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def update(
        self,
        prediction_trajectory: np.ndarray,
        prediction_score: np.ndarray,
        ground_truth_trajectory: np.ndarray,
        ground_truth_is_valid: np.ndarray,
        prediction_ground_truth_indices: np.ndarray,
        prediction_ground_truth_indices_mask: np.ndarray,
        object_type: np.ndarray,
    ) -> None:
        """Add one batch, with the official op's arrays and shapes:

        ``prediction_trajectory [B, M, K, N, T, 2]``, ``prediction_score [B, M, K]``,
        ``ground_truth_trajectory [B, A, S, 7]`` (x, y, length, width, heading, vx, vy),
        ``ground_truth_is_valid [B, A, S]``, ``prediction_ground_truth_indices [B, M, N]`` (into A),
        ``prediction_ground_truth_indices_mask [B, M, N]``, ``object_type [B, A]`` (WOMD codes).
        """
        cfg = self.config
        pred = _require("prediction_trajectory", np.asarray(prediction_trajectory, np.float64), 6)
        score = _require("prediction_score", np.asarray(prediction_score, np.float64), 3)
        gt = _require("ground_truth_trajectory", np.asarray(ground_truth_trajectory), 4)
        gt_valid = _require("ground_truth_is_valid", np.asarray(ground_truth_is_valid, bool), 3)
        indices = _require("prediction_ground_truth_indices", np.asarray(prediction_ground_truth_indices), 3)
        index_mask = _require(
            "prediction_ground_truth_indices_mask", np.asarray(prediction_ground_truth_indices_mask, bool), 3
        )
        types = _require("object_type", np.asarray(object_type), 2)
        self._check_shapes(pred, score, gt, gt_valid, indices, index_mask, types)

        num_b, num_m, _, num_n, _, _ = pred.shape
        k = min(pred.shape[2], cfg.max_predictions)
        steps = cfg.num_prediction_steps
        # The overlap rate's trajectory: chosen on all K scores (the op normalises them first).
        top = top_trajectory_index(score, cfg.max_predictions)  # [B, M]
        pred = pred[:, :, :, :, :steps]
        top_pred = np.take_along_axis(pred, top[:, :, None, None, None, None], axis=2)[:, :, 0]  # [B, M, N, T, 2]
        pred = pred[:, :, :k].reshape(num_b * num_m, k, num_n, steps, 2)
        score = score[:, :, :k].reshape(num_b * num_m, k)
        batch_of = np.repeat(np.arange(num_b), num_m)
        object_mask = index_mask.reshape(num_b * num_m, num_n)
        if not object_mask.any():
            return
        # The op only makes tracks of objects valid at some step, and maps an index to an object
        # without one onto the first such track of the scene (a default-constructed map entry).
        has_track = gt_valid.any(axis=2)  # [B, A]
        indices = np.where(index_mask, indices, 0).astype(np.int64)  # masked-off slots may hold anything
        fallback = np.argmax(has_track, axis=1)[:, None, None]
        indices = np.where(np.take_along_axis(has_track, indices.reshape(num_b, -1), axis=1).reshape(indices.shape),
                           indices, fallback)
        indices = indices.reshape(num_b * num_m, num_n)

        # Joint predictions of a reported type only; the joint type is the rarest type present.
        rank = np.where(object_mask, _TYPE_RANK[np.clip(types[batch_of[:, None], indices], 0, 4)], 0)
        joint_rank = rank.max(axis=1)
        reported = joint_rank > 0
        type_slot = np.maximum(joint_rank.astype(np.int64) - 1, 0)
        self._num_predictions += np.bincount(type_slot[reported], minlength=len(REPORTED_OBJECT_TYPES))

        track = gt[batch_of[:, None], indices].astype(np.float64)  # [P, N, S, 7]
        track_valid = gt_valid[batch_of[:, None], indices] & object_mask[..., None]  # [P, N, S]
        track_steps = cfg.prediction_track_steps
        truth = track[:, :, track_steps]  # [P, N, T, 7]
        truth_valid = track_valid[:, :, track_steps]  # [P, N, T]

        delta = pred - truth[:, None, ..., GT_X:GT_Y + 1]  # [P, K, N, T, 2]
        dist = np.hypot(delta[..., 0], delta[..., 1])
        current = track[:, :, cfg.track_history_samples]
        # The current state as stored, valid or not (tf.Example scenes hold -1 there), as in the op.
        scale = speed_scale(np.hypot(current[..., GT_VX], current[..., GT_VY]), cfg)  # [P, N]

        # mAP bucket: the highest-ranked type among the classifiable objects, right U-turns folded.
        object_type_code, classifiable = classify_tracks(
            track[..., GT_X:GT_Y + 1], track[..., GT_HEADING], track[..., GT_VX:GT_VY + 1], track_valid,
            cfg.track_history_samples, fold_right_u_turns=False,
        )  # [P, N]
        priority = np.where(classifiable, TYPE_PRIORITY[object_type_code], -1)
        best = np.argmax(priority, axis=1)
        trajectory_type = object_type_code[np.arange(num_b * num_m), best]
        trajectory_type = np.where(trajectory_type == RIGHT_U_TURN, RIGHT_TURN, trajectory_type)
        has_type = classifiable.any(axis=1)

        overlap_step = self._first_overlap_step(
            top_pred, gt, gt_valid, indices.reshape(num_b, num_m, num_n), index_mask,
        ).reshape(-1)

        all_objects = object_mask.sum(axis=1)
        for s, step_cfg in enumerate(cfg.step_configurations):
            ms = step_cfg.measurement_step
            upto = truth_valid[..., : ms + 1]  # [P, N, ms+1]
            counts = upto.sum(axis=-1)
            with np.errstate(invalid="ignore", divide="ignore"):
                object_ade = np.where(upto[:, None], dist[..., : ms + 1], 0.0).sum(axis=-1) / counts[:, None]
            has_points = (counts > 0) & object_mask
            # A joint ADE needs every object to have a valid step (else the op drops the prediction).
            every_object = has_points.sum(axis=-1) == all_objects
            joint_ade = np.where(has_points[:, None], object_ade, 0.0).sum(axis=-1) / np.maximum(all_objects, 1)[:, None]
            self._ade.add(type_slot, s, joint_ade.min(axis=1), every_object & reported)

            measured = np.all(truth_valid[..., ms] | ~object_mask, axis=1) & reported
            joint_fde = np.where(object_mask[:, None], dist[..., ms], 0.0).sum(axis=-1) / np.maximum(all_objects, 1)[:, None]
            self._fde.add(type_slot, s, joint_fde.min(axis=1), measured)

            heading = truth[..., ms, GT_HEADING][:, None]  # [P, 1, N]
            object_miss = misses(delta[..., ms, :], heading, scale[:, None], step_cfg)
            trajectory_miss = np.any(object_miss & object_mask[:, None], axis=-1)  # [P, K]
            self._miss.add(type_slot, s, trajectory_miss.all(axis=1).astype(np.float64), measured)

            self._overlap.add(type_slot, s, (overlap_step <= ms).astype(np.float64), reported)
            sampled = measured & has_type
            self._add_samples(
                type_slot[sampled], s, trajectory_type[sampled], score[sampled], ~trajectory_miss[sampled]
            )

    def _check_shapes(self, pred, score, gt, gt_valid, indices, index_mask, types) -> None:
        num_b, num_m, num_k, num_n, num_t, last = pred.shape
        if last != 2:
            raise SchemaError(f"last axis must hold x, y, got {last}", field="prediction_trajectory")
        if num_t < self.config.num_prediction_steps:
            raise SchemaError(
                f"{num_t} steps, the config needs {self.config.num_prediction_steps}", field="prediction_trajectory"
            )
        if score.shape != (num_b, num_m, num_k):
            raise SchemaError(f"shape {score.shape}, expected {(num_b, num_m, num_k)}", field="prediction_score")
        if gt.shape[0] != num_b or gt.shape[3] != 7:
            raise SchemaError(f"shape {gt.shape}, expected ({num_b}, A, S, 7)", field="ground_truth_trajectory")
        needed = self.config.track_history_samples + self.config.track_future_samples + 1
        if gt.shape[2] < needed:
            raise SchemaError(f"{gt.shape[2]} steps, the config needs {needed}", field="ground_truth_trajectory")
        if gt_valid.shape != gt.shape[:3]:
            raise SchemaError(f"shape {gt_valid.shape}, expected {gt.shape[:3]}", field="ground_truth_is_valid")
        for name, array in (
            ("prediction_ground_truth_indices", indices), ("prediction_ground_truth_indices_mask", index_mask)
        ):
            if array.shape != (num_b, num_m, num_n):
                raise SchemaError(f"shape {array.shape}, expected {(num_b, num_m, num_n)}", field=name)
        if types.shape != gt.shape[:2]:
            raise SchemaError(f"shape {types.shape}, expected {gt.shape[:2]}", field="object_type")
        used = indices[index_mask]
        if used.size and (used.min() < 0 or used.max() >= gt.shape[1]):
            raise SchemaError(f"indices must be in 0..{gt.shape[1] - 1}", field="prediction_ground_truth_indices")

    def _first_overlap_step(self, top, gt, gt_valid, indices, index_mask) -> np.ndarray:
        """Per joint prediction, the first prediction step at which its top trajectory overlaps
        another object (``num_prediction_steps`` when it never does), ``[B, M]``.

        ``top [B, M, N, T, 2]`` (the trajectory :func:`top_trajectory_index` picks),
        ``indices [B, M, N]`` (into A, already remapped as the op does), ``index_mask [B, M, N]``.
        Every prediction step is tested, whether or not the object's own ground truth is valid
        there; the predicted box takes the object's ground-truth length and width *at that step*
        as stored (so -1 values at an invalid step give a 1 m x 1 m box, zeros give no box).
        """
        cfg = self.config
        num_b, num_m, num_n, steps, _ = top.shape
        first = np.full((num_b, num_m), steps, np.int64)
        if steps < 2:  # the op has no heading, hence no box, for a one-point trajectory
            return first
        heading = prediction_headings(top)  # [B, M, N, T]
        track_steps = cfg.prediction_track_steps
        others = gt[:, :, track_steps]  # [B, A, T, 7], the input's dtype
        # Only objects already visible at the current step count as obstacles.
        others_valid = gt_valid[:, :, track_steps] & gt_valid[:, :, cfg.track_history_samples, None]
        b_grid = np.arange(num_b)[:, None, None]
        own = others[b_grid, indices]  # [B, M, N, T, 7]: the predicted objects' stored states
        length, width = own[..., GT_LENGTH].astype(np.float64), own[..., GT_WIDTH].astype(np.float64)
        reach = 0.5 * np.hypot(length, width)  # [B, M, N, T]
        other_reach = 0.5 * np.hypot(others[..., GT_LENGTH], others[..., GT_WIDTH])  # [B, A, T]
        ox, oy = others[:, None, :, :, GT_X], others[:, None, :, :, GT_Y]  # [B, 1, A, T]
        b_index, m_index = np.meshgrid(np.arange(num_b), np.arange(num_m), indexing="ij")
        for n in range(num_n):
            # Candidates (b, m, a, t): the obstacle valid, not the object itself, bounding circles
            # within reach (1 cm of slack for float32 inputs); the exact box test runs on those only.
            cx, cy = top[:, :, None, n, :, 0], top[:, :, None, n, :, 1]  # [B, M, 1, T]
            limit = reach[:, :, None, n] + other_reach[:, None] + 0.01
            candidate = (ox - cx) ** 2 + (oy - cy) ** 2 <= limit * limit
            candidate &= others_valid[:, None] & index_mask[:, :, n, None, None]
            candidate[b_index, m_index, indices[:, :, n]] = False
            b, m, a, t = np.nonzero(candidate)
            if b.size == 0:
                continue
            theirs = others[b, a, t].astype(np.float64)
            hit = boxes_overlap(
                top[b, m, n, t], heading[b, m, n, t], length[b, m, n, t], width[b, m, n, t],
                theirs[:, GT_X:GT_Y + 1], theirs[:, GT_HEADING], theirs[:, GT_LENGTH], theirs[:, GT_WIDTH],
            )
            np.minimum.at(first, (b[hit], m[hit]), t[hit])
        return first

    def _add_samples(self, type_slot, step, trajectory_type, score, hit) -> None:
        """Store every trajectory of the measured joint predictions as an mAP sample: its
        bucket, its score (float32, as the official op ranks them) and its kind."""
        if type_slot.size == 0:
            return
        np.add.at(self._num_ground_truth[:, step], (type_slot, trajectory_type), 1)
        order = np.argsort(-score, axis=1, kind="stable")
        ranked_hit = np.take_along_axis(hit, order, axis=1)
        first_hit = ranked_hit & (np.cumsum(ranked_hit, axis=1) == 1)
        kind = np.where(first_hit, _TRUE_POSITIVE, np.where(ranked_hit, _LATER_HIT, _FALSE_POSITIVE))
        bucket = (type_slot * len(self.config.step_configurations) + step) * NUM_TRAJECTORY_TYPES + trajectory_type
        self._samples.append((
            np.repeat(bucket.astype(np.uint16), score.shape[1]),
            np.take_along_axis(score, order, axis=1).astype(np.float32).ravel(),
            kind.astype(np.uint8).ravel(),
        ))

    def merge(self, other: "MotionMetricsAccumulator") -> None:
        """Add what ``other`` (same config) accumulated, e.g. in another process."""
        if other.config != self.config:
            raise ConfigError("cannot merge accumulators with different configs")
        self._num_predictions += other._num_predictions
        for mine, theirs in ((self._ade, other._ade), (self._fde, other._fde), (self._miss, other._miss),
                             (self._overlap, other._overlap)):
            mine.total += theirs.total
            mine.count += theirs.count
        self._num_ground_truth += other._num_ground_truth
        self._samples.extend(other._samples)

    def result(self) -> dict[str, list[float] | list[str]]:
        """The metrics so far: each metric a list over :meth:`MotionMetricsConfig.breakdown_names`."""
        cfg = self.config
        num_types, num_steps = len(REPORTED_OBJECT_TYPES), len(cfg.step_configurations)
        ap = np.zeros((num_types, num_steps, NUM_TRAJECTORY_TYPES))
        soft_ap = np.zeros_like(ap)
        if self._samples:
            bucket, score, kind = (np.concatenate(column) for column in zip(*self._samples))
            order = np.argsort(bucket, kind="stable")
            bucket, score, kind = bucket[order], score[order], kind[order]
            bounds = np.flatnonzero(np.diff(bucket)) + 1
            for start, stop in zip(np.r_[0, bounds], np.r_[bounds, bucket.size]):
                t, s, j = np.unravel_index(int(bucket[start]), ap.shape)
                n_gt = int(self._num_ground_truth[t, s, j])
                scores, kinds = score[start:stop], kind[start:stop]
                ap[t, s, j] = average_precision(scores, kinds == _TRUE_POSITIVE, n_gt)
                kept = kinds != _LATER_HIT
                soft_ap[t, s, j] = average_precision(scores[kept], kinds[kept] == _TRUE_POSITIVE, n_gt)
        non_empty = self._num_ground_truth > 0
        n_buckets = non_empty.sum(axis=-1)

        def bucket_mean(values: np.ndarray) -> np.ndarray:
            return np.divide(values.sum(axis=-1), n_buckets, out=np.zeros((num_types, num_steps)), where=n_buckets > 0)

        metrics = {
            "min_ade": self._ade.mean(),
            "min_fde": self._fde.mean(),
            "miss_rate": self._miss.mean(),
            "overlap_rate": self._overlap.mean(),
            "mean_average_precision": bucket_mean(np.where(non_empty, ap, 0.0)),
            "soft_mean_average_precision": bucket_mean(np.where(non_empty, soft_ap, 0.0)),
        }
        absent = self._num_predictions == 0
        out: dict[str, list[float] | list[str]] = {}
        for name in METRIC_NAMES:
            values = metrics[name].copy()
            values[absent] = -1.0
            out[name] = [float(v) for v in values.ravel()]
        out["breakdown_names"] = cfg.breakdown_names()
        return out


def womd_motion_metrics(
    prediction_trajectory: np.ndarray,
    prediction_score: np.ndarray,
    ground_truth_trajectory: np.ndarray,
    ground_truth_is_valid: np.ndarray,
    prediction_ground_truth_indices: np.ndarray,
    prediction_ground_truth_indices_mask: np.ndarray,
    object_type: np.ndarray,
    config: MotionMetricsConfig | None = None,
) -> dict[str, list[float] | list[str]]:
    """The official WOMD motion-metrics op on one set of arrays (see :class:`MotionMetricsAccumulator`).

    Returns ``min_ade``, ``min_fde``, ``miss_rate``, ``overlap_rate``, ``mean_average_precision``,
    ``soft_mean_average_precision`` (lists over ``breakdown_names``) and ``breakdown_names``.
    """
    accumulator = MotionMetricsAccumulator(config)
    accumulator.update(
        prediction_trajectory, prediction_score, ground_truth_trajectory, ground_truth_is_valid,
        prediction_ground_truth_indices, prediction_ground_truth_indices_mask, object_type,
    )
    return accumulator.result()



def scene_ground_truth(scene) -> dict[str, np.ndarray]:
    """The op's ground-truth arrays for one :class:`~motionscale.data.scene.Scene`, batch axis of 1:
    ``ground_truth_trajectory [1, A, S, 7]`` (x, y, length, width, heading, vx, vy),
    ``ground_truth_is_valid [1, A, S]`` and ``object_type [1, A]``."""
    columns = [scene.tracks.field(name) for name in ("x", "y", "length", "width", "heading", "vx", "vy")]
    return {
        "ground_truth_trajectory": np.stack(columns, axis=-1)[None].astype(np.float32),
        "ground_truth_is_valid": scene.tracks.valid[None].copy(),
        "object_type": scene.tracks.object_type[None].astype(np.int64),
    }
