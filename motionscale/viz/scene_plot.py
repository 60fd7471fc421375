"""Bird's-eye view of a scene: map, agent boxes at the current step, past and future tracks."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon

from motionscale.data.scene import LaneState, MapFeatureType, ObjectType, RoadLineType, Scene
from motionscale.errors import ConfigError, DataError
from motionscale.viz.figures import save_figure

TYPE_COLORS = {
    ObjectType.VEHICLE: "#1f6fb4",
    ObjectType.PEDESTRIAN: "#ae3ec9",
    ObjectType.CYCLIST: "#2b8a3e",
    ObjectType.OTHER: "#495057",
    ObjectType.UNSET: "#868e96",
}
SDC_COLOR = "#e8590c"
_LIGHT_COLORS = {
    LaneState.STOP: "#e03131", LaneState.ARROW_STOP: "#e03131", LaneState.FLASHING_STOP: "#e03131",
    LaneState.CAUTION: "#f59f00", LaneState.ARROW_CAUTION: "#f59f00", LaneState.FLASHING_CAUTION: "#f59f00",
    LaneState.GO: "#2f9e44", LaneState.ARROW_GO: "#2f9e44", LaneState.UNKNOWN: "#adb5bd",
}
_YELLOW_LINES = {RoadLineType.BROKEN_SINGLE_YELLOW, RoadLineType.BROKEN_DOUBLE_YELLOW,
                 RoadLineType.SOLID_SINGLE_YELLOW, RoadLineType.SOLID_DOUBLE_YELLOW,
                 RoadLineType.PASSING_DOUBLE_YELLOW}


def _box_corners(x, y, heading, length, width) -> np.ndarray:
    """Corners [N, 4, 2] of oriented boxes."""
    c, s = np.cos(heading), np.sin(heading)
    dx = np.stack([length, length, -length, -length], -1) / 2
    dy = np.stack([width, -width, -width, width], -1) / 2
    return np.stack([x[:, None] + c[:, None] * dx - s[:, None] * dy,
                     y[:, None] + s[:, None] * dx + c[:, None] * dy], -1)


def _drawable(scene: Scene) -> np.ndarray:
    """``[A, T]``: valid states whose position is finite (a NaN state is left out of the drawing,
    not allowed to break the axis limits)."""
    return scene.tracks.valid & np.isfinite(scene.tracks.xy).all(axis=-1)


def _view_window(scene: Scene, radius: float | None, drawable: np.ndarray) -> tuple[float, float, float]:
    """Centre and half-width of the view: on the AV, wide enough for the predicted agents."""
    tracks, t = scene.tracks, scene.current_index
    valid_now = drawable[:, t]
    if 0 <= scene.sdc_index and valid_now[scene.sdc_index]:
        cx, cy = tracks.xy[scene.sdc_index, t]
    elif valid_now.any():
        cx, cy = tracks.xy[valid_now, t].mean(0)
    else:
        cx, cy = tracks.xy[drawable].mean(0) if drawable.any() else (0.0, 0.0)
    if radius is None:
        focus = np.unique(np.concatenate([scene.tracks_to_predict, [max(scene.sdc_index, 0)]]))
        pts = tracks.xy[focus][drawable[focus]] if tracks.num_tracks else np.zeros((0, 2))
        extent = np.abs(pts - [cx, cy]).max() if pts.size else 0.0
        radius = float(np.clip(extent + 15.0, 40.0, 150.0))
    return float(cx), float(cy), radius


def _draw_map(ax, scene: Scene, t: int) -> list:
    mf = scene.map_features
    handles = []
    styles = {
        MapFeatureType.LANE: dict(colors="#ced4da", linewidths=0.8, zorder=1),
        MapFeatureType.ROAD_EDGE: dict(colors="#343a40", linewidths=1.6, zorder=2),
    }
    lines: dict[object, list[np.ndarray]] = {}
    polygons: dict[int, list[np.ndarray]] = {}
    for i in range(mf.num_features):
        kind = int(mf.types[i])
        pts = mf.polyline(i)[:, :2]
        if kind == MapFeatureType.ROAD_LINE:
            key = ("yellow" if int(mf.subtypes[i]) in _YELLOW_LINES else "white")
            lines.setdefault(key, []).append(pts)
        elif kind in (MapFeatureType.CROSSWALK, MapFeatureType.SPEED_BUMP, MapFeatureType.DRIVEWAY):
            if len(pts) >= 3:
                polygons.setdefault(kind, []).append(pts)
        elif kind == MapFeatureType.STOP_SIGN:
            polygons.setdefault(kind, []).append(pts[:1])
        else:
            lines.setdefault(kind, []).append(pts)
    for key, segs in lines.items():
        if key == "yellow":
            style = dict(colors="#fab005", linewidths=1.0, zorder=2)
        elif key == "white":
            style = dict(colors="#868e96", linewidths=0.8, linestyles="dashed", zorder=2)
        else:
            style = styles[key]
        ax.add_collection(LineCollection(segs, **style))
    fills = {MapFeatureType.CROSSWALK: ("#dee2e6", "crosswalk"), MapFeatureType.SPEED_BUMP: ("#ffd8a8", "speed bump"),
             MapFeatureType.DRIVEWAY: ("#f1f3f5", "driveway")}
    stop_signs = polygons.pop(MapFeatureType.STOP_SIGN, [])
    if stop_signs:
        xy = np.concatenate(stop_signs)
        ax.plot(xy[:, 0], xy[:, 1], marker="8", color="#c92a2a", markeredgecolor="white", markersize=8,
                zorder=4, linestyle="none")
        handles.append(Line2D([], [], marker="8", color="w", markerfacecolor="#c92a2a", markersize=8, label="stop sign"))
    for kind, polys in polygons.items():
        color, label = fills[kind]
        ax.add_collection(PatchCollection([Polygon(p, closed=True) for p in polys], facecolor=color,
                                          edgecolor="#adb5bd", linewidth=0.5, zorder=0.5,
                                          hatch="///" if kind == MapFeatureType.CROSSWALK else None))
        handles.append(Patch(facecolor=color, edgecolor="#adb5bd", label=label))
    if MapFeatureType.LANE in lines:
        handles.append(Line2D([], [], color="#ced4da", label="lane centre"))
    if MapFeatureType.ROAD_EDGE in lines:
        handles.append(Line2D([], [], color="#343a40", lw=1.6, label="road edge"))
    tl = scene.traffic_lights
    now = tl.step == t
    if now.any():
        colors = [_LIGHT_COLORS.get(LaneState(int(s)), "#adb5bd") for s in tl.state[now]]
        ax.scatter(tl.stop_point[now, 0], tl.stop_point[now, 1], c=colors, s=40, marker="o",
                   edgecolors="black", linewidths=0.8, zorder=5)
        handles.append(Line2D([], [], marker="o", color="w", markerfacecolor="#2f9e44", markeredgecolor="k",
                              label="signal (state now)"))
    return handles


def plot_scene(scene: Scene, *, radius: float | None = None, ax=None, title: str | None = None):
    """Draw ``scene`` at its current step; returns the matplotlib Figure.

    Agents are boxes coloured by type (the AV in orange, predicted agents outlined in black);
    history is a solid line, the future a dashed one; the view is centred on the AV and sized to
    the predicted agents unless ``radius`` (metres, > 0) is given. States with a non-finite
    position are not drawn (the title counts those at the current step). A scene without time
    steps is refused (:class:`DataError`).
    """
    if radius is not None and not (np.isfinite(radius) and radius > 0):
        raise ConfigError(f"the view radius must be a finite number of metres > 0, got {radius!r}")
    if scene.num_steps == 0:
        raise DataError("the scene has no time steps; there is nothing to draw", path=scene.scenario_id,
                        field="tracks.state")
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    else:
        fig = ax.figure
    t = scene.current_index
    tracks = scene.tracks
    drawable = _drawable(scene)
    cx, cy, r = _view_window(scene, radius, drawable)
    handles = _draw_map(ax, scene, t)

    types = tracks.object_type.astype(int)
    predicted = np.zeros(tracks.num_tracks, bool)
    predicted[scene.tracks_to_predict] = True
    for a in range(tracks.num_tracks):
        color = SDC_COLOR if a == scene.sdc_index else TYPE_COLORS.get(ObjectType(types[a]), "#868e96")
        past = drawable[a, : t + 1]
        future = drawable[a, t:]
        if past.any():
            xy = tracks.xy[a, : t + 1][past]
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.6, alpha=0.8, zorder=6, solid_capstyle="round")
        if future.any():
            xy = tracks.xy[a, t:][future]
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.2 if predicted[a] else 0.8, ls="--",
                    alpha=0.9 if predicted[a] else 0.45, zorder=6)
    now = drawable[:, t] & np.isfinite(tracks.state[:, t, [3, 4, 6]]).all(axis=-1)
    not_drawn = int((tracks.valid[:, t] & ~now).sum())
    idx = np.flatnonzero(now)
    if idx.size:
        st = tracks.state[idx, t]
        corners = _box_corners(st[:, 0], st[:, 1], st[:, 6], np.maximum(st[:, 3], 0.3), np.maximum(st[:, 4], 0.3))
        faces = [SDC_COLOR if a == scene.sdc_index else TYPE_COLORS.get(ObjectType(types[a]), "#868e96") for a in idx]
        edges = ["black" if predicted[a] or a == scene.sdc_index else "white" for a in idx]
        ax.add_collection(PatchCollection([Polygon(c, closed=True) for c in corners], facecolor=faces,
                                          edgecolor=edges, linewidth=[1.2 if e == "black" else 0.4 for e in edges],
                                          alpha=0.95, zorder=8))
        if 0 <= scene.sdc_index and now[scene.sdc_index]:
            x, y = tracks.xy[scene.sdc_index, t]
            ax.annotate("AV", (x, y), xytext=(6, 6), textcoords="offset points", fontsize=9,
                        fontweight="bold", color=SDC_COLOR, zorder=9)

    for kind in (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST, ObjectType.OTHER):
        n = int((types == kind).sum())
        if n:
            handles.insert(0, Patch(color=TYPE_COLORS[kind], label=f"{kind.name.lower()} ({n})"))
    handles.insert(0, Patch(color=SDC_COLOR, label="AV (SDC)"))
    handles += [Line2D([], [], color="k", lw=1.6, label="history"),
                Line2D([], [], color="k", lw=1.2, ls="--", label="future (ground truth)"),
                Patch(facecolor="white", edgecolor="black", label="to predict (outlined)")]
    ax.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.9)
    ax.set_xlim(cx - r, cx + r)
    ax.set_ylim(cy - r, cy + r)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, color="#f1f3f5", lw=0.5, zorder=0)
    step_time = scene.timestamps[t] - scene.timestamps[0] if scene.timestamps.size else 0.0
    ax.set_title(title or f"scenario {scene.scenario_id}  ·  step {t} (t = {step_time:.1f} s)"
                 + (f"  ·  {scene.source}" if scene.source else "")
                 + (f"  ·  {not_drawn} non-finite state(s) not drawn" if not_drawn else ""), fontsize=10)
    fig.tight_layout()
    return fig


def save_scene_plot(scene: Scene, path: str | os.PathLike, *, radius: float | None = None) -> None:
    """Render :func:`plot_scene` to an image file atomically (format from the suffix)."""
    save_figure(plot_scene(scene, radius=radius), path)
