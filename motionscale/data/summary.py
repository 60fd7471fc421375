"""Plain-dict summaries of scenes: what ``motionscale data inspect`` prints."""

from __future__ import annotations

from collections import Counter
from typing import Any, Iterable

from motionscale.data.scene import Scene


def summarize_scene(scene: Scene) -> dict[str, Any]:
    """Counts describing one scene (JSON-serialisable)."""
    tracks = scene.tracks
    ts = scene.timestamps
    return {
        "scenario_id": scene.scenario_id,
        "source": scene.source,
        "n_tracks": tracks.num_tracks,
        "n_steps": tracks.num_steps,
        "current_index": scene.current_index,
        "duration_s": float(ts[-1] - ts[0]) if ts.size else 0.0,
        "sdc_track_index": scene.sdc_index,
        "object_type_counts": scene.object_type_counts(),
        "valid_states": int(tracks.valid.sum()),
        "tracks_to_predict": [int(i) for i in scene.tracks_to_predict],
        "objects_of_interest": [int(i) for i in scene.objects_of_interest],
        "n_map_features": scene.map_features.num_features,
        "map_feature_counts": scene.map_features.counts_by_type(),
        "n_map_points": int(scene.map_features.points.shape[0]),
        "traffic_light_lanes": int(scene.traffic_lights.lane_ids().size),
        "traffic_light_observations": scene.traffic_lights.num_rows,
    }


def combine_summaries(summaries: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Totals over many scene summaries (counts added, step counts as a histogram)."""
    totals: dict[str, Any] = {"scenarios": 0, "n_tracks": 0, "valid_states": 0, "n_map_features": 0,
                              "traffic_light_lanes": 0, "tracks_to_predict": 0}
    object_types: Counter[str] = Counter()
    map_types: Counter[str] = Counter()
    steps: Counter[int] = Counter()
    sources: Counter[str] = Counter()
    for s in summaries:
        totals["scenarios"] += 1
        for key in ("n_tracks", "valid_states", "n_map_features", "traffic_light_lanes"):
            totals[key] += s[key]
        totals["tracks_to_predict"] += len(s["tracks_to_predict"])
        object_types.update(s["object_type_counts"])
        map_types.update(s["map_feature_counts"])
        steps[s["n_steps"]] += 1
        sources[s["source"] or "unknown"] += 1
    totals["object_type_counts"] = dict(object_types)
    totals["map_feature_counts"] = dict(map_types)
    totals["steps_histogram"] = {str(k): v for k, v in sorted(steps.items())}
    totals["sources"] = dict(sources)
    return totals


def format_summary(total: dict[str, Any], per_scenario: list[dict[str, Any]] | None = None) -> str:
    """A human-readable report of :func:`combine_summaries` output (and optional per-scene rows)."""
    lines = [
        f"scenarios            {total['scenarios']}  (sources: "
        + ", ".join(f"{k} {v}" for k, v in total["sources"].items()) + ")",
        "steps per scenario   " + ", ".join(f"{k} x{v}" for k, v in total["steps_histogram"].items()),
        f"tracks               {total['n_tracks']}  ("
        + ", ".join(f"{k} {v}" for k, v in total["object_type_counts"].items() if v) + ")",
        f"valid states         {total['valid_states']}",
        f"tracks to predict    {total['tracks_to_predict']}",
        f"map features         {total['n_map_features']}  ("
        + ", ".join(f"{k} {v}" for k, v in total["map_feature_counts"].items() if v) + ")",
        f"traffic-light lanes  {total['traffic_light_lanes']}",
    ]
    if per_scenario:
        header = f"\n{'scenario':<24} {'steps':>5} {'tracks':>6} {'veh':>4} {'ped':>4} {'cyc':>4} {'sdc':>4} {'ttp':>3} {'map':>5} {'tls':>4}"
        lines.append(header)
        for s in per_scenario:
            c = s["object_type_counts"]
            lines.append(
                f"{s['scenario_id'][:24]:<24} {s['n_steps']:>5} {s['n_tracks']:>6} {c['vehicle']:>4} "
                f"{c['pedestrian']:>4} {c['cyclist']:>4} {s['sdc_track_index']:>4} {len(s['tracks_to_predict']):>3} "
                f"{s['n_map_features']:>5} {s['traffic_light_lanes']:>4}"
            )
    return "\n".join(lines)

