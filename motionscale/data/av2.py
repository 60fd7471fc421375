"""Argoverse 2 motion forecasting: one scenario folder -> :class:`~motionscale.data.scene.Scene`.

An AV2 scenario folder ``<split>/<scenario_id>/`` holds ``scenario_<id>.parquet`` (one row per
track and time step, 10 Hz, 5 s observed + 6 s future) and ``log_map_archive_<id>.json`` (lane
segments, pedestrian crossings, drivable areas). :func:`read_av2_scenario` turns the two files into
a scene; :func:`read_av2` also returns what the scene model has no field for (the AV2 string track
ids, object categories, fine object types, city). Both are pure functions of their paths, so they
can run in a process pool over :func:`find_av2_scenarios`. The full mapping, the box defaults and
the id scheme are documented in ``docs/av2.md``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from motionscale.data.scene import (
    LaneType,
    MapFeatures,
    MapFeatureType,
    ObjectType,
    RoadEdgeType,
    RoadLineType,
    Scene,
    Tracks,
)
from motionscale.errors import DataError, ParseError, SchemaError
from motionscale.io import plain_name

AV2_STEP_SECONDS = 0.1
"""AV2 motion-forecasting tracks are sampled at 10 Hz."""

AV_TRACK_ID = "AV"
"""The AV2 track id of the autonomous vehicle."""

AV_INT_ID = 2**31 - 1
"""The integer id the AV's track gets (the largest int32, so it survives WOMD's int32 track ids)."""

_HASHED_ID_LOW = 2**30
"""Non-numeric track ids (other than ``AV``) are hashed into ``[2**30, AV_INT_ID)``."""

AV2_OBJECT_TYPES: Mapping[str, ObjectType] = {
    "vehicle": ObjectType.VEHICLE,
    "bus": ObjectType.VEHICLE,
    "pedestrian": ObjectType.PEDESTRIAN,
    "cyclist": ObjectType.CYCLIST,
    "motorcyclist": ObjectType.CYCLIST,
    "static": ObjectType.OTHER,
    "background": ObjectType.OTHER,
    "construction": ObjectType.OTHER,
    "riderless_bicycle": ObjectType.OTHER,
    "unknown": ObjectType.OTHER,
}
"""AV2 ``object_type`` -> WOMD object type code."""

AV2_BOX_EXTENTS: Mapping[str, tuple[float, float, float]] = {
    "vehicle": (4.5, 2.0, 1.6),
    "bus": (12.0, 2.6, 3.2),
    "pedestrian": (0.5, 0.5, 1.7),
    "cyclist": (2.0, 0.7, 1.7),
    "motorcyclist": (2.2, 0.8, 1.6),
    "riderless_bicycle": (1.8, 0.6, 1.1),
    "construction": (0.5, 0.5, 1.0),
    "static": (1.0, 1.0, 1.0),
    "background": (1.0, 1.0, 1.0),
    "unknown": (1.0, 1.0, 1.0),
}
"""Default (length, width, height) in metres per AV2 object type; AV2 tracks carry no boxes."""

AV2_LANE_TYPES: Mapping[str, LaneType] = {
    "VEHICLE": LaneType.SURFACE_STREET,
    "BUS": LaneType.SURFACE_STREET,
    "BIKE": LaneType.BIKE_LANE,
}
"""AV2 ``lane_type`` -> subtype of the LANE feature."""

AV2_MARK_TYPES: Mapping[str, RoadLineType | None] = {
    "DASHED_WHITE": RoadLineType.BROKEN_SINGLE_WHITE,
    "DOUBLE_DASH_WHITE": RoadLineType.BROKEN_SINGLE_WHITE,
    "SOLID_WHITE": RoadLineType.SOLID_SINGLE_WHITE,
    "DASH_SOLID_WHITE": RoadLineType.SOLID_SINGLE_WHITE,
    "SOLID_DASH_WHITE": RoadLineType.SOLID_SINGLE_WHITE,
    "DOUBLE_SOLID_WHITE": RoadLineType.SOLID_DOUBLE_WHITE,
    "DASHED_YELLOW": RoadLineType.BROKEN_SINGLE_YELLOW,
    "DOUBLE_DASH_YELLOW": RoadLineType.BROKEN_DOUBLE_YELLOW,
    "SOLID_YELLOW": RoadLineType.SOLID_SINGLE_YELLOW,
    "DOUBLE_SOLID_YELLOW": RoadLineType.SOLID_DOUBLE_YELLOW,
    "DASH_SOLID_YELLOW": RoadLineType.PASSING_DOUBLE_YELLOW,
    "SOLID_DASH_YELLOW": RoadLineType.PASSING_DOUBLE_YELLOW,
    "SOLID_BLUE": RoadLineType.UNKNOWN,
    "UNKNOWN": RoadLineType.UNKNOWN,
    "NONE": None,
}
"""AV2 lane mark type -> ROAD_LINE subtype; ``None``: unpainted, no feature (see docs/av2.md)."""

_TRACK_COLUMNS: Mapping[str, pa.DataType] = {
    "observed": pa.bool_(),
    "track_id": pa.string(),
    "object_type": pa.string(),
    "object_category": pa.int64(),
    "timestep": pa.int64(),
    "position_x": pa.float64(),
    "position_y": pa.float64(),
    "heading": pa.float64(),
    "velocity_x": pa.float64(),
    "velocity_y": pa.float64(),
}
"""Required per-row columns and the types they are cast to."""

_SCENARIO_COLUMNS: Mapping[str, pa.DataType] = {
    "scenario_id": pa.string(),
    "start_timestamp": pa.float64(),
    "end_timestamp": pa.float64(),
    "num_timestamps": pa.int64(),
    "focal_track_id": pa.string(),
    "city": pa.string(),
}
"""Optional per-scenario columns (constant over rows); each has a documented fallback."""

_CATEGORY_SCORED = 2
_CATEGORY_FOCAL = 3

_MAX_STEPS = 100_000
"""Upper bound on ``num_timestamps`` (2.8 h at 10 Hz): a corrupt count must fail, not exhaust memory."""

MAX_TRACK_STEPS = 2_000_000
"""Upper bound on tracks x steps of one scenario, checked before the ``[tracks, steps, 9]`` float64
state is allocated (at most 144 MB). A real AV2 scenario holds 110 steps of a few hundred tracks
(under 50 000 cells), so the bound leaves 40x room while a small file claiming, say, 2000 tracks x
100 000 steps (14 GB) is refused."""


@dataclass(frozen=True, eq=False)
class AV2Scenario:
    """A scene read from AV2 plus the AV2 facts the scene model has no field for.

    ``track_ids``, ``object_categories`` (0 fragment, 1 unscored, 2 scored, 3 focal) and
    ``av2_object_types`` are per track, in ``scene.tracks`` order. ``focal_track_id`` is ``""``
    when the scenario names none; ``city`` is ``""`` when the parquet lacks the column;
    ``map_path`` is the map json read (``None`` when read without a map).
    """

    scene: Scene
    track_ids: tuple[str, ...]
    object_categories: np.ndarray
    av2_object_types: tuple[str, ...]
    focal_track_id: str
    city: str
    map_path: Path | None


def find_av2_scenarios(root: str | os.PathLike) -> list[Path]:
    """All ``scenario_*.parquet`` files under ``root`` (any depth), sorted by path."""
    root = Path(root)
    if not root.is_dir():
        raise DataError("not a directory (expected an AV2 root such as <root>/<split>/<id>/)", path=root)
    return sorted(root.rglob("scenario_*.parquet"))


def av2_track_ids_to_int(track_ids: Sequence[str]) -> np.ndarray:
    """Stable int64 ids for AV2 string track ids, all within int32.

    A canonical decimal id below ``AV_INT_ID`` keeps its value; ``"AV"`` becomes ``AV_INT_ID``;
    any other string is hashed (BLAKE2b) into ``[2**30, AV_INT_ID)``, probing upwards past ids
    already taken, the strings handled in sorted order so the result does not depend on row order.
    """
    out = np.empty(len(track_ids), np.int64)
    taken: set[int] = set()
    hashed: list[int] = []
    for i, tid in enumerate(track_ids):
        if tid == AV_TRACK_ID:
            out[i] = AV_INT_ID
        elif tid.isdigit() and tid.isascii() and str(int(tid)) == tid and int(tid) < AV_INT_ID:
            out[i] = int(tid)
        else:
            hashed.append(i)
            continue
        taken.add(int(out[i]))
    span = AV_INT_ID - _HASHED_ID_LOW
    for i in sorted(hashed, key=lambda k: track_ids[k]):
        digest = hashlib.blake2b(track_ids[i].encode("utf-8"), digest_size=8).digest()
        value = _HASHED_ID_LOW + int.from_bytes(digest, "little") % span
        while value in taken:
            value = _HASHED_ID_LOW + (value - _HASHED_ID_LOW + 1) % span
        out[i] = value
        taken.add(value)
    if len(taken) != len(track_ids):
        raise SchemaError("track ids are not unique", field="track_id")
    return out


def read_av2_scenario(
    scenario_parquet: str | os.PathLike,
    map_json: str | os.PathLike | Literal[False] | None = None,
    *,
    box_extents: Mapping[str, tuple[float, float, float]] | None = None,
) -> Scene:
    """Read one AV2 scenario into a :class:`Scene` (see :func:`read_av2` for the arguments)."""
    return read_av2(scenario_parquet, map_json, box_extents=box_extents).scene


def read_av2(
    scenario_parquet: str | os.PathLike,
    map_json: str | os.PathLike | Literal[False] | None = None,
    *,
    box_extents: Mapping[str, tuple[float, float, float]] | None = None,
) -> AV2Scenario:
    """Read one AV2 scenario parquet and its map into an :class:`AV2Scenario`.

    ``map_json=None`` reads ``log_map_archive_<scenario_id>.json`` beside the parquet (a missing
    file is a :class:`DataError`); a path reads that file; ``False`` reads no map (an empty
    :class:`MapFeatures`). ``box_extents`` overrides entries of :data:`AV2_BOX_EXTENTS`.
    """
    parquet_path = Path(scenario_parquet)
    extents = dict(AV2_BOX_EXTENTS)
    if box_extents is not None:
        extents.update(box_extents)
    tracks_only = _tracks_from_table(_read_parquet(parquet_path), parquet_path, extents)
    if map_json is False:
        return tracks_only
    scenario_id = tracks_only.scene.scenario_id
    if map_json is None:  # found by the parquet's own scenario id, which must not point elsewhere
        name = plain_name(scenario_id, "scenario id", path=parquet_path)
        map_path = parquet_path.parent / f"log_map_archive_{name}.json"
    else:
        map_path = Path(map_json)
    if not map_path.is_file():
        raise DataError("map file not found (pass map_json=False to read the scenario without a map)", path=map_path)
    scene = dataclasses.replace(tracks_only.scene, map_features=read_av2_map(map_path))
    return dataclasses.replace(tracks_only, scene=scene, map_path=map_path)


# --------------------------------------------------------------------------- tracks (parquet)


def _read_parquet(path: Path) -> pa.Table:
    if not path.is_file():
        raise DataError("scenario parquet not found", path=path)
    try:
        parquet = pq.ParquetFile(path)
        names = set(parquet.schema_arrow.names)
        missing = [name for name in _TRACK_COLUMNS if name not in names]
        if missing:
            raise SchemaError(f"missing column(s) {', '.join(missing)}", path=path, field=missing[0])
        wanted = [name for name in (*_TRACK_COLUMNS, *_SCENARIO_COLUMNS) if name in names]
        table = parquet.read(columns=wanted)
    except (pa.ArrowException, OSError) as exc:
        raise ParseError(f"not a readable parquet file: {exc}", path=path) from None
    if table.num_rows == 0:
        raise SchemaError("the table has no rows", path=path)
    return table


def _column(table: pa.Table, name: str, target: pa.DataType, path: Path) -> pa.Array:
    """The column cast to ``target`` as one array, with no nulls."""
    column = table.column(name)
    try:
        column = pc.cast(column, target) if column.type != target else column
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        raise SchemaError(f"has type {column.type}, expected {target}", path=path, field=name) from None
    column = column.combine_chunks()
    if column.null_count:
        row = pc.index(pc.is_null(column), True).as_py()
        raise SchemaError(f"row {row}: null value", path=path, field=name)
    return column


def _numpy(table: pa.Table, name: str, path: Path) -> np.ndarray:
    return _column(table, name, _TRACK_COLUMNS[name], path).to_numpy(zero_copy_only=False)


def _bad_row(mask: np.ndarray) -> int | None:
    rows = np.flatnonzero(mask)
    return int(rows[0]) if rows.size else None


def _scenario_value(table: pa.Table, name: str, path: Path) -> Any:
    """The value of a per-scenario column (``None`` if absent), checked constant over rows."""
    if name not in table.column_names:
        return None
    column = _column(table, name, _SCENARIO_COLUMNS[name], path)
    first = column[0]
    row = _bad_row(~pc.equal(column, first).to_numpy(zero_copy_only=False))
    if row is not None:
        raise SchemaError(
            f"row {row}: {column[row].as_py()!r} differs from row 0's {first.as_py()!r}", path=path, field=name
        )
    return first.as_py()


def _encode(table: pa.Table, name: str, path: Path) -> tuple[np.ndarray, list[str]]:
    """Row codes into a list of distinct strings, in order of first appearance."""
    encoded = pc.dictionary_encode(_column(table, name, pa.string(), path))
    return encoded.indices.to_numpy(zero_copy_only=False).astype(np.int64), encoded.dictionary.to_pylist()


def _per_track(values: np.ndarray, track: np.ndarray, first_row: np.ndarray, path: Path, name: str) -> np.ndarray:
    """The value of a per-track column at each track's first row, checked constant per track."""
    per_track = values[first_row]
    row = _bad_row(values != per_track[track])
    if row is not None:
        raise SchemaError(
            f"row {row}: value differs from the track's first row {int(first_row[track[row]])}", path=path, field=name
        )
    return per_track


