"""`motionscale study inference`: on a tiny trained study, one table row per (run, R) with the
evaluate JSON's numbers, oracle minADE non-increasing in R while K >= R, inference FLOPs rising
with R, a rerun that evaluates nothing, the compute-optimal default, the report section; and the
crossovers kept for consecutive sizes on synthetic curves with known crossings."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from motionscale.cli import main
from motionscale.study.analyses.inference import MANIFEST_JSON, TABLE_CSV, find_crossovers, report_section
from motionscale.study.analyses.selection import compute_optimal, select_runs
from motionscale.study.folder import StudyFolder
from test_study import TINY, _toml

ROLLOUTS = (1, 2, 4, 6, 16)
MODES = 6


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """Tiny models sample latency-bound: more intra-op threads only contend on a loaded machine."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    """test_study's tiny study: three one-layer models trained on 12 short SUMO scenarios."""
    root = tmp_path_factory.mktemp("inference")
    spec = root / "tiny.toml"
    spec.write_text(_toml({**TINY, "name": "tiny-inference"}))
    assert main(["study", "run", str(spec), "--out", str(root / "study"), "--quiet"]) == 0
    return root / "study"


def _inference(study: Path, *extra: str) -> int:
    return main(["study", "inference", str(study), "--rollouts", ",".join(map(str, ROLLOUTS)), "--modes", str(MODES),
                 "--max-examples", "4", "--batch", "3", "--threads", "1", "--formats", "png", "--quiet", *extra])


@pytest.fixture(scope="module")
def swept(study) -> Path:
    assert _inference(study, "--runs", "all") == 0
    return StudyFolder(study).inference


def _rows(path: Path) -> list[dict]:
    with open(path) as handle:
        return list(csv.DictReader(handle))


@pytest.mark.slow  # the tiny study: about a minute of training and sampling
def test_one_row_per_run_and_r_with_the_evaluate_numbers(study, swept):
    rows = _rows(swept / TABLE_CSV)
    runs = {row["id"]: row for row in _rows(study / "runs.csv")}
    assert sorted((row["run"], int(row["rollouts"])) for row in rows) == sorted(
        (run, r) for run in runs for r in ROLLOUTS)
    for row in rows:
        assert float(row["params"]) == float(runs[row["run"]]["params"])
        assert float(row["compute"]) == pytest.approx(float(runs[row["run"]]["compute"]))
    manifest = json.loads((swept / MANIFEST_JSON).read_text())
    assert manifest["settings"]["score_temperature"] == 1.0  # the spec sets none: plain shares
    for run in manifest["runs"]:
        report = json.loads(Path(run["evaluation"]).read_text())
        assert report["settings"]["rollout_counts"] == list(ROLLOUTS)
        assert report["settings"]["score_temperature"] == manifest["settings"]["score_temperature"]
        assert Path(run["evaluation"]).stem.endswith(manifest["settings"]["key"])
        mine = {int(row["rollouts"]): row for row in rows if row["run"] == run["id"]}
        # The largest R is the evaluation's top-level result, the others its nested prefixes.
        assert float(mine[16]["min_ade"]) == report["metrics"]["displacement"]["all"]["min_ade"]
        assert float(mine[2]["min_ade"]) == report["metrics"]["by_rollouts"]["2"]["displacement"]["all"]["min_ade"]
        womd = report["metrics"]["by_rollouts"]["4"]["womd"]["by_type"]["vehicle"]["8s"]
        assert float(mine[4]["miss_rate_8s_vehicle"]) == womd["miss_rate"]


@pytest.mark.slow  # the tiny study: about a minute of training and sampling
def test_min_ade_falls_and_inference_flops_rise_with_r(swept):
    rows = _rows(swept / TABLE_CSV)
    for run in {row["run"] for row in rows}:
        mine = sorted((row for row in rows if row["run"] == run), key=lambda row: int(row["rollouts"]))
        flops = [float(row["inference_flops"]) for row in mine]
        assert all(b > a for a, b in zip(flops, flops[1:]))
        # With K >= R every rollout is a mode: the best of more nested rollouts is never worse.
        ades = [float(row["min_ade"]) for row in mine if int(row["rollouts"]) <= MODES]
        assert all(b <= a + 1e-9 for a, b in zip(ades, ades[1:])) and ades[-1] < ades[0]


@pytest.mark.slow  # the tiny study: about a minute of training and sampling
def test_a_rerun_evaluates_nothing_and_writes_the_same_table(study, swept, capsys):
    evaluations = sorted((swept / "evaluations").glob("*.json"))
    before = {p: p.stat().st_mtime_ns for p in evaluations}
    table = (swept / TABLE_CSV).read_text()
    capsys.readouterr()
    assert _inference(study, "--runs", "all") == 0
    assert capsys.readouterr().out.startswith("0 run(s) evaluated, 3 already done")
    assert {p: p.stat().st_mtime_ns for p in sorted((swept / "evaluations").glob("*.json"))} == before
    assert (swept / TABLE_CSV).read_text() == table


