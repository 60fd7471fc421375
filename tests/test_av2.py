"""The Argoverse 2 reader on the real sample scenario, and on corrupted copies of it."""

from __future__ import annotations

import json
import multiprocessing
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.data.av2 import (
    AV2_BOX_EXTENTS,
    AV2_OBJECT_TYPES,
    AV_INT_ID,
    av2_track_ids_to_int,
    find_av2_scenarios,
    read_av2,
    read_av2_map,
    read_av2_scenario,
)
from motionscale.data.scene import LaneType, MapFeatureType, RoadLineType
from motionscale.errors import DataError, ParseError, SchemaError

SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
PARQUET_NAME = f"scenario_{SCENARIO_ID}.parquet"
MAP_NAME = f"log_map_archive_{SCENARIO_ID}.json"


@pytest.fixture(scope="module")
def parquet_path(av2_scenario_dir: Path) -> Path:
    return av2_scenario_dir / PARQUET_NAME


@pytest.fixture(scope="module")
def map_path(av2_scenario_dir: Path) -> Path:
    return av2_scenario_dir / MAP_NAME


@pytest.fixture(scope="module")
def table(parquet_path: Path) -> pa.Table:
    return pq.read_table(parquet_path)


@pytest.fixture(scope="module")
def raw_map(map_path: Path) -> dict:
    return json.loads(map_path.read_text())


@pytest.fixture(scope="module")
def av2(parquet_path: Path):
    return read_av2(parquet_path)


def _write_table(table: pa.Table, folder: Path) -> Path:
    path = folder / PARQUET_NAME
    pq.write_table(table, path)
    return path


def _replace(table: pa.Table, name: str, values: list) -> pa.Table:
    return table.set_column(table.column_names.index(name), name, pa.array(values))


def _assert_located(exc: DataError, path: Path, field: str | None, row: int | None = None) -> None:
    assert exc.path == str(path)
    assert str(path) in str(exc)
    assert exc.field == field
    if row is not None:
        assert f"row {row}:" in exc.message


# --------------------------------------------------------------------------- tracks


def test_tracks_shape_current_and_sdc(av2, table: pa.Table) -> None:
    scene = av2.scene
    assert scene.scenario_id == SCENARIO_ID
    assert scene.source == "av2"
    assert (scene.num_tracks, scene.num_steps) == (58, 110)
    assert scene.current_index == 49
    assert av2.track_ids[scene.sdc_index] == "AV"
    assert scene.tracks.ids[scene.sdc_index] == AV_INT_ID
    assert int(scene.tracks.valid.sum()) == table.num_rows == 2434
    assert av2.city == "austin"
    assert av2.map_path.name == MAP_NAME


def test_tracks_to_predict_focal_first_then_scored(av2, table: pa.Table) -> None:
    scene = av2.scene
    assert av2.focal_track_id == "138951"
    assert [av2.track_ids[i] for i in scene.tracks_to_predict] == ["138951", "139344"]
    assert list(av2.object_categories[scene.tracks_to_predict]) == [3, 2]
    scored = set(pc.unique(table.filter(pc.equal(table["object_category"], 2))["track_id"]).to_pylist())
    assert scored == {"139344"}


def test_object_types_match_parquet(av2, table: pa.Table) -> None:
    first = table.group_by("track_id").aggregate([("object_type", "min"), ("object_type", "max")]).to_pydict()
    assert first["object_type_min"] == first["object_type_max"]
    by_id = dict(zip(first["track_id"], first["object_type_min"]))
    assert len(by_id) == 58
    assert [by_id[t] for t in av2.track_ids] == list(av2.av2_object_types)
    expected = {"vehicle": 0, "pedestrian": 0, "cyclist": 0, "other": 0}
    for av2_type in by_id.values():
        expected[AV2_OBJECT_TYPES[av2_type].name.lower()] += 1
    counts = av2.scene.object_type_counts()
    assert {k: counts[k] for k in expected} == expected == {"vehicle": 32, "pedestrian": 12, "cyclist": 0, "other": 14}
    assert counts["unset"] == 0