def _tracks_from_table(table: pa.Table, path: Path, extents: Mapping[str, tuple[float, float, float]]) -> AV2Scenario:
    """Check the rows and build the tracks; the scene has no map yet."""
    track, track_ids = _encode(table, "track_id", path)
    n_tracks = len(track_ids)
    first_row = np.unique(track, return_index=True)[1]

    scenario_id = _scenario_value(table, "scenario_id", path)
    if scenario_id is None:
        scenario_id = path.stem.removeprefix("scenario_")
    num_steps = _scenario_value(table, "num_timestamps", path)
    step = _numpy(table, "timestep", path)
    if num_steps is None:
        num_steps = int(step.max()) + 1
    if not 1 <= num_steps <= _MAX_STEPS:
        raise SchemaError(f"{num_steps} steps is outside 1..{_MAX_STEPS}", path=path, field="num_timestamps")
    if n_tracks * num_steps > MAX_TRACK_STEPS:
        raise SchemaError(f"{n_tracks} tracks x {num_steps} steps = {n_tracks * num_steps} cells is more than the "
                          f"{MAX_TRACK_STEPS} a scenario may hold (real AV2 scenarios: 110 steps, a few hundred "
                          "tracks)",
                          path=path, field="num_timestamps" if "num_timestamps" in table.column_names else "timestep")
    row = _bad_row((step < 0) | (step >= num_steps))
    if row is not None:
        raise SchemaError(
            f"row {row}: timestep {int(step[row])} is outside 0..{num_steps - 1}", path=path, field="timestep"
        )
    key = track * num_steps + step
    order = np.argsort(key, kind="stable")
    repeats = order[1:][key[order][1:] == key[order][:-1]]
    if repeats.size:
        row = int(repeats.min())
        raise SchemaError(
            f"row {row}: track {track_ids[track[row]]!r} already has a row at timestep {int(step[row])}",
            path=path, field="timestep",
        )

    observed = _numpy(table, "observed", path)
    if not observed.any():
        raise SchemaError("no row is observed, so the current step is undefined", path=path, field="observed")
    current_index = int(step[observed].max())
    row = _bad_row(~observed & (step <= current_index))
    if row is not None:
        raise SchemaError(
            f"row {row}: timestep {int(step[row])} is not observed but the last observed step is {current_index}",
            path=path, field="observed",
        )

    type_code, type_names = _encode(table, "object_type", path)
    unknown = [i for i, name in enumerate(type_names) if name not in AV2_OBJECT_TYPES]
    if unknown:
        row = _bad_row(np.isin(type_code, unknown))
        raise SchemaError(
            f"row {row}: unknown object type {type_names[type_code[row]]!r} (known: {', '.join(AV2_OBJECT_TYPES)})",
            path=path, field="object_type",
        )
    missing_box = sorted({name for name in type_names if name not in extents})
    if missing_box:
        raise SchemaError(f"no box extents for object type(s) {', '.join(missing_box)}", path=path, field="object_type")
    track_type = _per_track(type_code, track, first_row, path, "object_type")
    category = _numpy(table, "object_category", path)
    row = _bad_row((category < 0) | (category > _CATEGORY_FOCAL))
    if row is not None:
        raise SchemaError(
            f"row {row}: object category {int(category[row])} is outside 0..3", path=path, field="object_category"
        )
    track_category = _per_track(category, track, first_row, path, "object_category")

    state = np.zeros((n_tracks, num_steps, 9))
    valid = np.zeros((n_tracks, num_steps), bool)
    valid[track, step] = True
    for slot, name in ((0, "position_x"), (1, "position_y"), (6, "heading"), (7, "velocity_x"), (8, "velocity_y")):
        values = _numpy(table, name, path)
        row = _bad_row(~np.isfinite(values))
        if row is not None:
            raise SchemaError(f"row {row}: non-finite value {values[row]}", path=path, field=name)
        state[track, step, slot] = values
    box = np.array([extents[name] for name in type_names], np.float64).reshape(-1, 3)
    state[track, step, 3:6] = box[type_code]

    focal_track_id = _focal_track(table, path, track, track_ids, track_category)
    focal = [track_ids.index(focal_track_id)] if focal_track_id else []
    scored = [int(i) for i in np.flatnonzero(track_category == _CATEGORY_SCORED) if i not in focal]
    codes = np.array([int(AV2_OBJECT_TYPES[name]) for name in type_names], np.int8)
    scene = Scene(
        scenario_id=scenario_id,
        timestamps=_timestamps(table, path, num_steps),
        current_index=current_index,
        tracks=Tracks(state, valid, av2_track_ids_to_int(track_ids), codes[track_type]),
        sdc_index=track_ids.index(AV_TRACK_ID) if AV_TRACK_ID in track_ids else -1,
        tracks_to_predict=np.array(focal + scored, np.int64),
        source="av2",
    )
    return AV2Scenario(
        scene=scene,
        track_ids=tuple(track_ids),
        object_categories=track_category.astype(np.int8),
        av2_object_types=tuple(type_names[t] for t in track_type),
        focal_track_id=focal_track_id,
        city=_scenario_value(table, "city", path) or "",
        map_path=None,
    )


