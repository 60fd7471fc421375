"""The study folder object (`study.folder.StudyFolder`) on a real small study folder (a tiny study's
`spec.toml`, `plan.json` and run records, kept in tests/data/study_folder/tiny), and the outputs
of `study collect` and `study report` on it against the ones the code gave before the folder
object, the split of the report and the budget kept as a float (tests/data/study_folder/expected)."""

from __future__ import annotations

import ast
import csv
import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from motionscale.cli import main
from motionscale.errors import ConfigError
from motionscale.scaling.table import RunsTable, read_runs
from motionscale.study.collect import collect_study
from motionscale.study.fits import band_budgets
from motionscale.study.folder import StudyFolder
from motionscale.study.report import write_report
from motionscale.study.spec import build_spec, load_spec

DATA = Path(__file__).parent / "data" / "study_folder"
EXPECTED = DATA / "expected"
RUN_IDS = ("903a2bb6ab61", "179f87fa3499", "2dd9de06843f")
"""The tiny study's runs in plan order."""


@pytest.fixture
def tiny(tmp_path) -> StudyFolder:
    """A copy of the tiny study's folder (3 finished runs of one budget)."""
    shutil.copytree(DATA / "tiny", tmp_path / "tiny")
    return StudyFolder(tmp_path / "tiny")


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def _same_table_but_run_dir(folder: StudyFolder, expected: Path) -> None:
    rows, before = _rows(folder.runs_csv), _rows(expected)
    assert [r["run_dir"] for r in rows] == [str(folder.run(r["id"]).root) for r in rows]
    assert [{k: v for k, v in r.items() if k != "run_dir"} for r in rows] == \
           [{k: v for k, v in r.items() if k != "run_dir"} for r in before]


def test_folder_gives_the_recorded_spec_plan_states_and_run_files(tiny):
    assert tiny.spec() == load_spec(DATA / "tiny" / "spec.toml")
    plan = tiny.plan()
    recorded = json.loads((DATA / "tiny" / "plan.json").read_text())["runs"]
    assert tuple(r.id for r in plan) == RUN_IDS and [r.to_dict() for r in plan] == recorded
    assert tiny.current_plan(tiny.spec()) == plan  # no widenings: the spec plans the same runs
    assert tiny.run_states(plan) == dict.fromkeys(RUN_IDS, "done")
    paths = tiny.run(RUN_IDS[0])
    assert paths.root == tiny.root / "runs" / RUN_IDS[0] and paths.summary.exists() and paths.job.exists()
    assert (tiny.inference, tiny.transfer, tiny.ablations, tiny.closedloop) == tuple(
        tiny.root / name for name in ("inference", "transfer", "ablations", "closedloop"))


def test_run_states_from_the_run_folders(tiny):
    run = tiny.plan()[0]
    paths = tiny.run(run.id)
    assert tiny.run_state(replace(run, open_loop=True)) == "partial"  # evaluation.json missing
    paths.evaluation.write_text("{}")
    assert tiny.run_state(replace(run, open_loop=True)) == "done"
    paths.summary.unlink()
    assert tiny.run_state(run) == "pending"
    paths.checkpoint.write_bytes(b"")
    assert tiny.run_state(run) == "partial"
    paths.error.write_text(json.dumps({"error": "RuntimeError: boom"}))
    assert tiny.run_state(run) == "failed"


def test_collect_writes_the_table_it_wrote_before(tiny, capsys):
    assert main(["study", "collect", str(tiny.root)]) == 0
    assert capsys.readouterr().out == f"3 runs: {tiny.runs_csv}, {tiny.runs_parquet}\n"
    _same_table_but_run_dir(tiny, EXPECTED / "tiny_runs.csv")
    parquet, before = read_runs(tiny.runs_parquet).raw, read_runs(EXPECTED / "tiny_runs.parquet").raw
    assert parquet.pop("run_dir") == [str(tiny.run(i).root) for i in RUN_IDS]
    before.pop("run_dir")
    assert parquet == before
    assert tiny.runs_table().raw == read_runs(tiny.runs_csv).raw


def test_collect_of_failed_and_partial_runs(tiny):
    failed, partial = tiny.run("179f87fa3499"), tiny.run("2dd9de06843f")
    failed.error.write_text(json.dumps({"error": "RuntimeError: boom", "traceback": "", "time": 0}))
    partial.summary.unlink()
    partial.checkpoint.write_bytes(b"")
    assert collect_study(tiny) == {"csv": str(tiny.runs_csv), "parquet": str(tiny.runs_parquet), "rows": 3}
    _same_table_but_run_dir(tiny, EXPECTED / "states_runs.csv")
    assert [r["status"] for r in _rows(tiny.runs_csv)] == ["done", "failed", "partial"]


