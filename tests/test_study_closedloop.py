"""`motionscale study closedloop`: the power law + constant of eta against pretraining compute
recovers known parameters and says when there is nothing to fit; the spec's `[closedloop]` section
holds the analysis' defaults (the simulation's and the alpha search's theirs), leaves specs without
it as they were and refuses bad values by name; on a tiny trained study the whole chain (planner
data, fine-tune, calibration, simulation, table, report section) runs, from `study closedloop` or
from `study run` with the section enabled, records what it did and resumes without redoing it."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from motionscale.cli import main
from motionscale.closedloop.calibration import AlphaSearch
from motionscale.closedloop.settings import SimSettings
from motionscale.errors import ConfigError
from motionscale.study.analyses.closedloop import (FITS_JSON, SETTINGS_JSON, TABLE_CSV, ClosedLoopSettings, fit_eta,
                                                   report_section, wilson_sigma)
from motionscale.study.folder import StudyFolder
from motionscale.study.plan import plan_study
from motionscale.study.spec import ClosedLoopSpec, build_spec, preset_spec
from test_study import PRESET_PINS, TINY, _toml


def test_fit_recovers_a_known_power_law_plus_constant():
    compute = np.geomspace(1e11, 1e14, 5)
    a, b, floor = 8.0, -0.12, 0.1
    eta = a * compute**b + floor
    assert eta.min() > floor and eta.max() < 1
    result = fit_eta(compute, eta, np.full(5, 0.02))
    fit = result["fit"]
    assert fit["exponent"] == pytest.approx(b, rel=1e-6)
    assert fit["constant"] == pytest.approx(floor, abs=1e-6)
    assert fit["prefactor"] == pytest.approx(a, rel=1e-5)
    assert fit["dof"] == 2 and fit["exponent_sigma"] > 0


def test_fit_errors_grow_with_the_eta_intervals():
    compute = np.geomspace(1e11, 1e14, 5)
    eta = 8.0 * compute**-0.12 + 0.1
    narrow = fit_eta(compute, eta, np.full(5, 0.01))["fit"]
    wide = fit_eta(compute, eta, np.full(5, 0.05))["fit"]
    assert wide["exponent_sigma"] == pytest.approx(5 * narrow["exponent_sigma"], rel=1e-6)


def test_fit_says_why_when_there_is_nothing_to_fit():
    assert "distinct" in fit_eta([1e12, 1e12, 2e12], [0.5, 0.4, 0.3], [0.1] * 3)["error"]
    assert "every model" in fit_eta([1e11, 1e12, 1e13], [1.0, 1.0, 1.0], [0.1] * 3)["error"]


def test_wilson_sigma_is_positive_at_zero_and_one_failures():
    from motionscale.closedloop.outcomes import wilson_interval

    for failed in (0, 24):
        low, high = wilson_interval(failed, 24, 0.95)
        assert wilson_sigma(low, high) > 0.02


def test_study_closedloop_simulates_with_the_settings_and_defaults_of_sim():
    from motionscale.cli import build_parser

    # One default for both: the report's R = 128, a replan every 0.1 s, 30 s.
    assert ClosedLoopSettings().sim == SimSettings() == SimSettings(rollouts=128, replan_every=1, seconds=30.0)
    parser = build_parser()
    study = vars(parser.parse_args(["study", "closedloop", "DIR", "--rollouts", "8", "--margin", "2"]))
    sim = vars(parser.parse_args(["sim", "run", "--planner", "log", "--data", "D", "--out", "O", "--rollouts", "8",
                                  "--margin", "2"]))
    names = [name for name in SimSettings.__dataclass_fields__]
    assert {n: study[n] for n in names} == {n: sim[n] for n in names}
    settings = ClosedLoopSettings(sim=SimSettings(rollouts=8, margin=2.0))
    recorded = settings.recorded(1e9, ["D"])
    assert (recorded["rollouts"], recorded["margin"], recorded["replan_every"]) == (8, 2.0, 1)
    assert "threads" not in recorded and "sim" not in recorded


# --- the [closedloop] spec section ---------------------------------------------------------------

def test_the_section_holds_the_settings_defaults_and_the_simulations_and_searchs_own():
    section = ClosedLoopSpec()
    # Every simulation field a result depends on (not the threads) and every search field is in the
    # section, with the default of the class it belongs to.
    for cls, left_out in ((SimSettings, {"threads"}), (AlphaSearch, set())):
        names = {f.name for f in dataclasses.fields(cls)} - left_out
        assert names <= set(ClosedLoopSpec.__dataclass_fields__), cls
        assert {n: getattr(section, n) for n in names} == {n: getattr(cls(), n) for n in names}, cls
    assert ClosedLoopSettings.from_spec(section) == ClosedLoopSettings()
    # The scene counts, the report's simulation setting.
    settings = ClosedLoopSettings()
    assert (settings.calibration, settings.evaluation, settings.synth_scenarios) == (32, 48, 80)
    assert (settings.sim.rollouts, settings.sim.replan_every, settings.sim.seconds, settings.sim.agents) == \
        (128, 1, 30.0, "auto")
    given = ClosedLoopSettings.from_spec(ClosedLoopSpec(enabled=True, calibration=2, rollouts=8, alphas=(0.0, 1.0)),
                                         rollouts=4, evaluation=3)
    assert (given.calibration, given.evaluation, given.alphas, given.sim.rollouts) == (2, 3, (0.0, 1.0), 4)


def test_a_spec_without_the_section_keeps_its_text_digest_and_run_ids():
    for name, (digest, _, _) in PRESET_PINS.items():
        spec = preset_spec(name) if name else build_spec({})
        assert spec.digest() == digest and "[closedloop]" not in spec.to_toml(), name
    base = build_spec({"preset": "cpu-mini"})
    # Given at its defaults the section is the spec without it.
    assert build_spec({"preset": "cpu-mini", "closedloop": {"enabled": False, "rollouts": 128}}) == base
    enabled = build_spec({"preset": "cpu-mini", "closedloop": {"enabled": True, "rollouts": 8}})
    assert enabled.digest() != base.digest()
    assert enabled.to_toml().endswith("[closedloop]\nenabled = true\nrollouts = 8\n")
    # The analysis runs after the training: the same runs, the same ids.
    assert [r.id for r in plan_study(enabled)] == [r.id for r in plan_study(base)]


def test_a_spec_section_reads_back_from_its_resolved_toml(tmp_path):
    from motionscale.study.spec import load_spec

    spec = build_spec({"closedloop": {"enabled": True, "scenes": ["a", "b"], "alphas": [0, 1], "seconds": 2,
                                      "collisions": "any", "finetune_flops": 2e8}})
    path = tmp_path / "spec.toml"
    path.write_text(spec.to_toml())
    assert load_spec(path) == spec and load_spec(path).closedloop.alphas == (0.0, 1.0)


@pytest.mark.parametrize("values, field", [
    ({"rollouts": 0}, "rollouts"), ({"replan_every": 0}, "replan_every"), ({"seconds": 0}, "seconds"),
    ({"relative": 1.5}, "relative"), ({"margin": -1}, "margin"), ({"collisions": "some"}, "collisions"),
    ({"alpha_max": 0}, "alpha_max"), ({"alpha_evaluations": 1}, "alpha_evaluations"), ({"target": 0}, "target"),
    ({"alphas": [-1]}, "alphas"), ({"calibration": 0}, "calibration"), ({"evaluation": 0}, "evaluation"),
    ({"synth_scenarios": 79}, "synth_scenarios"), ({"finetune_flops": -1}, "finetune_flops"),
    ({"rollouts": 1.5}, "rollouts"), ({"enabled": 1}, "enabled"), ({"scenes": "a"}, "scenes"),
])
def test_bad_values_are_refused_naming_the_field(values, field):
    with pytest.raises(ConfigError, match=rf"^spec: closedloop\.{field}\b"):
        build_spec({"closedloop": values})


def test_an_enabled_section_needs_scenes_when_the_data_are_not_synthesised():
    with pytest.raises(ConfigError, match=r"closedloop\.scenes must be given"):
        build_spec({"data": {"shards": "S"}, "closedloop": {"enabled": True}})
    assert build_spec({"data": {"shards": "S"}, "closedloop": {"enabled": True, "scenes": ["X"]}}).closedloop.enabled


def test_study_closedloop_takes_its_defaults_from_the_section_and_its_flags_over_them(tmp_path, monkeypatch):
    from motionscale.study.analyses import closedloop

    section = {"calibration": 2, "evaluation": 3, "synth_scenarios": 5, "rollouts": 8, "seconds": 4.0}
    folder = StudyFolder(tmp_path / "study")
    folder.root.mkdir()
    folder.bind(build_spec({"closedloop": section}))
    seen = []
    monkeypatch.setattr(closedloop, "run", lambda folder, settings, *, progress=True: seen.append(settings) or
                        closedloop.ClosedLoopResult(table=tmp_path, fits_json=tmp_path, rows=[], fits={"error": "-"},
                                                    finetune_flops=1.0))
    assert main(["study", "closedloop", str(folder.root), "--rollouts", "4", "--evaluation", "1", "--quiet"]) == 0
    assert seen == [ClosedLoopSettings(calibration=2, evaluation=1, synth_scenarios=5,
                                       sim=SimSettings(rollouts=4, seconds=4.0))]


# --- the whole chain on a tiny study ------------------------------------------------------------

CHAIN = ("--synth-scenarios", "3", "--calibration", "1", "--evaluation", "2", "--alphas", "0,1", "--seconds", "2",
         "--rollouts", "4", "--replan-every", "5", "--finetune-flops", "2e8", "--quiet")


@pytest.fixture(scope="module")
def chain(tmp_path_factory) -> Path:
    """test_study's tiny study (three one-layer models), then `study closedloop --runs all`."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("closedloop")
    spec = root / "tiny.toml"
    spec.write_text(_toml({**TINY, "name": "tiny-closedloop"}))
    study = root / "study"
    assert main(["study", "run", str(spec), "--out", str(study), "--quiet"]) == 0
    assert main(["study", "closedloop", str(study), "--runs", "all", *CHAIN]) == 0
    yield study
    torch.set_num_threads(threads)