def _focal_track(
    table: pa.Table, path: Path, track: np.ndarray, track_ids: list[str], track_category: np.ndarray
) -> str:
    """The focal track's AV2 id from ``focal_track_id`` (else the category-3 track); ``""`` if none."""
    marked = np.flatnonzero(track_category == _CATEGORY_FOCAL)
    focal = _scenario_value(table, "focal_track_id", path)
    if focal is None:
        if marked.size > 1:
            row = _bad_row(track == marked[1])
            raise SchemaError(
                f"row {row}: a second track is marked focal (category 3)", path=path, field="object_category"
            )
        return track_ids[marked[0]] if marked.size else ""
    if focal not in track_ids:
        raise SchemaError(f"focal track {focal!r} has no rows", path=path, field="focal_track_id")
    other = [i for i in marked if track_ids[i] != focal]
    if other:
        row = _bad_row(track == other[0])
        raise SchemaError(
            f"row {row}: track {track_ids[other[0]]!r} is marked focal but focal_track_id is {focal!r}",
            path=path, field="object_category",
        )
    return focal


def _timestamps(table: pa.Table, path: Path, num_steps: int) -> np.ndarray:
    """Seconds per step from the nanosecond start/end stamps, or ``0.1 * step`` without them."""
    start = _scenario_value(table, "start_timestamp", path)
    end = _scenario_value(table, "end_timestamp", path)
    if start is None or end is None:
        return AV2_STEP_SECONDS * np.arange(num_steps, dtype=np.float64)
    if num_steps == 1:
        return np.array([start * 1e-9])
    dt = (end - start) * 1e-9 / (num_steps - 1)
    if abs(dt - AV2_STEP_SECONDS) > 1e-3:
        raise SchemaError(
            f"start/end timestamps give {dt:.4f} s per step over {num_steps} steps, expected {AV2_STEP_SECONDS} s",
            path=path, field="end_timestamp",
        )
    return (start + (end - start) * np.arange(num_steps) / (num_steps - 1)) * 1e-9


