"""Dataset statistics: agent-type mix, speed distribution, and future-behaviour buckets.

The behaviour buckets are the WOMD mAP trajectory types of each ``tracks_to_predict`` entry
(current step vs its last valid future step, :func:`motionscale.metrics.trajectory_types.classify_tracks`):
a dataset whose futures are all "straight" or "stationary" cannot teach a multimodal model.
Speeds are accumulated in a fine histogram, so any number of scenes streams in constant memory.
``av_driving`` compares how the AV drives with how the vehicles it could have been drive (those
valid over the whole scene that travel at least :data:`MOVING_TRAVEL`): the mean over tracks of
each one's 90th-percentile speed (its cruising speed: in queues everyone's mean is alike) and of
its mean absolute acceleration (a driver gap, docs/synth.md, shows in both).
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from motionscale.data.scene import ObjectType, Scene
from motionscale.metrics.trajectory_types import TRAJECTORY_TYPE_NAMES, classify_tracks

SPEED_BIN = 0.05  # m/s
SPEED_MAX = 80.0  # m/s; faster samples land in the last bin
PERCENTILES = (10, 25, 50, 75, 90, 99)
MOVING_TRAVEL = 10.0  # m: the AV's own threshold (synth.scenes.SceneConfig.av_min_travel)
_TYPES = (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST, ObjectType.OTHER)


def _percentiles(histogram: np.ndarray) -> dict[str, float]:
    total = histogram.sum()
    if total == 0:
        return {}
    cumulative = np.cumsum(histogram) / total
    # The upper edge of the bin in which the share is reached (resolution SPEED_BIN).
    return {f"p{q}": round(float((np.searchsorted(cumulative, q / 100.0) + 1) * SPEED_BIN), 2) for q in PERCENTILES}


def _cruise_and_accel(tracks, rows: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """``[len(rows), 2]``: each track's 90th-percentile speed and mean absolute acceleration."""
    speed = np.hypot(tracks.state[rows, :, 7], tracks.state[rows, :, 8])
    accel = np.abs(np.diff(speed, axis=1)) / dt
    return np.stack([np.percentile(speed, 90, axis=1), accel.mean(axis=1)], axis=1).reshape(-1, 2)


def _driving_summary(values: list[np.ndarray]) -> dict:
    table = np.concatenate(values) if values else np.zeros((0, 2))
    if not len(table):
        return {"tracks": 0}
    return {"tracks": len(table), "p90_speed_mps": round(float(table[:, 0].mean()), 3),
            "mean_abs_accel_mps2": round(float(table[:, 1].mean()), 3)}


