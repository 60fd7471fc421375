"""Predicted modes over a bird's-eye view: the report's qualitative figures (§5.1, §6) — map and
agents from :func:`~motionscale.viz.scene_plot.plot_scene`, each agent's aggregated modes in
blue-green with opacity by probability, and its ground truth in red."""

from __future__ import annotations

import dataclasses
import os

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D

from motionscale.data.scene import Scene
from motionscale.viz.figures import save_figure
from motionscale.viz.scene_plot import plot_scene

TRUTH_COLOR = "#e03131"
MODE_CMAP = "winter"


def plot_modes(scene: Scene, current_index: int, tracks: np.ndarray, trajectories: np.ndarray,
               probabilities: np.ndarray, truth_xy: np.ndarray, truth_valid: np.ndarray, *,
               radius: float | None = None, title: str | None = None):
    """Figure of ``scene`` at ``current_index`` with the modes of the agents ``tracks [N]``.

    ``trajectories [N, K, T, 2]`` (world frame), ``probabilities [N, K]`` (NaN: a padding mode,
    not drawn), ``truth_xy [N, T, 2]``, ``truth_valid [N, T]``. Each agent's mode k is drawn with
    alpha ``0.15 + 0.85 p / max p`` of that agent and a colour from its rank, so every agent's
    most likely mode stands out; ground truth is drawn in red with dots at the action steps.
    """
    scene = dataclasses.replace(scene, current_index=int(current_index))
    fig = plot_scene(scene, radius=radius, title=title)
    ax = fig.axes[0]
    probabilities = np.asarray(probabilities, np.float64)
    num_k = probabilities.shape[1] if probabilities.ndim == 2 else 0
    colors = plt.get_cmap(MODE_CMAP)(np.linspace(0.0, 1.0, max(num_k, 2)))
    start = scene.tracks.xy[np.asarray(tracks), current_index]  # [N, 2]
    for n in range(len(tracks)):
        p = probabilities[n]
        top = np.nanmax(p) if np.isfinite(p).any() and np.nanmax(p) > 0 else 1.0
        rank = np.argsort(np.argsort(-np.nan_to_num(p, nan=-1.0), kind="stable"), kind="stable")
        for k in np.argsort(np.nan_to_num(p, nan=-1.0), kind="stable"):  # least likely first: likely ones on top
            if not np.isfinite(p[k]):
                continue
            path = np.concatenate([start[n:n + 1], trajectories[n, k]])
            ax.plot(path[:, 0], path[:, 1], color=colors[rank[k]], lw=1.6, alpha=0.15 + 0.85 * p[k] / top, zorder=10)
    for n in range(len(tracks)):
        ok = truth_valid[n]
        if ok.any():
            path = np.concatenate([start[n:n + 1], truth_xy[n][ok]])
            ax.plot(path[:, 0], path[:, 1], color=TRUTH_COLOR, lw=1.4, zorder=11)
            ax.scatter(truth_xy[n][ok, 0], truth_xy[n][ok, 1], color=TRUTH_COLOR, s=6, zorder=11)
    legend = ax.get_legend()
    handles = list(legend.legend_handles) if legend is not None else []
    handles += [Line2D([], [], color=colors[0], lw=1.6, label=f"predicted modes ({num_k} per agent, alpha ~ p)"),
                Line2D([], [], color=TRUTH_COLOR, lw=1.4, marker="o", markersize=3, label="ground truth (2 Hz)")]
    ax.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.9)
    return fig


def save_modes_plot(path: str | os.PathLike, *args, **kwargs) -> None:
    """Render :func:`plot_modes` (same arguments) to an image file atomically (format from the suffix)."""
    save_figure(plot_modes(*args, **kwargs), path)