# --------------------------------------------------------------------------- map (json)


def read_av2_map(map_json: str | os.PathLike) -> MapFeatures:
    """Read an AV2 ``log_map_archive_*.json`` into :class:`MapFeatures` (2-D: z = 0).

    Features, in this order: LANE per lane segment (id = the AV2 lane id), ROAD_LINE per distinct
    painted lane boundary, ROAD_EDGE per drivable area (closed ring, id = the area id), CROSSWALK
    per pedestrian crossing (4-point polygon, id = the crossing id). Road lines get ids above every
    AV2 id in the file. Links to lanes outside the file are dropped.
    """
    path = Path(map_json)
    if not path.is_file():
        raise DataError("map file not found", path=path)
    try:
        data = json.loads(path.read_bytes())
    except json.JSONDecodeError as exc:
        raise ParseError(f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}", path=path) from None
    except UnicodeDecodeError as exc:
        raise ParseError(f"not UTF-8 text: {exc.reason} at byte {exc.start}", path=path, offset=exc.start) from None
    if not isinstance(data, dict):
        raise SchemaError(f"top level is a {type(data).__name__}, expected an object", path=path)
    sections = {}
    for key in ("lane_segments", "drivable_areas", "pedestrian_crossings"):
        if key not in data:
            raise SchemaError("missing key", path=path, field=key)
        if not isinstance(data[key], dict):
            raise SchemaError(f"is a {type(data[key]).__name__}, expected an object keyed by id", path=path, field=key)
        sections[key] = data[key]

    lanes = [_lane(key, seg, path) for key, seg in sections["lane_segments"].items()]
    edges = [_drivable_area(key, area, path) for key, area in sections["drivable_areas"].items()]
    crossings = [_crossing(key, crossing, path) for key, crossing in sections["pedestrian_crossings"].items()]
    av2_ids = np.array([lane.id for lane in lanes] + [i for i, _ in edges] + [i for i, _ in crossings], np.int64)
    unique, counts = np.unique(av2_ids, return_counts=True)
    if np.any(counts > 1):
        raise SchemaError(f"feature id {int(unique[counts > 1][0])} is used more than once", path=path, field="id")

    road_lines: dict[bytes, tuple[np.ndarray, int]] = {}
    for lane in lanes:
        for line, mark in lane.painted:
            road_lines.setdefault(_shape_signature(line), (line, mark))
    first_line_id = int(unique.max()) + 1 if unique.size else 1
    lane_ids = {lane.id for lane in lanes}
    n_other = len(road_lines) + len(edges) + len(crossings)
    return MapFeatures.from_polylines(
        [lane.id for lane in lanes] + list(range(first_line_id, first_line_id + len(road_lines)))
        + [i for i, _ in edges] + [i for i, _ in crossings],
        [MapFeatureType.LANE] * len(lanes) + [MapFeatureType.ROAD_LINE] * len(road_lines)
        + [MapFeatureType.ROAD_EDGE] * len(edges) + [MapFeatureType.CROSSWALK] * len(crossings),
        [lane.centerline for lane in lanes] + [line for line, _ in road_lines.values()]
        + [ring for _, ring in edges] + [polygon for _, polygon in crossings],
        subtypes=[lane.subtype for lane in lanes] + [mark for _, mark in road_lines.values()]
        + [RoadEdgeType.BOUNDARY] * len(edges) + [0] * len(crossings),
        interpolating=[lane.is_intersection for lane in lanes] + [False] * n_other,
        entry_lanes=[[v for v in lane.predecessors if v in lane_ids] for lane in lanes] + [[]] * n_other,
        exit_lanes=[[v for v in lane.successors if v in lane_ids] for lane in lanes] + [[]] * n_other,
    )