def _rows(path: Path) -> list[dict]:
    with open(path) as handle:
        return list(csv.DictReader(handle))


@pytest.mark.slow  # a tiny study, three fine-tunes and twelve short closed-loop scenarios
def test_every_model_is_fine_tuned_calibrated_and_simulated(chain):
    root = StudyFolder(chain).closedloop
    runs = {row["id"]: row for row in _rows(chain / "runs.csv")}
    rows = _rows(root / TABLE_CSV)
    assert sorted(row["run"] for row in rows) == sorted(runs)
    for row in rows:
        finetune = json.loads((Path(row["finetune"]) / "summary.json").read_text())
        # The fine-tune starts from the row's own pretrained run, on the common budget.
        assert Path(finetune["init_run"]).resolve() == Path(runs[row["run"]]["run_dir"]).resolve()
        assert finetune["finetune_budget_flops"] == 2e8
        assert float(row["compute"]) == pytest.approx(float(runs[row["run"]]["compute"]))
        assert float(row["alpha"]) in (0.0, 1.0)
        # The row carries the more / less counts and ratio the calibration reached at its alpha.
        calibration = json.loads((root / "calibrate" / row["run"] / "calibration.json").read_text())
        (entry,) = calibration["planners"].values()
        assert float(row["alpha"]) == entry["alpha"]
        assert (int(row["calibration_more"]), int(row["calibration_less"])) == (entry["more"], entry["less"])
        assert float(row["calibration_ratio"]) == pytest.approx((entry["more"] + 0.5) / (entry["less"] + 0.5))
        summary = json.loads((root / "eval" / row["run"] / "summary.json").read_text())
        assert summary["settings"]["alpha"] == float(row["alpha"])
        # Evaluated on the scenes recorded for it, disjoint from the mined calibration scenes.
        saved = json.loads((root / SETTINGS_JSON).read_text())
        assert summary["settings"]["scenario_ids"] == saved["evaluation_ids"] and int(row["scenarios"]) == 2
        assert len(saved["calibration_ids"]) == 1 and not set(saved["calibration_ids"]) & set(saved["evaluation_ids"])
        point = json.loads((root / "calibrate" / row["run"] / row["run"] / "alpha_0" / "summary.json").read_text())
        assert point["settings"]["scenario_ids"] == saved["calibration_ids"]
        assert float(row["eta"]) == pytest.approx(int(row["failed"]) / 2)
    # One band: every model has the same pretraining budget, so there is no law to fit, and it says so.
    fits = json.loads((root / FITS_JSON).read_text())
    assert "error" in fits and fits["models"] == 3
    # The planner data carry the route input and model the AV alone.
    manifest = json.loads((root / "planner_shards" / "manifest.json").read_text())
    assert "route" in json.dumps(manifest["config"]) and manifest["config"]["num_modeled_agents"] == 1