def test_bind_records_the_spec_and_refuses_another_naming_its_fields(tmp_path, capsys):
    spec = load_spec(DATA / "tiny" / "spec.toml")
    folder = StudyFolder(tmp_path / "study")
    folder.bind(spec)
    assert load_spec(folder.spec_file) == spec
    folder.bind(spec)
    folder.bind(replace(spec, name="renamed"))  # the name is not part of what a study computes
    other = build_spec({**spec.to_dict(), "recipe": {**spec.to_dict()["recipe"], "peak_lr": 1e-3, "batch": 8}})
    with pytest.raises(ConfigError, match=r"differing: recipe\.batch, recipe\.peak_lr\)"):
        folder.bind(other)
    assert load_spec(folder.spec_file) == spec
    path = tmp_path / "other.toml"
    path.write_text(other.to_toml())
    assert main(["study", "run", str(path), "--out", str(folder.root), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "recipe.peak_lr" in err[0] and str(folder.spec_file) in err[0]


def test_missing_records_are_refused_by_name(tmp_path):
    folder = StudyFolder(tmp_path)
    for read, name in ((folder.spec, "spec.toml"), (folder.plan, "plan.json"), (folder.runs_table, "runs.csv")):
        with pytest.raises(ConfigError, match=name):
            read()
    assert folder.widenings() == {}


def _fits(folder: StudyFolder, **options) -> dict:
    return json.loads(Path(write_report(folder, **options)["fits"]).read_text())


def test_report_fits_equal_the_ones_before(tiny):
    """(The synthetic study's fits are compared in test_study.py, on its report.)"""
    assert _fits(tiny, bootstrap=20) == json.loads((EXPECTED / "tiny_fits.json").read_text())
    assert (tiny.report / "report.html").exists() and tiny.runs_csv.exists()  # collected on the way


def test_report_budgets_are_the_planned_floats(tmp_path):
    """A study's runs table names each band by its budget (``band``) and holds it as a number
    (``budget_flops``): the fits give each band that budget, not its runs' mean compute."""
    folder = StudyFolder(tmp_path)
    shutil.copy(DATA / "budgets" / "runs.csv", folder.runs_csv)
    fits = _fits(folder, bootstrap=4, formats=("png",))
    assert fits == json.loads((EXPECTED / "budgets_fits.json").read_text())
    assert [b["budget"] for b in fits["bands"]] == [1e18, 1e19, 1e20, 1e21]
    assert [b["budget"] for b in fits["open_loop"]["min_ade"]["bands"]] == [1e18, 1e19, 1e20, 1e21]
    table = RunsTable("t", {"band": ["750000000.0", "1e9"], "budget_flops": ["750000000.0", "1e9"]})
    assert band_budgets(table) == {"750000000.0": 7.5e8, "1e9": 1e9}
    assert band_budgets(RunsTable("t", {"band": ["C0"]})) == {}


def test_report_draws_the_sizes_from_the_runs_mode_pictures(tiny):
    import matplotlib.image

    for run_id in RUN_IDS:
        tiny.run(run_id).plots.mkdir()
        matplotlib.image.imsave(tiny.run(run_id).plots / "example0.png", [[0.0, 1.0], [1.0, 0.0]])
    paths = write_report(tiny, bootstrap=4, formats=("png",))
    assert str(tiny.report / "figures" / "qualitative_sizes.png") in paths["figures"]
    assert "qualitative_sizes" in (tiny.report / "report.html").read_text()


def _study_module(path: Path, root: Path) -> str:
    """``folder``, ``analyses.inference``, ``analyses`` (a package's ``__init__``) for a file of the study."""
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _study_imports(path: Path, modules: set[str]) -> set[str]:
    """The study modules ``path`` imports (``from motionscale.study.analyses import inference``
    names the module ``analyses.inference``)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("motionscale.study."):
            module = node.module.removeprefix("motionscale.study.")
            named = {f"{module}.{a.name}" for a in node.names} & modules
            found |= named or {module}
    return found


def test_folder_imports_without_torch():
    code = "import sys, motionscale.study.folder; assert 'torch' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