@dataclass(frozen=True)
class _Lane:
    """One lane segment as read, before ids are checked and links filtered."""

    id: int
    subtype: int
    centerline: np.ndarray
    is_intersection: bool
    predecessors: list[int]
    successors: list[int]
    painted: list[tuple[np.ndarray, int]]
    """The boundaries with a painted mark, as (polyline, ROAD_LINE subtype)."""


def _lane(key: str, seg: Any, path: Path) -> _Lane:
    """Check and convert one entry of ``lane_segments``."""
    where = f"lane_segments.{key}"
    lane_type = _get(seg, "lane_type", where, path)
    if lane_type not in AV2_LANE_TYPES:
        raise SchemaError(
            f"unknown lane type {lane_type!r} (known: {', '.join(AV2_LANE_TYPES)})",
            path=path, field=f"{where}.lane_type",
        )
    sides, painted = [], []
    for side in ("left", "right"):
        line = _points(_get(seg, f"{side}_lane_boundary", where, path), f"{where}.{side}_lane_boundary", path, 2)
        mark = _get(seg, f"{side}_lane_mark_type", where, path)
        if mark not in AV2_MARK_TYPES:
            raise SchemaError(f"unknown lane mark type {mark!r}", path=path, field=f"{where}.{side}_lane_mark_type")
        sides.append(line)
        if AV2_MARK_TYPES[mark] is not None:
            painted.append((line, int(AV2_MARK_TYPES[mark])))
    is_intersection = _get(seg, "is_intersection", where, path)
    if not isinstance(is_intersection, bool):
        raise SchemaError(f"{is_intersection!r} is not a boolean", path=path, field=f"{where}.is_intersection")
    return _Lane(
        id=_int_id(_get(seg, "id", where, path), f"{where}.id", path),
        subtype=int(AV2_LANE_TYPES[lane_type]),
        centerline=(
            _points(seg["centerline"], f"{where}.centerline", path, 2) if "centerline" in seg else _midline(*sides)
        ),
        is_intersection=is_intersection,
        predecessors=_lane_ids(seg, "predecessors", where, path),
        successors=_lane_ids(seg, "successors", where, path),
        painted=painted,
    )


