"""Scene + current step -> one fixed-size training example (the report's scene context S and
target actions A), or a typed :class:`Skipped` saying why not.

The example frame is centred on the AV's position (x, y, z) at the current step and rotated so
the AV heads along +x (the report's global AV-centred frame). Context modalities come from the
registered featurisers (:mod:`motionscale.examples.modalities`); the modeled agents' targets are
Verlet delta tokens (:mod:`motionscale.tokens`).

Modeled agents (M): the AV (unless ``include_av`` is off), then the scene's ``tracks_to_predict``
(in their order), then its ``objects_of_interest``, then the remaining agents nearest the AV —
each only if valid at the current step, each once. Context agents (S_a): the modeled agents
first (row ``i`` of the agent modality is modeled slot ``i``), then every other agent with a
valid history step, by distance from the AV at its last valid history step.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from motionscale.data.scene import Scene, State
from motionscale.examples.config import ExampleConfig
from motionscale.examples.modalities import MODALITIES, FrameContext, Modality
from motionscale.tokens.tokenizer import VerletTokenizer, motion_targets, step_rate_problem


class SkipReason(str, enum.Enum):
    """Why a (scene, current step) gave no example."""

    NO_VALID_AV = "no_valid_av"
    """The scene has no AV track, or the AV is not valid at the current step."""
    TOO_FEW_STEPS = "too_few_steps"
    """The scene is shorter than the preset's history + future (no window fits)."""
    STEP_RATE = "step_rate"
    """The scene's step rate is not the config's ``scene_steps_per_second``."""
    NON_FINITE_STATE = "non_finite_state"
    """A valid track state in the window, or a map point, is NaN or infinite."""
    NO_MODELED_AGENTS = "no_modeled_agents"
    """No agent to model (e.g. the AV excluded and nobody else valid at the current step)."""


@dataclass(frozen=True)
class Skipped:
    """A (scene, current step) that gave no example, with the reason and a detail line."""

    scenario_id: str
    current_index: int
    reason: SkipReason
    detail: str


@dataclass(frozen=True, eq=False)
class ModeledAgents:
    """Targets of the M modeled agents; padding slots have ``valid`` False and all-invalid targets.

    ``track_index [M]`` (scene track, -1 for padding), ``valid [M]``, ``is_av [M]``,
    ``object_type [M]`` (WOMD codes), ``current_xy [M, 2]`` / ``current_heading [M]`` (example
    frame, the decoding origin), ``initial_index [M, 2]`` (the tokenizer's previous-delta grid
    index), ``reference_delta [M, 2]`` (its value in metres, agent frame: the displacement the
    "same delta" token repeats), ``tokens [M, T]``, ``token_valid [M, T]`` (the loss mask), ``target_xy [M, T, 2]``
    (ground truth at the action rate, example frame; zero where invalid),
    ``future_distance [M]`` (metres travelled along the valid action-rate targets, starting at
    the current position).
    """

    track_index: np.ndarray
    valid: np.ndarray
    is_av: np.ndarray
    object_type: np.ndarray
    current_xy: np.ndarray
    current_heading: np.ndarray
    initial_index: np.ndarray
    reference_delta: np.ndarray
    tokens: np.ndarray
    token_valid: np.ndarray
    target_xy: np.ndarray
    future_distance: np.ndarray