@pytest.mark.parametrize("row", [0, 1, 777, 1500, 2433])
def test_state_equals_parquet_rows(av2, table: pa.Table, row: int) -> None:
    values = table.slice(row, 1).to_pylist()[0]
    a = av2.track_ids.index(values["track_id"])
    t = values["timestep"]
    tracks = av2.scene.tracks
    assert tracks.valid[a, t]
    fields = ("x", "y", "heading", "vx", "vy")
    got = {name: tracks.field(name)[a, t] for name in fields}
    assert got == {"x": values["position_x"], "y": values["position_y"], "heading": values["heading"],
                   "vx": values["velocity_x"], "vy": values["velocity_y"]}
    assert tracks.field("z")[a, t] == 0.0
    assert tuple(tracks.state[a, t, 3:6]) == AV2_BOX_EXTENTS[values["object_type"]]


def test_invalid_steps_are_zero(av2) -> None:
    tracks = av2.scene.tracks
    assert not tracks.valid.all()
    assert np.all(tracks.state[~tracks.valid] == 0.0)


def test_box_extents_override(parquet_path: Path) -> None:
    scene = read_av2_scenario(parquet_path, box_extents={"vehicle": (5.0, 2.1, 1.5)})
    sdc = scene.tracks.state[scene.sdc_index]
    assert np.all(sdc[scene.tracks.valid[scene.sdc_index], 3:6] == (5.0, 2.1, 1.5))


def test_timestamps_from_nanoseconds(av2, table: pa.Table) -> None:
    start, end = table["start_timestamp"][0].as_py(), table["end_timestamp"][0].as_py()
    ts = av2.scene.timestamps
    assert ts[0] == pytest.approx(start * 1e-9, abs=1e-6)
    assert ts[-1] == pytest.approx(end * 1e-9, abs=1e-6)
    np.testing.assert_allclose(np.diff(ts), 0.1, atol=1e-6)


def test_optional_columns_fall_back(table: pa.Table, tmp_path: Path) -> None:
    reduced = table.drop_columns(["start_timestamp", "end_timestamp", "num_timestamps", "scenario_id",
                                  "focal_track_id", "city"])
    out = read_av2(_write_table(reduced, tmp_path), map_json=False)
    np.testing.assert_array_equal(out.scene.timestamps, 0.1 * np.arange(110))
    assert out.scene.scenario_id == SCENARIO_ID
    assert out.focal_track_id == "138951"
    assert out.city == ""
    assert out.scene.num_steps == 110


def test_track_ids_numeric_kept_and_av_reserved(av2) -> None:
    ids = av2.scene.tracks.ids
    for i, tid in enumerate(av2.track_ids):
        assert ids[i] == (AV_INT_ID if tid == "AV" else int(tid))


def test_hashed_track_ids_are_stable_and_distinct() -> None:
    ids = av2_track_ids_to_int(["AV", "12", "007", "ped-3", "ped-3x", "99999999999"])
    assert ids[0] == AV_INT_ID and ids[1] == 12
    hashed = ids[2:]
    assert np.all((hashed >= 2**30) & (hashed < AV_INT_ID))
    assert len(set(ids.tolist())) == 6
    np.testing.assert_array_equal(av2_track_ids_to_int(["ped-3x", "007"]), [ids[4], ids[2]])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.text(min_size=1, max_size=6), st.integers(0, 2**32).map(str)), unique=True, max_size=40),
       st.randoms())
def test_track_id_mapping_unique_int32_and_order_free(track_ids: list[str], rnd) -> None:
    ids = av2_track_ids_to_int(track_ids)
    assert len(set(ids.tolist())) == len(track_ids)
    assert np.all((ids >= 0) & (ids <= 2**31 - 1))
    perm = list(range(len(track_ids)))
    rnd.shuffle(perm)
    np.testing.assert_array_equal(av2_track_ids_to_int([track_ids[i] for i in perm]), ids[perm])


def test_scene_reads_in_a_process_pool(parquet_path: Path, av2) -> None:
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("fork")) as pool:
        scenes = list(pool.map(read_av2_scenario, [parquet_path, parquet_path]))
    for scene in scenes:
        np.testing.assert_array_equal(scene.tracks.state, av2.scene.tracks.state)
        np.testing.assert_array_equal(scene.map_features.points, av2.scene.map_features.points)


# --------------------------------------------------------------------------- map


def test_map_feature_counts(av2) -> None:
    mf = av2.scene.map_features
    assert mf.counts_by_type() == {"lane": 71, "road_line": 37, "road_edge": 2, "stop_sign": 0,
                                   "crosswalk": 6, "speed_bump": 0, "driveway": 0}
    assert len(set(mf.ids.tolist())) == mf.num_features
    assert np.all(mf.points[:, 2] == 0.0)
    assert av2.scene.traffic_lights.num_rows == 0


