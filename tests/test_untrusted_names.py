"""Names and numbers that come from data or options: scenario ids that are paths never write outside
the output folder, names in manifests never point elsewhere, JSON outputs are strict (``null``,
never ``NaN``), runs listed twice and invalid numeric options are refused (docs/security.md)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

from motionscale import cli
from motionscale.errors import DataError
from motionscale.io import PLAIN_NAME, dumps, plain_name, safe_name, write_json

HOSTILE = ["..", ".", "../../escaped", "/abs/escaped", "a/b", "a\\b", "", "nul\x00id", "/../../escaped_deep",
           ".lock", "x" * 300]
"""Scenario / run ids a crafted file may hold: parent and current folder, relative and absolute
paths, separators of both kinds, empty, a NUL, a hidden (lock) file name, a name too long for a file."""

EVALUATE = "motionscale.evaluate.commands"


def _strict(text: str):
    """``json.loads`` that refuses NaN and infinities, as most JSON parsers do."""
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def _files_outside(root: Path, *allowed: Path) -> list[Path]:
    """Every file under ``root`` that is in none of the ``allowed`` folders."""
    found = []
    for folder, _, names in os.walk(root):
        for name in names:
            path = Path(folder, name)
            if not any(path.is_relative_to(a) for a in allowed):
                found.append(path)
    return found


# --------------------------------------------------------------------------- the rule


@pytest.mark.parametrize("text", HOSTILE)
def test_safe_name_is_one_file_name_inside_its_folder(tmp_path, text):
    name = safe_name(text)
    assert PLAIN_NAME.fullmatch(name) and name == safe_name(text)
    assert (tmp_path / name).resolve().parent == tmp_path.resolve()


def test_safe_name_keeps_plain_ids_and_keeps_distinct_ids_distinct():
    for plain in ("637f20cafde22ff8", "run-3_b.v2", "0a1b2c3d-4e5f-6789-abcd-ef0123456789"):
        assert safe_name(plain) == plain
    assert safe_name("a/b").startswith("a_b-")
    mapped = [safe_name(t) for t in HOSTILE + ["a_b", "a:b", "a b"]]
    assert len(set(mapped)) == len(mapped)


@pytest.mark.parametrize("text", HOSTILE + [None, 7])
def test_plain_name_refuses_what_is_no_plain_name_naming_it(text):
    with pytest.raises(DataError) as caught:
        plain_name(text, "run id", path="plan.json")
    message = str(caught.value)
    assert message.startswith("plan.json: run id ") and repr(text) in message and "\n" not in message
    assert plain_name("903a2bb6ab61", "run id") == "903a2bb6ab61"


# --------------------------------------------------------------------------- scenario ids on the CLI


@pytest.fixture(scope="module")
def hostile_scenes(tmp_path_factory, womd_scenario_path):
    """``(file, ids, escaped)``: one WOMD record per hostile id (the real scene 637f20cafde22ff8
    under that id), its absolute ones pointing into the folder ``escaped``, which must stay absent
    (so that old code writes nothing outside the test's folders)."""
    from motionscale.data.sources import read_scenes, write_scenes

    [scene] = list(read_scenes([womd_scenario_path]))
    root = tmp_path_factory.mktemp("hostile")
    escaped = root / "escaped"
    ids = ["..", "../../escaped", "a/b", "a\\b", "", "nul\x00id", f"{escaped}/../escaped/abs"]
    path = root / "data" / "hostile.tfrecord"
    write_scenes(path, [dataclasses.replace(scene, scenario_id=i) for i in ids])
    assert [s.scenario_id for s in read_scenes([path])] == ids
    return path, ids, escaped


def test_evaluate_plots_of_hostile_scenario_ids_stay_in_the_plots_folder(tmp_path, hostile_scenes, monkeypatch,
                                                                         capsys):
    if EVALUATE not in cli.COMMAND_GROUPS:
        monkeypatch.setattr(cli, "COMMAND_GROUPS", cli.COMMAND_GROUPS + (EVALUATE,))
    data, ids, escaped = hostile_scenes
    monkeypatch.chdir(tmp_path)
    plots = tmp_path / "a" / "b" / "plots"
    code = cli.main(["evaluate", "--baseline", "constant-velocity", "--data", str(data), "--plots", str(plots),
                     "--plot-examples", str(len(ids)), "--no-progress", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    written = _strict(out)["plots"]
    assert len(written) == len(ids) and all(Path(p).parent == plots for p in written)
    assert sorted(p.name for p in plots.iterdir()) == sorted(Path(p).name for p in written)
    assert _files_outside(tmp_path, plots) == [] and not escaped.exists()


def test_sim_run_pictures_of_hostile_scenario_ids_stay_in_render(tmp_path, hostile_scenes, monkeypatch, capsys):
    data, ids, escaped = hostile_scenes
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "a" / "b" / "sim"
    code = cli.main(["sim", "run", "--planner", "constant-velocity", "--data", str(data), "--out", str(out),
                     "--seconds", "0.5", "--gif", str(len(ids)), "--no-progress", "--json"])
    stdout, err = capsys.readouterr()
    assert code == 0, err
    assert _strict(stdout)["scenarios"] == len(ids)
    render = sorted(p.name for p in (out / "render").iterdir())
    assert len(render) == 2 * len(ids)  # a GIF and a key-frame strip each, none overwritten
    assert _files_outside(tmp_path, out) == [] and not escaped.exists()
    _strict((out / "summary.json").read_text())


# --------------------------------------------------------------------------- names in files


def test_a_shard_manifest_cannot_name_a_file_outside_the_shards(tmp_path):
    from motionscale.shards.store import ShardSet

    for name in ("../../secret.npy", "/etc/passwd", ""):
        with pytest.raises(DataError, match="shard file"):
            ShardSet(tmp_path, {"shards": [{"file": name, "count": 1}]}, {})


def test_an_av2_scenario_id_cannot_point_its_map_outside_the_folder(tmp_path, av2_scenario_dir):
    """The map is found by the parquet's own scenario id: a crafted id that climbs out of the
    folder is refused, not followed."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from motionscale.data.av2 import read_av2

    [parquet] = sorted(av2_scenario_dir.glob("*.parquet"))
    [map_json] = sorted(av2_scenario_dir.glob("log_map_archive_*.json"))
    table = pq.read_table(parquet)
    hostile = "/../../outside/map"
    column = pa.array([hostile] * len(table), type=table.schema.field("scenario_id").type)
    folder = tmp_path / "data" / "scenes"
    (folder / "log_map_archive_").mkdir(parents=True)
    pq.write_table(table.set_column(table.schema.get_field_index("scenario_id"), "scenario_id", column),
                   folder / "scenario.parquet")
    (tmp_path / "data" / "outside").mkdir()
    (tmp_path / "data" / "outside" / "map.json").write_bytes(map_json.read_bytes())
    with pytest.raises(DataError, match="scenario id"):
        read_av2(folder / "scenario.parquet")


# --------------------------------------------------------------------------- strict JSON


def test_json_outputs_write_null_for_nan_and_never_the_literal():
    value = {"loss_cyclist": float("nan"), "far": float("inf"), "numbers": np.array([1.0, np.nan]),
             "one": np.float32(2.5), "flag": np.bool_(True), "pair": (1, -np.inf)}
    assert _strict(dumps(value)) == {"loss_cyclist": None, "far": None, "numbers": [1.0, None], "one": 2.5,
                                     "flag": True, "pair": [1, None]}


def test_write_json_is_strict(tmp_path):
    write_json(tmp_path / "s.json", {"val_loss_cyclist": float("nan")})
    assert _strict((tmp_path / "s.json").read_text()) == {"val_loss_cyclist": None}


@pytest.fixture(scope="module")
def car_run(tmp_path_factory) -> Path:
    """A 2-step run on SUMO shards, which hold no cyclist: its cyclist losses have no value."""
    root = tmp_path_factory.mktemp("cars")
    for command in (["data", "synth", "--out", root / "D", "--scenarios", 4, "--seed", 1, "--segment-seconds", 9.1,
                     "--quiet"],
                    ["data", "prepare", root / "D", "--preset", "womd", "--out", root / "S", "--val-fraction", 0.5,
                     "--no-progress"],
                    ["train", "--data", root / "S", "--layers", 1, "--width", 16, "--batch", 2, "--budget-flops",
                     1e15, "--max-steps", 2, "--out", root / "R", "--quiet"]):
        assert cli.main([str(c) for c in command]) == 0
    return root / "R"


def test_a_run_without_cyclists_writes_strict_json(car_run, capsys):
    summary = _strict((car_run / "summary.json").read_text())
    assert summary["val_loss_cyclist"] is None and summary["val_loss"] > 0


def test_fit_collect_refuses_a_run_given_twice(car_run, tmp_path, capsys, monkeypatch):
    assert cli.main(["fit", "collect", str(car_run), "--out", str(tmp_path / "one.csv")]) == 0
    monkeypatch.chdir(car_run.parent)
    for twice in ([str(car_run), str(car_run)], [str(car_run), "R"], [str(car_run), f"{car_run}/."]):
        capsys.readouterr()
        assert cli.main(["fit", "collect", *twice, "--out", str(tmp_path / "two.csv")]) == 2
        err = capsys.readouterr().err
        assert "given twice" in err and err.count("\n") == 1
    assert not (tmp_path / "two.csv").exists()


# --------------------------------------------------------------------------- runs tables and fit options


@pytest.fixture(scope="module")
def runs_csv(tmp_path_factory) -> Path:
    from motionscale.scaling.synthetic import ChinchillaLaw, isoflop_runs
    from motionscale.scaling.table import write_runs_csv

    path = tmp_path_factory.mktemp("runs") / "runs.csv"
    write_runs_csv(path, isoflop_runs(ChinchillaLaw(), np.geomspace(1e14, 1e18, 5), rng=np.random.default_rng(2)))
    return path


def _fit(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main(["fit", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("named", [False, True])
def test_a_runs_table_with_every_row_twice_is_refused(runs_csv, tmp_path, capsys, named):
    """Doubling every row halves no error bar: the table is refused, naming the rows (and the run)."""
    lines = runs_csv.read_text().splitlines()
    header, rows = lines[0], lines[1:]
    if named:
        header, rows = "run," + header, [f"runs/r{i},{row}" for i, row in enumerate(rows)]
    once, twice = tmp_path / "once.csv", tmp_path / "twice.csv"
    once.write_text("\n".join([header, *rows]) + "\n")
    twice.write_text("\n".join([header, *rows, *rows]) + "\n")
    code, out, _ = _fit(capsys, "isoflop", once, "--json")
    assert code == 0 and _strict(out)["power_law"]["exponent_sigma"] > 0
    code, _, err = _fit(capsys, "isoflop", twice, "--json")
    assert code == 2 and err.count("\n") == 1
    assert f"rows 1 and {len(rows) + 1}" in err and ("'runs/r0'" in err) == named


@pytest.mark.parametrize("option,value", [("--rtol", "nan"), ("--rtol", "-1"), ("--rtol", "0"), ("--rtol", "inf"),
                                          ("--curvature-sigmas", "nan"), ("--curvature-sigmas", "-1")])
def test_fit_isoflop_refuses_invalid_numbers(runs_csv, capsys, option, value):
    code, out, err = _fit(capsys, "isoflop", runs_csv, option, value)
    assert code == 2 and out == "" and err.count("\n") == 1 and option.lstrip("-").replace("-", "_") in err


def test_fit_isoloss_refuses_a_nan_level(runs_csv, capsys):
    code, _, err = _fit(capsys, "isoloss", runs_csv, runs_csv, "--x", "examples", "--levels", "nan")
    assert code == 2 and "[nan]" in err and err.count("\n") == 1


def test_a_sharded_name_of_zero_shards_is_refused(tmp_path, capsys):
    assert cli.main(["data", "inspect", str(tmp_path / "NAME@0")]) == 2
    err = capsys.readouterr().err
    assert "NAME@0" in err and "at least one shard" in err and err.count("\n") == 1