@pytest.mark.slow
def test_a_rerun_redoes_nothing_and_other_settings_are_refused(chain, capsys):
    root = StudyFolder(chain).closedloop
    stamps = {p: p.stat().st_mtime_ns for p in root.glob("*/*/summary.json")}
    assert len(stamps) == 6  # three fine-tunes, three evaluations
    capsys.readouterr()
    assert main(["study", "closedloop", str(chain), "--runs", "all", *CHAIN]) == 0
    assert {p: p.stat().st_mtime_ns for p in root.glob("*/*/summary.json")} == stamps
    printed = capsys.readouterr().out
    for row in _rows(root / TABLE_CSV):  # each model's line says what its calibration reached
        assert (f"alpha {float(row['alpha']):g} (calibration more / less {row['calibration_more']} / "
                f"{row['calibration_less']}, ratio {float(row['calibration_ratio']):.2f})") in printed
    changed = [("0,2" if value == "0,1" else value) for value in CHAIN]
    capsys.readouterr()
    assert main(["study", "closedloop", str(chain), "--runs", "all", *changed]) == 2
    assert "other settings (alphas)" in capsys.readouterr().err
    saved = json.loads((root / SETTINGS_JSON).read_text())
    assert saved["alphas"] == [0.0, 1.0]


@pytest.mark.slow
def test_the_report_has_the_closed_loop_section(chain, tmp_path):
    section = report_section(StudyFolder(chain), tmp_path, ("png",))
    assert section.key == "closedloop" and "not fitted" in section.body_html
    assert "calibration more / less (ratio)" in section.body_html and "a grid of alphas 0,1" in section.body_html
    assert (tmp_path / "closedloop_eta.png").stat().st_size > 0
    assert main(["study", "report", str(chain), "--bootstrap", "5", "--formats", "png"]) == 0
    page = (chain / "report" / "report.html").read_text()
    assert "Closed-loop planning" in page


