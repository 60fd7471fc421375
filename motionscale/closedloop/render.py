"""Pictures of one closed-loop scenario: an animated GIF and a PNG strip of key frames.

Each frame is :func:`motionscale.viz.scene_plot.plot_scene` of the simulated scene at that step
(map, agent boxes, executed history) with the route as a wide green band, the R sampled ego
rollouts of the latest replan as a faint fan and the chosen plan y* in bold.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from motionscale.closedloop.simulator import World
from motionscale.errors import ConfigError


def _view(world: World, radius: float):
    """The simulated scene with only the map features and agents near the ego's executed path
    (drawing a whole SUMO network and its traffic per frame costs seconds)."""
    from motionscale.synth.roadmap import select_features

    features = world.scene.map_features
    path = world.state[world.ego, world.start:world.step + 1, :2]
    lo, hi = path.min(axis=0) - 1.5 * radius, path.max(axis=0) + 1.5 * radius
    inside = np.all((features.points[:, :2] >= lo) & (features.points[:, :2] <= hi), axis=1)
    keep = np.bincount(features.feature_index()[inside], minlength=features.num_features) > 0
    tracks = world.scene.tracks
    near = (tracks.valid & np.all((tracks.xy >= lo) & (tracks.xy <= hi), axis=-1)).any(axis=1)
    near[world.ego] = True
    rows = np.flatnonzero(near)
    renumber = np.cumsum(near) - 1
    predict = world.scene.tracks_to_predict[near[world.scene.tracks_to_predict]]
    return dataclasses.replace(world.scene, map_features=select_features(features, keep), tracks=tracks.select(rows),
                               sdc_index=int(renumber[world.ego]), tracks_to_predict=renumber[predict],
                               predict_difficulty=None)


def _frame(ax, world: World, view, step: int, radius: float, title: str) -> None:
    from motionscale.viz.scene_plot import SDC_COLOR, plot_scene

    plot_scene(dataclasses.replace(view, current_index=step), radius=radius, ax=ax, title=title)
    ax.plot(world.route[:, 0], world.route[:, 1], color="#2f9e44", lw=5, alpha=0.35, zorder=7, solid_capstyle="round")
    plan = next((p for p in reversed(world.plans) if p.step <= step), None)
    if plan is not None:
        origin = world.state[world.ego, plan.step, :2]
        for r, rollout in enumerate(plan.rollouts):
            path = np.concatenate([origin[None], rollout])
            if r != plan.chosen:
                ax.plot(path[:, 0], path[:, 1], color=SDC_COLOR, lw=0.6, alpha=0.12, zorder=7)
        best = np.concatenate([origin[None], plan.rollouts[plan.chosen]])
        ax.plot(best[:, 0], best[:, 1], color=SDC_COLOR, lw=2.6, alpha=1.0, zorder=9)
    centre = world.state[world.ego, step, :2]
    ax.set_xlim(centre[0] - radius, centre[0] + radius)
    ax.set_ylim(centre[1] - radius, centre[1] + radius)


def frame_steps(world: World, every: int) -> list[int]:
    """The simulated steps drawn: every ``every`` from the start to the last executed step."""
    return list(range(world.start, world.step + 1, max(every, 1)))


def save_animation(world: World, path: str | os.PathLike, *, every: int = 5, radius: float = 40.0,
                   fps: float = 4.0) -> Path:
    """Write the GIF of the scenario (one frame per ``every`` steps: 5, the plan rate) atomically;
    returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ConfigError(f"the animation is a GIF: name it *.gif, got {path.name}")
    steps = frame_steps(world, every)
    view = _view(world, radius)
    fig, ax = plt.subplots(figsize=(6, 6), dpi=80)

    def draw(i: int):
        ax.clear()
        step = steps[i]
        _frame(ax, world, view, step, radius, f"{world.log.scenario_id}  t = {(step - world.start) / 10:.1f} s")
        return []

    animation = FuncAnimation(fig, draw, frames=len(steps), blit=False)
    partial = path.with_name(f".{path.name}.partial.gif")
    try:
        animation.save(str(partial), writer=PillowWriter(fps=fps))
        os.replace(partial, path)
    finally:
        plt.close(fig)
        partial.unlink(missing_ok=True)
    return path


def save_strip(world: World, path: str | os.PathLike, *, frames: int = 4, radius: float = 40.0) -> Path:
    """Write a PNG strip of ``frames`` key frames evenly spread over the scenario; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from motionscale.viz.figures import save_figure

    span = world.step - world.start
    steps = sorted({world.start + int(round(span * i / max(frames - 1, 1))) for i in range(frames)})
    view = _view(world, radius)
    fig, axes = plt.subplots(1, len(steps), figsize=(5 * len(steps), 5), dpi=80, squeeze=False)
    for ax, step in zip(axes[0], steps):
        _frame(ax, world, view, step, radius, f"t = {(step - world.start) / 10:.1f} s")
        legend = ax.get_legend()
        if legend is not None:
            legend.remove()
    fig.suptitle(f"closed loop · {world.log.scenario_id}")
    return save_figure(fig, path)