@pytest.mark.slow  # the tiny study: about a minute of training and sampling
def test_default_is_the_run_nearest_each_bands_vertex(study):
    from motionscale.scaling.isoflop import isoflop_from_table
    from motionscale.scaling.table import read_runs

    chosen = select_runs(StudyFolder(study))
    [band] = isoflop_from_table(read_runs(study / "runs.csv")).bands
    assert len(chosen) == 1
    params = [float(p) for p in read_runs(study / "runs.csv").raw["params"]]
    if band.x_opt is None or {"non_positive_curvature", "vertex_outside_range"} & set(band.flags):
        assert "lowest validation loss" in chosen[0].reason
    else:
        assert chosen[0].params == min(params, key=lambda p: abs(np.log(p / band.x_opt)))
        assert "iso-FLOP vertex" in chosen[0].reason


def test_a_band_without_a_bracketed_minimum_gives_its_lowest_loss_run():
    def band(budget, params, losses):
        return [{"params": n, "examples": budget / (6 * n), "compute": budget, "loss": loss, "band": budget}
                for n, loss in zip(params, losses)]

    # 1e12: loss rises with N and bends down (concave): its vertex is a maximum beyond the range.
    # 4e12: a convex band with its minimum at the middle size.
    rows = band(1e12, [1e4, 2e4, 5e4], [1.20, 1.24, 1.28]) + band(4e12, [1e4, 3e4, 9e4], [1.20, 1.10, 1.21])
    (low, low_reason), (high, high_reason) = compute_optimal(rows)
    assert low["params"] == 1e4 and "lowest validation loss" in low_reason and "no minimum bracketed" in low_reason
    assert high["params"] == 3e4 and "iso-FLOP vertex" in high_reason


@pytest.mark.slow  # the tiny study: about a minute of training and sampling
def test_unknown_runs_and_sizes_are_refused_in_one_line(study, capsys):
    assert _inference(study, "--runs", "nosuchrun") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--runs nosuchrun" in err[0]
    assert _inference(study, "--sizes", "1by8") == 2
    assert "LAYERSxWIDTH" in capsys.readouterr().err


@pytest.mark.slow  # the tiny study: about a minute of training and sampling
def test_report_section_and_study_report(study, swept, tmp_path):
    assert report_section(StudyFolder(tmp_path), tmp_path / "figures", ("png",)) is None
    section = report_section(StudyFolder(study), tmp_path / "figures", ("png",))
    assert section.key == "inference"
    assert section.body_html.count("<tr>") >= 1 + 3 + 1 + 3 * len(ROLLOUTS)  # runs table + sweep table
    names = {p.name for p in section.figures}
    assert "qualitative_rollouts.png" in names and all(p.exists() and p.parent == tmp_path / "figures"
                                                         for p in section.figures)
    assert main(["study", "report", str(study), "--bootstrap", "5", "--formats", "png"]) == 0
    page = (study / "report" / "report.html").read_text()
    assert "Inference-compute scaling" in page and "qualitative_rollouts" in page
    fits = json.loads((study / "report" / "fits.json").read_text())
    assert set(fits["sections"]["inference"]["runs"]) == {r["id"] for r in json.loads(
        (swept / MANIFEST_JSON).read_text())["runs"]}


def test_crossovers_of_consecutive_sizes_only():
    """Three curves y = floor + amp (x / cost)^-1/2 cross pairwise; S x L is not consecutive."""
    x = np.geomspace(1e9, 1e12, 8)
    specs = {"S": (1.0, 1.0, 1.0), "M": (0.8, 2.0, 3.0), "L": (0.6, 4.0, 10.0)}
    rows = []
    for name, (floor, amp, cost) in specs.items():
        for xi in cost * x:
            y = floor + amp * (xi / 1e9) ** -0.5
            rows.append({"model": name, "inference_flops": xi, "min_ade": y, "min_fde": 2 * y, "miss_rate_8s": y / 4,
                         "map_8s": 1 - y / 4})
    found, results = find_crossovers(rows, ["S", "M", "L"])
    for metric in ("min_ade", "map_8s"):
        pairs = {tuple(c["models"]) for c in found[metric]["consecutive"]}
        assert pairs == {("S", "M"), ("M", "L")}
        assert {tuple(c["models"]) for c in found[metric]["crossovers"]} == {("S", "M"), ("S", "L"), ("M", "L")}
        assert all(c["better_after"] == c["models"][1] for c in found[metric]["consecutive"])
        assert results[metric].crossovers == found[metric]["consecutive"]
    one, _ = find_crossovers(rows[:8], ["S"])
    assert "two sizes" in one["min_ade"]["error"]
