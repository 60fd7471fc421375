"""Cross-agent transfer (study.analyses.transfer, report §8): examples without the AV in the targets keep it
in the context, the miles split adds up, the without-AV runs are the study's shapes on other data,
the iso-loss ratio of synthetic curves with a known exchange rate is recovered, and (slow) a tiny
study goes through the whole pipeline."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from motionscale.cli import main
from motionscale.data.sources import read_scenes
from motionscale.errors import ConfigError
from motionscale.examples import preset
from motionscale.shards import open_shards, prepare_shards
from motionscale.shards.store import METRES_PER_MILE
from motionscale.study.analyses.transfer import (FITS_JSON, NO_AV, ROWS_JSON, WITH_AV, WITHOUT_AV,
                                                 mark_compute_optimal, plan_transfer, prepare_without_av,
                                                 report_section, transfer_fits)
from motionscale.study.folder import StudyFolder
from motionscale.study.spec import build_spec, preset_spec

SMALL = dict(max_agents=16, max_roadgraph_segments=32, max_traffic_lights=4)


@pytest.fixture(scope="module")
def womd_variants(data_dir, tmp_path_factory) -> tuple[Path, Path]:
    """The real WOMD samples prepared with the AV in the targets, then again without it."""
    root = tmp_path_factory.mktemp("variants")
    sources = [str(data_dir / "womd" / "motion_data_one_scenario.tfrecord"),
               str(data_dir / "womd" / "womd_scenario_input.tfrecord")]
    prepare_shards(sources, preset("womd", **SMALL), root / "with_av", progress=False)
    return root / "with_av", prepare_without_av(root / "with_av", root / "without_av", workers=1, progress=False)


def test_excluded_av_is_absent_from_the_targets_yet_present_in_the_context(womd_variants, data_dir):
    with_av, without_av = (open_shards(p) for p in womd_variants)
    assert with_av.config.include_av and not without_av.config.include_av
    assert len(with_av) == len(without_av) == 2
    sdc = {s.scenario_id: s.sdc_index for s in read_scenes([str(data_dir / "womd" / "motion_data_one_scenario.tfrecord"),
                                                             str(data_dir / "womd" / "womd_scenario_input.tfrecord")])}
    for i in range(2):
        a, b = with_av.get(i), without_av.get(i)
        scenario = str(without_av.index["scenario_id"][i])
        assert str(with_av.index["scenario_id"][i]) == scenario
        # With the AV: it is the first modeled agent. Without it: no modeled slot is the AV ...
        assert a["modeled/is_av"][0] and a["modeled/track_index"][0] == sdc[scenario]
        assert not b["modeled/is_av"].any() and sdc[scenario] not in b["modeled/track_index"]
        # ... but the model still sees it: the AV is a row of the context agents, valid now.
        rows = np.flatnonzero(b["context_tracks"] == sdc[scenario])
        assert rows.size == 1 and b["agents/valid"][rows[0]].any()
        # Same scene, same frame: the AV's pose defines it in both variants.
        np.testing.assert_array_equal(a["frame_pose"], b["frame_pose"])
    # Same scenarios in the same splits.
    np.testing.assert_array_equal(with_av.index["split"], without_av.index["split"])


def test_miles_split_sums_to_the_total_and_matches_the_targets(womd_variants):
    for path in womd_variants:
        shards = open_shards(path)
        miles = shards.manifest["counts"]["miles"]
        for split in ("train", "validation"):
            m = miles[split]
            assert m["demonstrated"] + m["observed"] == pytest.approx(m["total"], rel=1e-12)
            rows = shards.split(split)
            # Independently of target_metres: the AV's slot and the other valid slots of each example.
            av = sum(float(shards.get(i)["modeled/future_distance"][shards.get(i)["modeled/is_av"]].sum()) for i in rows)
            others = sum(float(shards.get(i)["modeled/future_distance"][shards.get(i)["modeled/valid"]
                                                                        & ~shards.get(i)["modeled/is_av"]].sum())
                         for i in rows)
            assert m["demonstrated"] == pytest.approx(av / METRES_PER_MILE, abs=1e-6)
            assert m["observed"] == pytest.approx(others / METRES_PER_MILE, abs=1e-6)
            assert m["total"] * METRES_PER_MILE == pytest.approx(shards.manifest["counts"]["future_distance_m"][split],
                                                                 abs=0.01)
        np.testing.assert_allclose(shards.index["demonstrated_distance"] + shards.index["observed_distance"],
                                   shards.index["future_distance"])
    with_av, without_av = (open_shards(p).manifest["counts"]["miles"] for p in womd_variants)
    assert sum(with_av[s]["demonstrated"] for s in with_av) > 0.01  # the AV drives in these scenes
    assert all(without_av[s]["demonstrated"] == 0 for s in without_av)
    assert sum(without_av[s]["observed"] for s in without_av) > 0


def test_transfer_spec_section_and_preset():
    spec = preset_spec("cpu-mini-transfer")
    assert spec.transfer.enabled and len(spec.budgets.flops) >= 4 and spec.evaluation.open_loop == "none"
    with pytest.raises(ConfigError, match=r"transfer\.enabled"):
        build_spec({"budgets": {"flops": [1e11, 2e11, 4e11]}, "transfer": {"enabled": True}})
    with pytest.raises(ConfigError, match=r"transfer\.enabled must be true or false"):
        build_spec({"transfer": {"enabled": "yes"}})
    with pytest.raises(ConfigError, match=r"transfer\.levels"):
        build_spec({"transfer": {"levels": 0}})


def test_without_av_runs_are_the_study_shapes_on_other_data(tmp_path):
    spec = preset_spec("cpu-mini-transfer")
    with_av, without_av = plan_transfer(spec, StudyFolder(tmp_path))
    assert len(with_av) == len(without_av) == 12
    assert not {r.id for r in with_av} & {r.id for r in without_av}
    assert {r.variant for r in with_av} == {""} and {r.variant for r in without_av} == {NO_AV}
    assert not any(r.open_loop for r in without_av)
    key = lambda r: (r.budget_flops, r.layers, r.width)  # noqa: E731
    for a, b in zip(sorted(with_av, key=key), sorted(without_av, key=key)):
        assert (a.steps, a.examples, a.warmup_steps, a.train) == (b.steps, b.examples, b.warmup_steps, b.train)


def _synthetic_rows(ratio: float, noise: float = 0.0, seed: int = 0) -> list[dict]:
    """Runs of both variants at 5 budgets x 3 sizes on curves with a known exchange rate: the
    without-AV runs reach at ``ratio * m`` observed miles the AV loss the with-AV runs reach at
    ``m`` miles (L(m) = 1.2 + 3 m^-0.4); off-optimal sizes lose 0.05 and 0.08."""
    rng = np.random.default_rng(seed)
    rows = []
    for k, budget in enumerate([1e11, 2e11, 4e11, 8e11, 1.6e12]):
        miles = 2.0 * 1.8**k
        for variant, x in ((WITH_AV, miles), (WITHOUT_AV, ratio * miles)):
            curve = 1.2 + 3.0 * (miles ** -0.4)
            for j, penalty in enumerate((0.05, 0.0, 0.08)):
                seen = x * (1.3 if j == 0 else 0.8 if j == 2 else 1.0)
                loss = curve + penalty + noise * rng.standard_normal()
                rows.append({"variant": variant, "id": f"{variant}-{k}-{j}", "status": "done", "budget_flops": budget,
                             "layers": 1, "width": 4 + 2 * j, "seed": 0, "params": 100 * (j + 1), "compute": budget,
                             "miles_demonstrated": 0.1 * seen if variant == WITH_AV else 0.0,
                             "miles_observed": 0.9 * seen if variant == WITH_AV else seen, "miles": seen,
                             "loss_av": loss, "loss": loss - 0.1, "compute_optimal": 0})
    return rows


def test_isoloss_ratio_is_recovered_on_synthetic_curves():
    _, fits = transfer_fits(mark_compute_optimal(_synthetic_rows(4.0)), levels=5)
    assert "error" not in fits
    head = fits["headline"]
    assert head["ratio"] == pytest.approx(4.0, rel=1e-4)
    assert all(r == pytest.approx(4.0, rel=1e-4) for r in head["ratio_over_levels"])
    assert head["demonstrated_per_10_observed"] == pytest.approx(2.5, rel=1e-4)
    # The compute-optimal pick is the middle size, whose loss lies on the curve.
    assert {len(fits["compute_optimal_runs"][v]) for v in (WITH_AV, WITHOUT_AV)} == {5}
    # With noise the ratio moves, and its error says by about how much.
    _, noisy = transfer_fits(mark_compute_optimal(_synthetic_rows(4.0, noise=0.004, seed=3)), levels=5)
    h = noisy["headline"]
    assert h["ratio_sigma_ln"] > 0
    assert abs(np.log(h["ratio"] / 4.0)) < 3 * h["ratio_sigma_ln"]


def test_isoloss_without_a_common_loss_range_says_why():
    rows = _synthetic_rows(4.0)
    for row in rows:
        if row["variant"] == WITHOUT_AV:
            row["loss_av"] += 5.0
    _, fits = transfer_fits(mark_compute_optimal(rows), levels=5)
    assert "headline" not in fits and "do not overlap" in fits["error"]


def test_report_section_reads_the_transfer_results(tmp_path):
    folder = StudyFolder(tmp_path)
    assert report_section(folder, tmp_path / "figures", ("png",)) is None
    rows = mark_compute_optimal(_synthetic_rows(3.0))
    _, fits = transfer_fits(rows, levels=5)
    folder.transfer.mkdir()
    (folder.transfer / ROWS_JSON).write_text(json.dumps(rows))
    (folder.transfer / FITS_JSON).write_text(json.dumps(fits))
    section = report_section(folder, tmp_path / "figures", ("png", "svg"))
    assert section.key == "transfer" and section.fits["headline"]["ratio"] == pytest.approx(3.0, rel=1e-4)
    stems = {p.stem for p in section.figures}
    assert stems == {"transfer_loss_vs_compute", "isoloss"} and all(p.stat().st_size > 1000 for p in section.figures)
    assert "observed miles" in section.body_html


TINY = """name = "tiny-transfer"
[data]
synth_scenarios = 12
synth_segment_seconds = 12.0
max_agents = 16
max_roadgraph_segments = 32
max_traffic_lights = 4
val_fraction = 0.25
workers = 1
[grid]
width_multiple = 4
sizes_per_budget = 3
max_layers = 1
[budgets]
flops = [3.75e8, 7.5e8, 1.5e9, 3e9]
[window]
guess_params = 1000.0
guess_compute = 7.5e8
half_width_decades = 0.3
widen_sizes = 0
[recipe]
batch = 4
peak_lr = 3e-3
min_lr = 3e-4
log_every = 5
precision = "fp32"
allow_over_max_epochs = true
[evaluation]
open_loop = "none"
[transfer]
enabled = true
levels = 3
"""


@pytest.mark.slow
def test_tiny_transfer_study_end_to_end(tmp_path, capsys):
    spec = tmp_path / "tiny.toml"
    spec.write_text(TINY)
    study = tmp_path / "study"
    assert main(["study", "run", str(spec), "--out", str(study), "--quiet", "--report"]) == 0
    out = capsys.readouterr().out
    assert "transfer: 24/24 runs done, 0 failed" in out
    with open(study / "transfer" / "transfer.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 24 and {r["variant"] for r in rows} == {WITH_AV, WITHOUT_AV}
    for row in rows:
        assert float(row["loss_av"]) > 0 and float(row["miles"]) > 0
        if row["variant"] == WITHOUT_AV:
            assert float(row["miles_demonstrated"]) == 0 and row["run_dir"].startswith(str(study / "transfer"))
        else:
            # The zero-shot evaluation of a run on its own data is the trainer's validation pass.
            assert float(row["loss"]) == pytest.approx(float(row["own_val_loss"]), rel=1e-6)
            assert float(row["miles_demonstrated"]) > 0
    assert sum(int(r["compute_optimal"]) for r in rows) == 8  # one per variant and budget
    fits = json.loads((study / "transfer" / "fits.json").read_text())
    assert ("headline" in fits) != ("error" in fits)
    report = (study / "report" / "report.html").read_text()
    assert "Cross-agent transfer" in report
    # A second pass redoes nothing: every run is found done, the zero-shot losses are cached.
    assert main(["study", "transfer", str(study), "--quiet"]) == 0
    assert "transfer: 24/24 runs done" in capsys.readouterr().out


def test_transfer_on_a_study_with_unfinished_runs_is_refused(tmp_path, capsys):
    from motionscale.study.plan import data_digest

    spec = preset_spec("cpu-mini-transfer")
    (tmp_path / "spec.toml").write_text(spec.to_toml())
    assert main(["study", "transfer", str(tmp_path)]) == 2
    assert "study run --out" in capsys.readouterr().err  # no data yet
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "ready.json").write_text(json.dumps({"digest": data_digest(spec)}))
    assert main(["study", "transfer", str(tmp_path)]) == 2
    assert "12 of the study's 12 runs are not done" in capsys.readouterr().err