def dataset_stats(scenes: Iterable[Scene], *, future_steps: int | None = 80) -> dict:
    """Statistics of ``scenes`` as a JSON-ready dict (see the module docstring).

    Behaviour buckets look ``future_steps`` steps past the current step (80 = WOMD's 8 s at
    10 Hz, so long synthetic segments are bucketed like WOMD scenarios); ``None`` uses the whole
    remaining segment.
    """
    n_bins = int(SPEED_MAX / SPEED_BIN)
    speed_hist = np.zeros((len(_TYPES), n_bins), np.int64)
    track_counts = np.zeros(len(ObjectType), np.int64)
    bucket_counts = np.zeros((len(_TYPES), len(TRAJECTORY_TYPE_NAMES)), np.int64)
    agents_per_scene, predicted, unclassifiable = [], 0, 0
    duration = 0.0
    av_driving: list[np.ndarray] = []
    other_driving: list[np.ndarray] = []
    for scene in scenes:
        tracks = scene.tracks
        if scene.num_steps > 1:
            full = tracks.valid.all(axis=1) & (tracks.object_type == ObjectType.VEHICLE)
            travel = np.hypot(*np.diff(tracks.xy, axis=1).transpose(2, 0, 1)).sum(axis=1)
            moving = np.flatnonzero(full & (travel >= MOVING_TRAVEL))
            driving = _cruise_and_accel(tracks, moving, np.diff(scene.timestamps))
            is_av = moving == scene.sdc_index
            av_driving.append(driving[is_av])
            other_driving.append(driving[~is_av])
        agents_per_scene.append(tracks.num_tracks)
        if scene.num_steps > 1:
            duration += float(scene.timestamps[-1] - scene.timestamps[0])
        track_counts += np.bincount(tracks.object_type.astype(np.int64), minlength=len(ObjectType))
        speed = np.hypot(tracks.state[..., 7], tracks.state[..., 8])
        bins = np.minimum((speed / SPEED_BIN).astype(np.int64), n_bins - 1)
        for row, kind in enumerate(_TYPES):
            mask = tracks.valid & (tracks.object_type == kind)[:, None]
            speed_hist[row] += np.bincount(bins[mask], minlength=n_bins)
        rows = scene.tracks_to_predict
        if rows.size == 0 or scene.current_index + 1 >= scene.num_steps:
            continue
        chosen = tracks.select(rows)
        if future_steps is not None:
            chosen = chosen.slice_time(0, min(scene.num_steps, scene.current_index + 1 + future_steps))
        codes, ok = classify_tracks(chosen.xy, chosen.field("heading"), chosen.velocity, chosen.valid,
                                    scene.current_index)
        predicted += rows.size
        unclassifiable += int((~ok).sum())
        kinds = chosen.object_type[ok]
        for row, kind in enumerate(_TYPES):
            bucket_counts[row] += np.bincount(codes[ok][kinds == kind].astype(np.int64),
                                              minlength=len(TRAJECTORY_TYPE_NAMES))
    n_scenes = len(agents_per_scene)
    n_tracks = int(track_counts.sum())
    agents = np.asarray(agents_per_scene, np.float64)

    def shares(counts: np.ndarray) -> dict[str, float]:
        total = float(counts.sum())
        return {name: round(float(c) / total, 4) if total else 0.0 for name, c in zip(TRAJECTORY_TYPE_NAMES, counts)}

    return {
        "scenarios": n_scenes,
        "hours": round(duration / 3600.0, 4),
        "agents_per_scenario": {
            "mean": round(float(agents.mean()), 2) if n_scenes else 0.0,
            "min": int(agents.min()) if n_scenes else 0,
            "max": int(agents.max()) if n_scenes else 0,
        },
        "agent_types": {
            t.name.lower(): {"tracks": int(track_counts[t]),
                             "share": round(float(track_counts[t]) / n_tracks, 4) if n_tracks else 0.0}
            for t in ObjectType if track_counts[t]
        },
        "speed_mps": {
            "all": _percentiles(speed_hist.sum(axis=0)),
            **{t.name.lower(): _percentiles(speed_hist[i]) for i, t in enumerate(_TYPES) if speed_hist[i].any()},
        },
        "tracks_to_predict": {
            "tracks": predicted,
            "future_steps": future_steps,
            "unclassifiable": unclassifiable,
            "buckets": shares(bucket_counts.sum(axis=0)),
            "buckets_by_type": {t.name.lower(): shares(bucket_counts[i])
                                for i, t in enumerate(_TYPES) if bucket_counts[i].any()},
        },
        "av_driving": {"av": _driving_summary(av_driving), "other_moving_vehicles": _driving_summary(other_driving)},
    }


def format_stats(stats: dict) -> str:
    """A plain-text rendering of :func:`dataset_stats` (Markdown tables)."""
    agents = stats["agents_per_scenario"]
    lines = [f"scenarios: {stats['scenarios']} ({stats['hours']:.2f} h); agents per scenario: "
             f"mean {agents['mean']}, min {agents['min']}, max {agents['max']}", "",
             "| agent type | tracks | share |", "|---|---:|---:|"]
    lines += [f"| {name} | {v['tracks']} | {100 * v['share']:.1f}% |" for name, v in stats["agent_types"].items()]
    columns = [f"p{q}" for q in PERCENTILES]
    lines += ["", "| speed (m/s) | " + " | ".join(columns) + " |", "|---|" + "---:|" * len(columns)]
    lines += [f"| {name} | " + " | ".join(f"{p.get(c, float('nan')):.2f}" for c in columns) + " |"
              for name, p in stats["speed_mps"].items()]
    ttp = stats["tracks_to_predict"]
    kinds = list(ttp["buckets_by_type"])
    lines += ["", f"future behaviour of tracks_to_predict ({ttp['tracks']} tracks, "
                  f"{ttp['unclassifiable']} unclassifiable):", "",
              "| bucket | all | " + " | ".join(kinds) + " |", "|---|---:|" + "---:|" * len(kinds)]
    for name in TRAJECTORY_TYPE_NAMES:
        row = [ttp["buckets"][name]] + [ttp["buckets_by_type"][k][name] for k in kinds]
        lines.append(f"| {name} | " + " | ".join(f"{100 * v:.1f}%" for v in row) + " |")
    driving = stats.get("av_driving")  # absent from files saved before it existed
    if driving:
        lines += ["", "| driving (tracks valid all along, 10 m of travel) | tracks | mean p90 speed (m/s) | "
                      "mean abs accel (m/s²) |", "|---|---:|---:|---:|"]
        for name, label in (("av", "the AV"), ("other_moving_vehicles", "other moving vehicles")):
            v = driving[name]
            lines.append(f"| {label} | {v['tracks']} | {v.get('p90_speed_mps', float('nan')):.2f} | "
                         f"{v.get('mean_abs_accel_mps2', float('nan')):.2f} |")
    return "\n".join(lines)