def test_lanes_keep_av2_ids_types_and_links(av2, raw_map: dict) -> None:
    mf = av2.scene.map_features
    lanes = np.flatnonzero(mf.types == MapFeatureType.LANE)
    segments = raw_map["lane_segments"]
    assert sorted(mf.ids[lanes].tolist()) == sorted(int(k) for k in segments)
    lane_ids = set(mf.ids[lanes].tolist())
    n_links = 0
    for i in lanes:
        seg = segments[str(mf.ids[i])]
        entry, exit_ = mf.lane_list("entry_lanes", i).tolist(), mf.lane_list("exit_lanes", i).tolist()
        assert entry == [p for p in seg["predecessors"] if p in lane_ids]
        assert exit_ == [s for s in seg["successors"] if s in lane_ids]
        n_links += len(entry) + len(exit_)
        assert mf.interpolating[i] == seg["is_intersection"]
        assert mf.subtypes[i] == (LaneType.BIKE_LANE if seg["lane_type"] == "BIKE" else LaneType.SURFACE_STREET)
        np.testing.assert_array_equal(mf.polyline(i)[:, :2], [[p["x"], p["y"]] for p in seg["centerline"]])
    assert n_links == 88 + 87 - 9 - 8
    assert int(mf.interpolating.sum()) == 32


def _signature(line: np.ndarray) -> tuple:
    cm = tuple(map(tuple, np.round(np.asarray(line)[:, :2] * 100).astype(int).tolist()))
    return min(cm, cm[::-1])


def test_road_lines_are_painted_boundaries_without_duplicates(av2, raw_map: dict) -> None:
    mf = av2.scene.map_features
    lines = np.flatnonzero(mf.types == MapFeatureType.ROAD_LINE)
    by_shape = {_signature(mf.polyline(i)): int(mf.subtypes[i]) for i in lines}
    assert len(by_shape) == lines.size
    painted = {}
    for seg in raw_map["lane_segments"].values():
        for side in ("left", "right"):
            mark = seg[f"{side}_lane_mark_type"]
            if mark != "NONE":
                painted[_signature([[p["x"], p["y"]] for p in seg[f"{side}_lane_boundary"]])] = mark
    names = {
        "DASHED_WHITE": RoadLineType.BROKEN_SINGLE_WHITE, "SOLID_WHITE": RoadLineType.SOLID_SINGLE_WHITE,
        "DASHED_YELLOW": RoadLineType.BROKEN_SINGLE_YELLOW, "DOUBLE_SOLID_YELLOW": RoadLineType.SOLID_DOUBLE_YELLOW,
    }
    assert by_shape == {shape: int(names[mark]) for shape, mark in painted.items()}
    assert min(mf.ids[lines]) > max(mf.ids[mf.types != MapFeatureType.ROAD_LINE])


def test_road_edges_and_crosswalks(av2, raw_map: dict) -> None:
    mf = av2.scene.map_features
    for i in np.flatnonzero(mf.types == MapFeatureType.ROAD_EDGE):
        ring = mf.polyline(i)
        area = raw_map["drivable_areas"][str(mf.ids[i])]["area_boundary"]
        assert len(ring) == len(area) + 1
        np.testing.assert_array_equal(ring[0], ring[-1])
    for i in np.flatnonzero(mf.types == MapFeatureType.CROSSWALK):
        crossing = raw_map["pedestrian_crossings"][str(mf.ids[i])]
        corners = [[p["x"], p["y"]] for p in crossing["edge1"] + crossing["edge2"][::-1]]
        np.testing.assert_array_equal(mf.polyline(i)[:, :2], corners)