@dataclass(frozen=True, eq=False)
class Example:
    """One training example.

    ``inputs`` maps modality name to :class:`Modality`; ``modeled`` holds the targets;
    ``frame_pose`` ``[4]`` is the AV's world pose (x, y, z, heading) that defines the frame;
    ``context_tracks [S_a]`` the scene track of each agent-modality row (-1 for padding);
    ``scenario_id`` / ``current_index`` (scene step) trace it back to its source.
    """

    scenario_id: str
    current_index: int
    frame_pose: np.ndarray
    context_tracks: np.ndarray
    inputs: dict[str, Modality]
    modeled: ModeledAgents

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array under a flat name: ``<modality>/features``, ``<modality>/valid``,
        ``modeled/<field>``, ``frame_pose``, ``context_tracks``, ``current_index``."""
        out: dict[str, np.ndarray] = {"frame_pose": self.frame_pose, "context_tracks": self.context_tracks,
                                      "current_index": np.asarray(self.current_index)}
        for name, modality in self.inputs.items():
            out[f"{name}/features"] = modality.features
            out[f"{name}/valid"] = modality.valid
        for f in dataclasses.fields(ModeledAgents):
            out[f"modeled/{f.name}"] = getattr(self.modeled, f.name)
        return out

    @property
    def total_future_distance(self) -> float:
        """Metres travelled by all modeled agents in the future window."""
        return float(self.modeled.future_distance.sum())


@dataclass(frozen=True, eq=False)
class SceneExample:
    """An example and the scene it was built from (what prediction and evaluation consume: the
    example's arrays for the model, the scene for baselines, ground truth and pictures)."""

    scene: Scene
    example: Example


def stack_arrays(items: Sequence[SceneExample]) -> dict[str, np.ndarray]:
    """The examples' arrays (:meth:`Example.arrays`) stacked on a new batch axis."""
    arrays = [item.example.arrays() for item in items]
    return {key: np.stack([a[key] for a in arrays]) for key in arrays[0]}


def window_currents(scene: Scene, config: ExampleConfig) -> list[int]:
    """The current steps of the examples of ``scene`` (empty if none fits)."""
    first, last = config.history_steps - 1, scene.num_steps - 1 - config.future_span
    if config.window_stride_s is None:
        c = scene.current_index
        return [c] if first <= c <= last else []
    stride = max(int(round(config.window_stride_s * config.scene_steps_per_second)), 1)
    return list(range(first, last + 1, stride))


def _non_finite(scene: Scene, start: int, stop: int) -> str | None:
    tracks = scene.tracks
    window = tracks.state[:, start:stop]
    # A sum is non-finite iff some entry is (or it overflows, which no valid state does); the
    # scalar sum is the fast path, the per-row one finds the culprit or clears invalid steps.
    bad = False if np.isfinite(window.sum()) else tracks.valid[:, start:stop] & ~np.isfinite(window.sum(axis=-1))
    if np.any(bad):
        track, step = np.argwhere(bad)[0]
        return f"track {int(tracks.ids[track])} has a non-finite state at step {start + int(step)}"
    points = scene.map_features.points
    if not np.isfinite(points.sum()):
        row = int(np.argwhere(~np.isfinite(points.sum(axis=1)))[0, 0])
        feature = int(np.searchsorted(scene.map_features.offsets, row, side="right") - 1)
        return f"map feature {int(scene.map_features.ids[feature])} has a non-finite point"
    return None


def _modeled_order(scene: Scene, c: int, config: ExampleConfig, distance: np.ndarray) -> np.ndarray:
    tracks = scene.tracks
    usable = tracks.valid[:, c].copy()
    if not config.include_av:
        usable[scene.sdc_index] = False
    id_to_index = {int(i): k for k, i in enumerate(tracks.ids)}
    interest = [id_to_index[int(i)] for i in scene.objects_of_interest if int(i) in id_to_index]
    nearest = np.argsort(distance, kind="stable")
    candidates = np.concatenate(
        [[scene.sdc_index], scene.tracks_to_predict, np.asarray(interest, np.int64), nearest]
    ).astype(np.int64)
    candidates = candidates[usable[candidates]]
    _, first = np.unique(candidates, return_index=True)
    return candidates[np.sort(first)][: config.num_modeled_agents]


def _frame_scene_xy(ctx: FrameContext, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    state = ctx.scene.tracks.state[rows]
    return ctx.points(state[..., State.XY]), ctx.headings(state[..., State.HEADING]), ctx.vectors(state[..., State.VELOCITY])


def _modeled_targets(ctx: FrameContext, modeled: np.ndarray, tokenizer: VerletTokenizer) -> ModeledAgents:
    config, scene, c = ctx.config, ctx.scene, ctx.current_index
    m, t = config.num_modeled_agents, config.future_steps
    k = modeled.size
    xy, heading, velocity = _frame_scene_xy(ctx, modeled)
    valid = scene.tracks.valid[modeled]
    targets = motion_targets(xy, heading, velocity, valid, c, t, config.action_stride,
                             1.0 / config.scene_steps_per_second)
    encoded = tokenizer.encode(targets.future_xy, targets.future_valid, targets.current_xy,
                               targets.current_heading, targets.previous_delta, targets.current_valid)
    target_xy = np.where(encoded.valid[..., None], targets.future_xy, 0.0)
    # Path length through the valid targets in order (a gap is bridged by a straight hop):
    # hold each invalid step at the last valid position, then sum the hops.
    path = np.concatenate([targets.current_xy[:, None], target_xy], axis=1)
    path_ok = np.concatenate([np.ones((k, 1), bool), encoded.valid], axis=1)
    held = np.maximum.accumulate(np.where(path_ok, np.arange(t + 1), 0), axis=1)
    path = np.take_along_axis(path, held[..., None], axis=1)
    distance = np.linalg.norm(np.diff(path, axis=1), axis=-1).sum(axis=1)

    def pad(array: np.ndarray, fill: float | int = 0) -> np.ndarray:
        out = np.full((m,) + array.shape[1:], fill, dtype=array.dtype)
        out[:k] = array
        return out

    return ModeledAgents(
        track_index=pad(modeled.astype(np.int64), -1),
        valid=pad(np.ones(k, bool), False),
        is_av=pad(modeled == scene.sdc_index, False),
        object_type=pad(scene.tracks.object_type[modeled]),
        current_xy=pad(targets.current_xy.astype(np.float32)),
        current_heading=pad(targets.current_heading.astype(np.float32)),
        initial_index=pad(encoded.initial_index.astype(np.int16), config.tokens.zero_index),
        reference_delta=pad(config.tokens.bin_values()[encoded.initial_index].astype(np.float32)),
        tokens=pad(encoded.tokens.astype(np.int16), config.tokens.same_delta_token),
        token_valid=pad(encoded.valid, False),
        target_xy=pad(target_xy.astype(np.float32)),
        future_distance=pad(distance.astype(np.float32)),
    )


def build_example(
    scene: Scene,
    current_index: int,
    config: ExampleConfig,
    *,
    cache: dict | None = None,
    tokenizer: VerletTokenizer | None = None,
) -> Example | Skipped:
    """The example of ``scene`` at scene step ``current_index``, or why there is none.

    ``cache`` (one dict per scene) lets featurisers reuse per-scene work across windows;
    :func:`build_examples` passes one.
    """
    c = int(current_index)

    def skip(reason: SkipReason, detail: str) -> Skipped:
        return Skipped(scene.scenario_id, c, reason, detail)

    rate = step_rate_problem(scene.timestamps, config.scene_steps_per_second)
    if rate is not None:
        return skip(SkipReason.STEP_RATE, rate)
    start, stop = c - (config.history_steps - 1), c + config.future_span + 1
    if start < 0 or stop > scene.num_steps:
        return skip(SkipReason.TOO_FEW_STEPS,
                    f"needs steps {start}..{stop - 1} around current step {c}, the scene has 0..{scene.num_steps - 1}")
    tracks = scene.tracks
    av = scene.sdc_index
    if av < 0 or not tracks.valid[av, c]:
        return skip(SkipReason.NO_VALID_AV, "no AV track" if av < 0 else f"AV track {int(tracks.ids[av])} is invalid at step {c}")
    problem = _non_finite(scene, start, stop)
    if problem is not None:
        return skip(SkipReason.NON_FINITE_STATE, problem)

    av_state = tracks.state[av, c]
    history = np.arange(start, c + 1)
    ctx = FrameContext(scene=scene, config=config, current_index=c, history=history,
                       origin=av_state[State.XYZ].copy(), heading=float(av_state[State.HEADING]),
                       agent_rows=np.zeros(0, np.int64), cache={} if cache is None else cache)

    hist_valid = tracks.valid[:, history]
    seen = hist_valid.any(axis=1)
    last = (history.size - 1) - np.argmax(hist_valid[:, ::-1], axis=1)
    last_xy = tracks.state[np.arange(tracks.num_tracks), history[last], State.XY]
    distance = np.where(seen, np.linalg.norm(last_xy - av_state[State.XY], axis=1), np.inf)
    modeled = _modeled_order(scene, c, config, np.where(tracks.valid[:, c], distance, np.inf))
    if modeled.size == 0:
        return skip(SkipReason.NO_MODELED_AGENTS, "no agent other than the excluded AV is valid at the current step")
    others = np.argsort(distance, kind="stable")
    unmodeled = seen.copy()
    unmodeled[modeled] = False
    others = others[unmodeled[others]]
    ctx.agent_rows = np.concatenate([modeled, others])[: config.max_agents]

    inputs = {name: MODALITIES[name].featuriser(ctx) for name in config.modalities}
    tokenizer = tokenizer if tokenizer is not None else VerletTokenizer(config.tokens)
    return Example(
        scenario_id=scene.scenario_id,
        current_index=c,
        frame_pose=np.array([*av_state[State.XYZ], av_state[State.HEADING]]),
        context_tracks=np.concatenate([ctx.agent_rows, np.full(config.max_agents - ctx.agent_rows.size, -1)]),
        inputs=inputs,
        modeled=_modeled_targets(ctx, modeled, tokenizer),
    )


def build_examples(scene: Scene, config: ExampleConfig) -> Iterator[Example | Skipped]:
    """Every example of ``scene`` (one per window, see :func:`window_currents`), or a single
    :class:`Skipped` with ``TOO_FEW_STEPS`` when no window fits."""
    currents = window_currents(scene, config)
    if not currents:
        yield Skipped(scene.scenario_id, scene.current_index, SkipReason.TOO_FEW_STEPS,
                      f"{scene.num_steps} steps; the {config.name} preset needs {config.history_steps} history "
                      f"steps and {config.future_span} future steps")
        return
    cache: dict = {}
    tokenizer = VerletTokenizer(config.tokens)
    for c in currents:
        yield build_example(scene, c, config, cache=cache, tokenizer=tokenizer)