COMPARED_TYPES = ("vehicle", "pedestrian", "cyclist")
COMPARED_SPEED_QUANTILES = ("p50", "p90", "p99")


def compare_stats(a: dict, b: dict) -> dict:
    """Distances between two :func:`dataset_stats` results (``b`` is the reference).

    - ``type_mix_points``: the largest difference in track share of vehicles, pedestrians and
      cyclists, in percentage points;
    - ``bucket_tv``: total-variation distance of the 8 tracks_to_predict buckets (half the sum of
      absolute share differences; 0 = same mix, 1 = disjoint);
    - ``vehicle_speed_rel``: per vehicle speed quantile, ``|a - b| / b``, and its ``max``.
    """
    def type_share(stats: dict, name: str) -> float:
        return float(stats["agent_types"].get(name, {}).get("share", 0.0))

    points = {name: round(100.0 * (type_share(a, name) - type_share(b, name)), 2) for name in COMPARED_TYPES}
    buckets_a, buckets_b = a["tracks_to_predict"]["buckets"], b["tracks_to_predict"]["buckets"]
    tv = 0.5 * sum(abs(buckets_a.get(n, 0.0) - buckets_b.get(n, 0.0)) for n in TRAJECTORY_TYPE_NAMES)
    speeds_a, speeds_b = a["speed_mps"].get("vehicle", {}), b["speed_mps"].get("vehicle", {})
    rel = {q: round(abs(speeds_a[q] - speeds_b[q]) / speeds_b[q], 3)
           for q in COMPARED_SPEED_QUANTILES if q in speeds_a and speeds_b.get(q)}
    return {
        "type_mix_points": {"by_type": points, "max": max(abs(v) for v in points.values())},
        "bucket_tv": round(tv, 4),
        "vehicle_speed_rel": {"by_quantile": rel, "max": max(rel.values()) if rel else None},
    }


def format_comparison(a: dict, b: dict, names: tuple[str, str]) -> str:
    """The two datasets' statistics side by side (Markdown tables) with :func:`compare_stats` distances."""
    d = compare_stats(a, b)
    head = f"| | {names[0]} | {names[1]} |"
    lines = [head, "|---|---:|---:|",
             f"| scenarios | {a['scenarios']} | {b['scenarios']} |",
             f"| tracks_to_predict | {a['tracks_to_predict']['tracks']} | {b['tracks_to_predict']['tracks']} |"]
    for name in COMPARED_TYPES:
        lines.append(f"| {name} tracks | {100 * a['agent_types'].get(name, {}).get('share', 0.0):.1f}% | "
                     f"{100 * b['agent_types'].get(name, {}).get('share', 0.0):.1f}% |")
    for q in PERCENTILES:
        key = f"p{q}"
        va, vb = a["speed_mps"].get("vehicle", {}).get(key), b["speed_mps"].get("vehicle", {}).get(key)
        lines.append(f"| vehicle speed {key} (m/s) | {'-' if va is None else f'{va:.2f}'} | "
                     f"{'-' if vb is None else f'{vb:.2f}'} |")
    for name in TRAJECTORY_TYPE_NAMES:
        lines.append(f"| {name} | {100 * a['tracks_to_predict']['buckets'].get(name, 0.0):.1f}% | "
                     f"{100 * b['tracks_to_predict']['buckets'].get(name, 0.0):.1f}% |")
    speed = d["vehicle_speed_rel"]
    lines += ["", f"distances ({names[0]} against {names[1]}):",
              f"- agent-type mix: largest difference {d['type_mix_points']['max']:.1f} points ("
              + ", ".join(f"{k} {v:+.1f}" for k, v in d["type_mix_points"]["by_type"].items()) + ")",
              f"- behaviour buckets: total-variation distance {d['bucket_tv']:.3f}",
              "- vehicle speed quantiles: largest relative difference "
              + ("-" if speed["max"] is None else f"{100 * speed['max']:.0f}% (" +
                 ", ".join(f"{k} {100 * v:.0f}%" for k, v in speed["by_quantile"].items()) + ")")]
    return "\n".join(lines)