def _drivable_area(key: str, area: Any, path: Path) -> tuple[int, np.ndarray]:
    """(id, outline closed into a ring)."""
    where = f"drivable_areas.{key}"
    ring = _points(_get(area, "area_boundary", where, path), f"{where}.area_boundary", path, 3)
    if not np.array_equal(ring[0], ring[-1]):
        ring = np.concatenate([ring, ring[:1]])
    return _int_id(_get(area, "id", where, path), f"{where}.id", path), ring


def _crossing(key: str, crossing: Any, path: Path) -> tuple[int, np.ndarray]:
    """(id, polygon: edge1, then edge2 walked back so the corners go round)."""
    where = f"pedestrian_crossings.{key}"
    edge1 = _points(_get(crossing, "edge1", where, path), f"{where}.edge1", path, 2)
    edge2 = _points(_get(crossing, "edge2", where, path), f"{where}.edge2", path, 2)
    same_direction = np.dot(edge1[-1] - edge1[0], edge2[-1] - edge2[0]) >= 0
    polygon = np.concatenate([edge1, edge2[::-1] if same_direction else edge2])
    return _int_id(_get(crossing, "id", where, path), f"{where}.id", path), polygon


def _get(obj: Any, key: str, where: str, path: Path) -> Any:
    if not isinstance(obj, dict):
        raise SchemaError(f"is a {type(obj).__name__}, expected an object", path=path, field=where)
    if key not in obj:
        raise SchemaError("missing key", path=path, field=f"{where}.{key}")
    return obj[key]