def test_centerline_derived_from_boundaries_when_absent(raw_map: dict, tmp_path: Path) -> None:
    stripped = json.loads(json.dumps(raw_map))
    for seg in stripped["lane_segments"].values():
        del seg["centerline"]
    path = tmp_path / MAP_NAME
    path.write_text(json.dumps(stripped))
    mf = read_av2_map(path)
    for i in np.flatnonzero(mf.types == MapFeatureType.LANE):
        given = np.array([[p["x"], p["y"]] for p in raw_map["lane_segments"][str(mf.ids[i])]["centerline"]])
        mid = mf.polyline(i)[:, :2]
        a, d = mid[:-1], np.diff(mid, axis=0)
        t = np.clip(((given[:, None] - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0, 1)
        gap = np.linalg.norm(given[:, None] - (a + t[..., None] * d), axis=-1).min(axis=1)
        assert gap.max() < 0.2


def test_map_json_false_and_explicit_path(parquet_path: Path, map_path: Path, tmp_path: Path) -> None:
    assert read_av2_scenario(parquet_path, map_json=False).map_features.num_features == 0
    lone = tmp_path / "elsewhere"
    lone.mkdir()
    shutil.copy(parquet_path, lone / PARQUET_NAME)
    with pytest.raises(DataError) as info:
        read_av2_scenario(lone / PARQUET_NAME)
    assert info.value.path == str(lone / MAP_NAME) and "map_json=False" in str(info.value)
    assert read_av2_scenario(lone / PARQUET_NAME, map_json=map_path).map_features.num_features == 116


def test_find_av2_scenarios(parquet_path: Path, tmp_path: Path) -> None:
    expected = []
    for split, sid in (("val", "b"), ("train", "a"), ("train", "c")):
        folder = tmp_path / split / sid
        folder.mkdir(parents=True)
        shutil.copy(parquet_path, folder / f"scenario_{sid}.parquet")
        (folder / f"log_map_archive_{sid}.json").write_text("{}")
        expected.append(folder / f"scenario_{sid}.parquet")
    assert find_av2_scenarios(tmp_path) == sorted(expected)
    with pytest.raises(DataError) as info:
        find_av2_scenarios(tmp_path / "missing")
    assert info.value.path == str(tmp_path / "missing")


# --------------------------------------------------------------------------- bad tracks


def test_missing_parquet(tmp_path: Path) -> None:
    with pytest.raises(DataError) as info:
        read_av2_scenario(tmp_path / PARQUET_NAME)
    _assert_located(info.value, tmp_path / PARQUET_NAME, None)


def test_not_a_parquet(tmp_path: Path) -> None:
    path = tmp_path / PARQUET_NAME
    path.write_bytes(b"PAR1 but not really" * 10)
    with pytest.raises(ParseError) as info:
        read_av2_scenario(path)
    _assert_located(info.value, path, None)


@pytest.mark.parametrize("column", ["observed", "track_id", "timestep", "position_x", "velocity_y", "object_category"])
def test_missing_column(table: pa.Table, tmp_path: Path, column: str) -> None:
    path = _write_table(table.drop_columns([column]), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, column)


def test_timestep_outside_range(table: pa.Table, tmp_path: Path) -> None:
    steps = table["timestep"].to_pylist()
    steps[321] = 110
    path = _write_table(_replace(table, "timestep", steps), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, "timestep", row=321)


def test_duplicate_track_step(table: pa.Table, tmp_path: Path) -> None:
    path = _write_table(pa.concat_tables([table, table.slice(1000, 1)]), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, "timestep", row=table.num_rows)


def test_wrong_column_type(table: pa.Table, tmp_path: Path) -> None:
    path = _write_table(_replace(table, "position_x", ["east"] * table.num_rows), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, "position_x")


@pytest.mark.parametrize(("column", "value"), [("heading", None), ("position_y", float("nan"))])
def test_null_or_non_finite_value(table: pa.Table, tmp_path: Path, column: str, value) -> None:
    values = table[column].to_pylist()
    values[42] = value
    path = _write_table(_replace(table, column, values), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, column, row=42)


def test_unknown_object_type(table: pa.Table, tmp_path: Path) -> None:
    values = table["object_type"].to_pylist()
    values[500] = "hovercraft"
    path = _write_table(_replace(table, "object_type", values), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, "object_type", row=500)
    assert "hovercraft" in info.value.message


def test_object_type_changes_within_a_track(table: pa.Table, tmp_path: Path) -> None:
    values = table["object_type"].to_pylist()
    row = table["track_id"].to_pylist().index("AV") + 5
    values[row] = "bus"
    path = _write_table(_replace(table, "object_type", values), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, "object_type", row=row)


def test_observed_flag_inconsistent(table: pa.Table, tmp_path: Path) -> None:
    observed = table["observed"].to_pylist()
    row = table["timestep"].to_pylist().index(10)
    observed[row] = False
    path = _write_table(_replace(table, "observed", observed), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, "observed", row=row)


def test_scenario_column_not_constant(table: pa.Table, tmp_path: Path) -> None:
    values = table["scenario_id"].to_pylist()
    values[7] = "another-scenario"
    path = _write_table(_replace(table, "scenario_id", values), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, "scenario_id", row=7)


def test_focal_track_without_rows(table: pa.Table, tmp_path: Path) -> None:
    path = _write_table(_replace(table, "focal_track_id", ["424242"] * table.num_rows), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, "focal_track_id")


def test_absurd_step_count(table: pa.Table, tmp_path: Path) -> None:
    path = _write_table(_replace(table, "num_timestamps", [10**9] * table.num_rows), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, "num_timestamps")


def test_timestamps_not_10hz(table: pa.Table, tmp_path: Path) -> None:
    start = table["start_timestamp"][0].as_py()
    path = _write_table(_replace(table, "end_timestamp", [start + 5.45e9] * table.num_rows), tmp_path)
    with pytest.raises(SchemaError) as info:
        read_av2_scenario(path, map_json=False)
    _assert_located(info.value, path, "end_timestamp")


# --------------------------------------------------------------------------- bad maps


def _write_map(folder: Path, content: str | dict) -> Path:
    path = folder / MAP_NAME
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


def test_truncated_map_json(parquet_path: Path, map_path: Path, tmp_path: Path) -> None:
    text = map_path.read_text()
    bad = _write_map(tmp_path, text[: len(text) // 2])
    with pytest.raises(ParseError) as info:
        read_av2_scenario(parquet_path, map_json=bad)
    _assert_located(info.value, bad, None)
    assert "line 1 column" in info.value.message


def test_missing_map_file(tmp_path: Path) -> None:
    with pytest.raises(DataError) as info:
        read_av2_map(tmp_path / MAP_NAME)
    _assert_located(info.value, tmp_path / MAP_NAME, None)


@pytest.mark.parametrize("key", ["lane_segments", "drivable_areas", "pedestrian_crossings"])
def test_map_missing_top_level_key(raw_map: dict, tmp_path: Path, key: str) -> None:
    path = _write_map(tmp_path, {k: v for k, v in raw_map.items() if k != key})
    with pytest.raises(SchemaError) as info:
        read_av2_map(path)
    _assert_located(info.value, path, key)


def _edited_map(raw_map: dict, section: str, edit) -> tuple[dict, str]:
    data = json.loads(json.dumps(raw_map))
    key = next(iter(data[section]))
    edit(data[section][key])
    return data, key


@pytest.mark.parametrize(("section", "edit", "field", "exc_type"), [
    ("lane_segments", lambda s: s.pop("successors"), "successors", SchemaError),
    ("lane_segments", lambda s: s.pop("right_lane_boundary"), "right_lane_boundary", SchemaError),
    ("lane_segments", lambda s: s.update(lane_type="HOVERLANE"), "lane_type", SchemaError),
    ("lane_segments", lambda s: s.update(left_lane_mark_type="PLAID"), "left_lane_mark_type", SchemaError),
    ("lane_segments", lambda s: s["centerline"][1].pop("y"), "centerline[1]", SchemaError),
    ("lane_segments", lambda s: s.update(predecessors="205119219"), "predecessors", SchemaError),
    ("lane_segments", lambda s: s.update(is_intersection="no"), "is_intersection", SchemaError),
    ("drivable_areas", lambda a: a.update(area_boundary=a["area_boundary"][:2]), "area_boundary", SchemaError),
    ("pedestrian_crossings", lambda c: c.pop("edge2"), "edge2", SchemaError),
    ("pedestrian_crossings", lambda c: c.update(id="zebra"), "id", SchemaError),
])
def test_map_bad_entries(raw_map: dict, tmp_path: Path, section, edit, field, exc_type) -> None:
    data, key = _edited_map(raw_map, section, edit)
    path = _write_map(tmp_path, data)
    with pytest.raises(exc_type) as info:
        read_av2_map(path)
    _assert_located(info.value, path, f"{section}.{key}.{field}")


def test_map_duplicate_feature_ids(raw_map: dict, tmp_path: Path) -> None:
    lane_id = next(iter(raw_map["lane_segments"]))
    data, _ = _edited_map(raw_map, "pedestrian_crossings", lambda c: c.update(id=int(lane_id)))
    path = _write_map(tmp_path, data)
    with pytest.raises(SchemaError) as info:
        read_av2_map(path)
    _assert_located(info.value, path, "id")
    assert lane_id in info.value.message
