"""The follow-up analyses as one kind of thing (motionscale.study.analyses): each command turns its
flags into its settings and calls its ``run`` with them, the registry gives the report sections
in order, and the run selection picks the runs it names (on the pinned tiny study folder)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from motionscale.cli import main
from motionscale.closedloop.settings import SimSettings
from motionscale.errors import ConfigError
from motionscale.study import analyses
from motionscale.study.analyses.ablations import AblationResult, AblationSettings
from motionscale.study.analyses.closedloop import ClosedLoopResult, ClosedLoopSettings
from motionscale.study.analyses.inference import InferenceResult, InferenceSettings
from motionscale.study.analyses.selection import RunSelection, select_runs
from motionscale.study.analyses.transfer import TransferResult, TransferSettings
from motionscale.study.folder import StudyFolder
from motionscale.study.page import ReportSection

DATA = Path(__file__).parent / "data" / "study_folder"
NOWHERE = Path("unused")
RESULTS = {
    "inference": InferenceResult(table=NOWHERE, crossovers_json=NOWHERE, crossovers={}, figures=(), evaluated=(),
                                 skipped=(), rows=0, wall_s=0.0),
    "ablations": AblationResult(table=NOWHERE, manifest=NOWHERE, runs=0, evaluated=0),
    "transfer": TransferResult(table=NOWHERE, fits_json=NOWHERE, fits={"error": "none"}, runs=0, done=0, failed=0),
    "closedloop": ClosedLoopResult(table=NOWHERE, fits_json=NOWHERE, rows=[], fits={"error": "none"},
                                   finetune_flops=1.0),
}


@pytest.fixture
def tiny(tmp_path) -> StudyFolder:
    """A copy of the tiny study's folder (3 finished runs of one budget: L1 d4, d8, d12)."""
    shutil.copytree(DATA / "tiny", tmp_path / "tiny")
    return StudyFolder(tmp_path / "tiny")


@pytest.fixture
def calls(monkeypatch) -> dict:
    """Every analysis' ``run`` replaced by one that records its folder, settings and progress."""
    seen = {}
    for name, result in RESULTS.items():
        def run(folder, settings, *, progress=True, name=name, result=result):
            seen[name] = (folder.root, settings, progress)
            return result
        monkeypatch.setattr(getattr(analyses, name), "run", run)
    return seen


@pytest.mark.parametrize("argv, expected", [
    (["inference"], InferenceSettings()),
    (["inference", "--runs", "a,b", "--rollouts", "1,2", "--modes", "2", "--formats", "png", "--device", "cpu"],
     InferenceSettings(rollouts=(1, 2), modes=2, formats=("png",), device="cpu",
                       selection=RunSelection(runs=("a", "b")))),
    (["ablations"], AblationSettings()),
    (["ablations", "--sizes", "1x8,1x12", "--batch", "4"],
     AblationSettings(batch=4, selection=RunSelection(sizes=("1x8", "1x12")))),
    (["transfer"], TransferSettings()),
    (["transfer", "--executor", "slurm", "--cluster", "local", "--retry-failed"],
     TransferSettings(executor="slurm", cluster="local", retry_failed=True)),
    (["closedloop"], ClosedLoopSettings()),
    (["closedloop", "--runs", "all", "--scenes", "A", "B", "--alphas", "0,1", "--rollouts", "8", "--calibration", "1",
      "--evaluation", "2"],
     ClosedLoopSettings(scenes=("A", "B"), alphas=(0.0, 1.0), calibration=1, evaluation=2, sim=SimSettings(rollouts=8),
                        selection=RunSelection(runs=("all",)))),
])
def test_each_analysis_command_calls_its_run_with_the_settings_of_its_flags(tiny, calls, argv, expected):
    name, *flags = argv
    assert main(["study", name, str(tiny.root), *flags]) == 0
    assert calls == {name: (tiny.root, expected, True)}
    calls.clear()
    assert main(["study", name, str(tiny.root), *flags, "--quiet"]) == 0
    assert calls[name][2] is False


def test_runs_and_sizes_together_are_refused_in_one_line(tiny, calls, capsys):
    assert main(["study", "inference", str(tiny.root), "--runs", "all", "--sizes", "1x8"]) == 2
    assert capsys.readouterr().err.strip() == "motionscale: error: give --runs or --sizes, not both"
    assert not calls
    with pytest.raises(ConfigError, match="not both"):
        RunSelection(runs=("all",), sizes=("1x8",))


def test_every_analysis_has_settings_run_and_report_section_in_report_order(tiny, tmp_path):
    import dataclasses
    import inspect

    assert [m.__name__.rsplit(".", 1)[1] for m in analyses.ANALYSES] == ["inference", "transfer", "ablations",
                                                                       "closedloop"]
    for module in analyses.ANALYSES:
        assert list(inspect.signature(module.run).parameters)[:2] == ["folder", "settings"]
        settings = inspect.signature(module.run).parameters["settings"].default
        assert dataclasses.is_dataclass(settings) and type(settings).__dataclass_params__.frozen
        assert module.report_section(tiny, tmp_path / "figures", ("png",)) is None  # not run in this folder
    assert analyses.collect_sections(tiny, tmp_path / "figures", ("png",)) == []


def test_collect_sections_keeps_the_registry_order_and_leaves_out_the_analyses_not_run(tiny, tmp_path):
    class Analysis:
        def __init__(self, key):
            self.key = key

        def report_section(self, folder, figures_dir, formats):
            assert folder is tiny and formats == ("png",)
            return None if self.key is None else ReportSection(key=self.key, title=self.key, body_html="")

    sections = analyses.collect_sections(tiny, tmp_path, ("png",), (Analysis("b"), Analysis(None), Analysis("a")))
    assert [s.key for s in sections] == ["b", "a"]


def test_selection_names_runs_by_id_prefix_shape_or_all(tiny):
    everything = select_runs(tiny, RunSelection(runs=("all",)))
    assert [(r.layers, r.width) for r in everything] == [(1, 4), (1, 8), (1, 12)]
    assert all(r.run_dir == str(tiny.run(r.id).root) and r.data.endswith("shards") for r in everything)
    assert [r.id for r in select_runs(tiny, RunSelection(runs=("179f",)))] == ["179f87fa3499"]
    assert [r.label for r in select_runs(tiny, RunSelection(sizes=("1x12", "1x4")))] == ["L1 d4", "L1 d12"]
    [optimal] = select_runs(tiny)
    assert optimal.id in {r.id for r in everything} and optimal.reason
    with pytest.raises(ConfigError, match="--runs nosuch"):
        select_runs(tiny, RunSelection(runs=("nosuch",)))
    with pytest.raises(ConfigError, match="LAYERSxWIDTH"):
        select_runs(tiny, RunSelection(sizes=("1by8",)))