def _int_id(value: Any, where: str, path: Path) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise SchemaError(f"{value!r} is not an integer id", path=path, field=where)
    try:
        return int(value)
    except ValueError:
        raise SchemaError(f"{value!r} is not an integer id", path=path, field=where) from None


def _lane_ids(seg: dict, key: str, where: str, path: Path) -> list[int]:
    value = _get(seg, key, where, path)
    if not isinstance(value, list):
        raise SchemaError(
            f"is a {type(value).__name__}, expected a list of lane ids", path=path, field=f"{where}.{key}"
        )
    return [_int_id(v, f"{where}.{key}", path) for v in value]


def _points(value: Any, where: str, path: Path, min_points: int) -> np.ndarray:
    """``[P, 2]`` x, y from a list of ``{"x", "y", "z"}`` objects (z is dropped: AV2 tracks are 2-D)."""
    if not isinstance(value, list) or len(value) < min_points:
        raise SchemaError(f"expected a list of at least {min_points} points", path=path, field=where)
    try:
        return np.array([(p["x"], p["y"]) for p in value], np.float64)
    except (KeyError, TypeError, ValueError, OverflowError):
        bad = next(
            (i for i, p in enumerate(value)
             if not isinstance(p, dict) or not all(isinstance(p.get(k), (int, float)) for k in ("x", "y"))),
            None,
        )
        raise SchemaError(
            "point lacks finite numeric x and y", path=path, field=where if bad is None else f"{where}[{bad}]"
        ) from None


def _shape_signature(line: np.ndarray) -> bytes:
    """Orientation-free key of a polyline at 1 cm, so a boundary shared by two lanes counts once."""
    cm = np.round(line * 100.0).astype(np.int64)
    return min(cm.tobytes(), cm[::-1].tobytes())


def _resample(line: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along ``line``."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    if arc[-1] == 0.0:
        return np.repeat(line[:1], n, axis=0)
    u = np.linspace(0.0, arc[-1], n)
    return np.stack([np.interp(u, arc, line[:, k]) for k in range(line.shape[1])], axis=1)


def _midline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The lane centre from its boundaries, for map files that carry no ``centerline``."""
    n = max(len(left), len(right))
    return 0.5 * (_resample(left, n) + _resample(right, n))