SECTION = {"enabled": True, "synth_scenarios": 3, "calibration": 1, "evaluation": 2, "alphas": [0.0, 1.0],
           "seconds": 2.0, "rollouts": 4, "replan_every": 5, "finetune_flops": 2e8}
"""The chain's settings (CHAIN) as a spec section."""


@pytest.mark.slow  # a tiny study, one fine-tune and six short closed-loop scenarios
def test_study_run_runs_an_enabled_section_before_the_report_and_resumes(tmp_path):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    spec = tmp_path / "tiny.toml"
    spec.write_text(_toml({**TINY, "name": "tiny-section", "closedloop": SECTION}))
    study = tmp_path / "study"
    try:
        assert main(["study", "run", str(spec), "--out", str(study), "--report", "--quiet"]) == 0
        root = StudyFolder(study).closedloop
        (row,) = _rows(root / TABLE_CSV)  # one budget: its compute-optimal run
        assert row["run"] in {r["id"] for r in _rows(study / "runs.csv")} and int(row["scenarios"]) == 2
        saved = json.loads((root / SETTINGS_JSON).read_text())
        assert {k: saved[k] for k in SECTION if k != "enabled"} == {k: v for k, v in SECTION.items() if k != "enabled"}
        assert "Closed-loop planning" in (study / "report" / "report.html").read_text()
        stamps = {p: p.stat().st_mtime_ns for p in root.glob("*/*/summary.json")}
        assert len(stamps) == 2  # the fine-tune, the evaluation
        # Resumed by either command with the section's settings (other ones would be refused), nothing redone.
        assert main(["study", "run", "--out", str(study), "--quiet"]) == 0
        assert main(["study", "closedloop", str(study), "--quiet"]) == 0
        assert {p: p.stat().st_mtime_ns for p in root.glob("*/*/summary.json")} == stamps
    finally:
        torch.set_num_threads(threads)
