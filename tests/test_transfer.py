"""Cross-agent transfer (study.analyses.transfer, report §8): examples without the AV in the targets keep it
in the context, the miles split adds up, the shapes are the main study's compute-optimal ones (by its
validation loss, never the AV loss) trained again once per seed on other data, the iso-loss ratios of
synthetic curves with a known exchange rate are recovered in both readings with a 1σ that covers the truth
at its stated rate, and (slow) a tiny study goes through the whole pipeline."""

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
from motionscale.scaling.isoloss import isoloss
from motionscale.study.analyses.selection import compute_optimal
from motionscale.study.analyses.transfer import (FITS_JSON, NO_AV, ROWS_JSON, WITH_AV, WITHOUT_AV, OptimalShape,
                                                 headline_text, optimal_shapes, plan_without_av, prepare_without_av,
                                                 report_section, seed_error, transfer_fits)
from motionscale.study.folder import StudyFolder
from motionscale.study.plan import plan_study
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
    assert spec.transfer.enabled and spec.evaluation.open_loop == "none" and spec.transfer.levels == 5
    assert spec.budgets.flops == (7.8125e9, 1.5625e10, 3.125e10, 6.25e10, 1.25e11, 2.5e11, 5e11, 1e12)
    assert (spec.grid.sizes_per_budget, spec.window.half_width_decades, spec.seeds.seeds) == (5, 0.4, (0, 1))
    assert spec.transfer.abscissa == "demonstrated" and "abscissa" not in spec.to_toml()
    with pytest.raises(ConfigError, match=r"transfer\.enabled"):
        build_spec({"budgets": {"flops": [1e11, 2e11, 4e11]}, "transfer": {"enabled": True}})
    with pytest.raises(ConfigError, match=r"transfer\.enabled must be true or false"):
        build_spec({"transfer": {"enabled": "yes"}})
    with pytest.raises(ConfigError, match=r"transfer\.levels must be >= 2"):
        build_spec({"transfer": {"levels": 1}})
    with pytest.raises(ConfigError, match=r"transfer\.abscissa must be one of demonstrated, all_miles"):
        build_spec({"transfer": {"abscissa": "observed"}})
    # The headline reading is a setting of the analysis, written (and digested) only where given.
    other = build_spec({"preset": "cpu-mini-transfer", "transfer": {"abscissa": "all_miles"}})
    assert 'abscissa = "all_miles"' in other.to_toml() and other.digest() != spec.digest()
    assert [r.id for r in plan_study(other)] == [r.id for r in plan_study(spec)]


def _study_rows(minimum: int) -> list[dict]:
    """Runs-table rows of a main study: 3 budgets x 5 sizes x 2 seeds, the validation loss a parabola
    in ln N with its vertex at size ``minimum`` of each band (seed noise of 0.002), the AV loss lowest at
    the smallest size; the last budget's losses fall monotonically with N (no vertex bracketed); one failed
    run at the vertex shape."""
    rng = np.random.default_rng(0)
    rows = []
    for budget in (1e10, 2e10, 4e10):
        for i in range(5):
            params = 100 * 2**i
            for seed in (0, 1):
                loss = 2.0 + 0.1 * (i - minimum) ** 2 if budget < 4e10 else 3.0 - 0.1 * i
                rows.append({"id": f"{budget:g}-{i}-{seed}", "status": "done", "band": budget, "budget_flops": budget,
                             "layers": 1 + i, "width": 8, "widening": 0, "seed": seed, "params": params,
                             "examples": budget / (6 * params), "compute": budget,
                             "loss": loss + 0.002 * rng.standard_normal(), "loss_av": 1.0 + 0.1 * i})
    rows.append({**rows[2 * minimum], "id": "failed", "status": "failed", "loss": None})
    return rows


def test_shapes_are_the_main_study_compute_optimal_ones_by_validation_loss():
    rows = _study_rows(minimum=2)
    shapes = optimal_shapes(rows)
    assert [s.budget_flops for s in shapes] == [1e10, 2e10, 4e10]
    # The vertex shape where the band brackets one (never the lowest AV loss, at the smallest size) ...
    assert [s.layers for s in shapes[:2]] == [3, 3] and all("iso-FLOP vertex" in s.reason for s in shapes[:2])
    # ... the band's lowest validation loss where it does not.
    assert shapes[2].layers == 5 and "lowest validation loss" in shapes[2].reason
    # The same choice study inference and closedloop make.
    done = [r for r in rows if r["status"] == "done"]
    assert [(s.layers, s.reason) for s in shapes] == [(r["layers"], why) for r, why in compute_optimal(done)]


def test_without_av_runs_are_the_chosen_shapes_once_per_seed_on_other_data():
    spec = preset_spec("cpu-mini-transfer")
    with_av = plan_study(spec)
    # Per budget some shape of its band (the middle size): one without-AV run per seed.
    picks = [sorted((r for r in with_av if r.budget_flops == b), key=lambda r: r.params)[2] for b in spec.budgets.flops]
    shapes = [OptimalShape(r.budget_flops, r.layers, r.width, r.widening, "test") for r in picks]
    without_av = plan_without_av(spec, with_av, shapes)
    assert len(with_av) == 80 and len(without_av) == len(spec.budgets.flops) * len(spec.seeds.seeds) == 16
    assert not {r.id for r in with_av} & {r.id for r in without_av}
    assert {r.variant for r in with_av} == {""} and {r.variant for r in without_av} == {NO_AV}
    assert not any(r.open_loop for r in without_av)
    key = lambda r: (r.budget_flops, r.layers, r.width, r.seed)  # noqa: E731
    twins = {key(r): r for r in with_av}
    assert {key(r) for r in without_av} == {(s.budget_flops, s.layers, s.width, seed) for s in shapes
                                            for seed in spec.seeds.seeds}
    for b in without_av:
        a = twins[key(b)]
        assert (a.steps, a.examples, a.warmup_steps, a.warmup_reference_steps, a.train) == \
            (b.steps, b.examples, b.warmup_steps, b.warmup_reference_steps, b.train)


DEMONSTRATED = 5.0 * 2.0 ** np.arange(6)
"""The demonstrated miles of the with-AV points of the synthetic tables (1.5 decades)."""


def _curve(miles):
    return 1.2 + 3.0 * miles**-0.4


def _transfer_rows(rng, ratio: float, *, share: float = 0.2, noise: float = 0.01, seeds: int = 2) -> list[dict]:
    """A transfer table on known curves: with the AV, AV loss ``1.2 + 3 m^-0.4`` at ``m`` demonstrated
    miles, of which the with-AV runs saw ``m / share`` miles in all; without it, the same loss at
    ``ratio * m`` observed miles, so the demonstrated ratio is ``ratio`` and the all-miles ratio
    ``ratio * share``. Each point ``seeds`` runs with Gaussian seed noise ``noise``; every point also
    has an unchosen shape (not evaluated: no AV loss) and a chosen run that failed."""
    rows = []
    for k, dem in enumerate(DEMONSTRATED):
        budget = 7.8125e9 * 2.0**k
        for variant, x in ((WITH_AV, dem), (WITHOUT_AV, ratio * dem)):
            demonstrated = x if variant == WITH_AV else 0.0
            observed = x * (1 / share - 1) if variant == WITH_AV else x
            base = {"variant": variant, "status": "done", "budget_flops": budget, "layers": 2, "width": 8,
                    "params": 1000, "compute": budget, "miles_demonstrated": demonstrated, "miles_observed": observed,
                    "miles": demonstrated + observed, "compute_optimal": 1, "reason": "vertex", "bracketed": 1}
            for seed in range(seeds):
                loss = _curve(dem) + noise * rng.standard_normal()
                rows.append({**base, "id": f"{variant}-{k}-{seed}", "seed": seed, "loss_av": loss, "loss": loss})
            rows.append({**base, "id": f"{variant}-{k}-failed", "seed": seeds, "status": "failed", "miles": None,
                         "miles_demonstrated": None, "miles_observed": None, "loss_av": None, "loss": None})
            if variant == WITH_AV:
                rows.append({**base, "id": f"{variant}-{k}-other", "seed": 0, "layers": 1, "compute_optimal": 0,
                             "reason": "", "loss_av": None, "loss": None})
    return rows


def test_both_readings_recover_their_ratios_and_the_headline_is_the_chosen_one():
    rows = _transfer_rows(np.random.default_rng(0), 4.0, noise=0.0, seeds=1)
    _, fits = transfer_fits(rows, levels=5)
    assert "error" not in fits and fits["abscissa"] == "demonstrated"
    demonstrated, all_miles = (fits["readings"][r]["headline"] for r in ("demonstrated", "all_miles"))
    assert fits["headline"] == demonstrated
    assert demonstrated["ratio"] == pytest.approx(4.0, rel=1e-6)
    assert all(r == pytest.approx(4.0, rel=1e-6) for r in demonstrated["ratio_over_levels"])
    assert all_miles["ratio"] == pytest.approx(0.8, rel=1e-6)
    assert demonstrated["per_10_observed"] == pytest.approx(2.5, rel=1e-6)
    assert len(fits["readings"]["demonstrated"]["isoloss"]["levels"]) == 5
    assert fits["demonstrated_share"]["overall"] == pytest.approx(0.2)
    points = fits["compute_optimal_runs"][WITH_AV]
    assert len(points) == 6 and {p["seeds"] for p in points} == {1} and {p["loss_av_sd"] for p in points} == {None}
    assert fits["error_model"][WITH_AV]["model"] == "residuals"
    _, other = transfer_fits(rows, levels=5, abscissa="all_miles")
    assert other["headline"] == other["readings"]["all_miles"]["headline"] == all_miles
    text = headline_text(fits)
    assert text.index("demonstrated reading") < text.index("all-miles reading")
    assert "observed miles per demonstrated mile" in text and "observed miles per mile seen with the AV" in text


def test_all_miles_ratio_is_the_demonstrated_ratio_times_the_share():
    """With-AV runs whose miles are a share s demonstrated: the demonstrated ratio is the all-miles
    ratio r over s, at every level and with the same error (the same fit, its abscissa rescaled)."""
    for share in (0.1, 0.25, 0.5):
        _, fits = transfer_fits(_transfer_rows(np.random.default_rng(7), 1.5, share=share), levels=4)
        dem, every = (fits["readings"][r]["isoloss"]["levels"] for r in ("demonstrated", "all_miles"))
        for d, a in zip(dem, every):
            assert d["loss"] == a["loss"]
            assert d["ratio"] == pytest.approx(a["ratio"] / share, rel=1e-6)
            assert d["ratio_sigma_ln"] == pytest.approx(a["ratio_sigma_ln"], rel=1e-5)
        assert fits["demonstrated_share"]["per_point"] == pytest.approx([share] * 6)


def test_same_curves_give_ratio_one_and_the_all_miles_ratio_the_share():
    """No driver gap: the without-AV runs reach at m observed miles what the with-AV ones reach at m
    demonstrated (the same noisy losses): the demonstrated ratio is 1, the all-miles ratio the share."""
    rows = _transfer_rows(np.random.default_rng(3), 1.0, share=0.18)
    losses = {(r["budget_flops"], r["seed"]): r["loss_av"] for r in rows
              if r["variant"] == WITH_AV and r["loss_av"] is not None}
    for row in rows:
        if row["variant"] == WITHOUT_AV and row["loss_av"] is not None:
            row["loss_av"] = losses[(row["budget_flops"], row["seed"])]
    _, fits = transfer_fits(rows, levels=5)
    readings = fits["readings"]
    assert all(r == pytest.approx(1.0, rel=1e-9) for r in readings["demonstrated"]["headline"]["ratio_over_levels"])
    assert all(r == pytest.approx(0.18, rel=1e-9) for r in readings["all_miles"]["headline"]["ratio_over_levels"])


def test_equal_compute_excess_is_the_loss_the_missing_av_costs_per_budget():
    """Without-AV runs of the same shapes and seeds, each 0.05 nats worse on the AV than its seed's
    with-AV twin plus a small per-seed wobble: the excess is 0.05 at every budget, and its error is
    that of the paired differences, not of the (much larger) spread between seeds."""
    rng = np.random.default_rng(11)
    rows = _transfer_rows(rng, 1.0, noise=0.2, seeds=3)
    with_av = {(r["budget_flops"], r["seed"]): r["loss_av"] for r in rows
               if r["variant"] == WITH_AV and r["loss_av"] is not None}
    wobble = {key: 0.001 * rng.standard_normal() for key in with_av}
    for row in rows:
        if row["variant"] == WITHOUT_AV and row["loss_av"] is not None:
            key = (row["budget_flops"], row["seed"])
            row["loss_av"] = with_av[key] + 0.05 + wobble[key]
    excess = transfer_fits(rows, levels=3)[1]["equal_compute"]
    assert len(excess) == len(DEMONSTRATED) and {e["seeds"] for e in excess} == {3}
    for e in excess:
        diffs = [0.05 + wobble[(e["budget_flops"], seed)] for seed in range(3)]
        assert e["excess"] == pytest.approx(np.mean(diffs), abs=1e-12)
        assert e["sigma"] == pytest.approx(np.std(diffs, ddof=1) / np.sqrt(3), rel=1e-9)
        assert e["sigma"] < 0.002  # the paired error, not the 0.2 spread between seeds
    # One seed: no spread to state an error from.
    assert {e["sigma"] for e in transfer_fits(_transfer_rows(np.random.default_rng(1), 1.0, seeds=1), 3)[1][
        "equal_compute"]} == {None}


def test_budgets_without_a_bracketed_vertex_are_left_out_of_the_fits_unless_all_are_asked_for():
    """The two smallest budgets' shapes are their bands' edges (no compute-optimal model there) and
    the without-AV losses there far off its curve: the default fits leave them out and recover the ratio; with
    points = all they are fitted and the ratio is lost."""
    rows = _transfer_rows(np.random.default_rng(2), 4.0, noise=0.0, seeds=1)
    for row in rows:
        if row["budget_flops"] < 2e10:
            row["bracketed"], row["reason"] = 0, "lowest validation loss of band (no minimum bracketed)"
            if row["loss_av"] is not None and row["variant"] == WITHOUT_AV:
                row["loss_av"] += 0.3
    _, fits = transfer_fits(rows, levels=3)
    assert fits["points"] == "bracketed" and fits["left_out"] == [7.8125e9, 1.5625e10]
    assert len(fits["compute_optimal_runs"][WITH_AV]) == len(fits["compute_optimal_runs"][WITHOUT_AV]) == 4
    assert fits["headline"]["ratio"] == pytest.approx(4.0, rel=1e-6)
    assert len(fits["equal_compute"]) == 6  # every budget
    _, every = transfer_fits(rows, levels=3, points_rule="all")
    assert every["left_out"] == [] and len(every["compute_optimal_runs"][WITH_AV]) == 6
    assert every["headline"]["ratio"] != pytest.approx(4.0, rel=0.05)
    with pytest.raises(ConfigError, match=r"transfer\.points must be one of bracketed, all"):
        build_spec({"transfer": {"points": "some"}})


def test_seed_error_pools_the_within_point_spread():
    points = [{"seeds": 2, "loss_av_sd": 0.1}, {"seeds": 2, "loss_av_sd": 0.2}, {"seeds": 3, "loss_av_sd": 0.3},
              {"seeds": 1, "loss_av_sd": None}]
    sigma, model = seed_error(points)
    pooled = np.sqrt((0.01 + 0.04 + 2 * 0.09) / 4)
    assert model["model"] == "seeds" and model["dof"] == 4 and model["pooled_sd"] == pytest.approx(pooled)
    np.testing.assert_allclose(sigma, pooled / np.sqrt([2, 2, 3, 1]))
    assert seed_error([{"seeds": 1, "loss_av_sd": None}] * 4) == (None, seed_error([])[1])


def test_one_seed_fits_as_unit_weights_scaled_by_chi2():
    rows = _transfer_rows(np.random.default_rng(5), 3.0, seeds=1)
    _, fits = transfer_fits(rows, levels=3)
    a, b = ([r for r in rows if r["variant"] == v and r["loss_av"] is not None] for v in (WITH_AV, WITHOUT_AV))
    expected = isoloss([r["miles_demonstrated"] for r in a], [r["loss_av"] for r in a],
                       [r["miles_observed"] for r in b], [r["loss_av"] for r in b], n_levels=3)
    assert fits["readings"]["demonstrated"]["isoloss"]["levels"] == expected.levels
    assert fits["readings"]["demonstrated"]["isoloss"]["a"]["fit"]["covariance"] == "scaled"


def test_birge_widens_only_a_fit_whose_scatter_exceeds_its_sigmas():
    rng = np.random.default_rng(2)
    y = _curve(DEMONSTRATED) + 0.01 * rng.standard_normal(6)
    y_b = _curve(DEMONSTRATED / 2) + 0.01 * rng.standard_normal(6)
    for sigma, widened in ((0.001, True), (0.1, False)):
        plain = isoloss(DEMONSTRATED, y, 2 * DEMONSTRATED, y_b, sigma_a=np.full(6, sigma), sigma_b=np.full(6, sigma))
        birge = isoloss(DEMONSTRATED, y, 2 * DEMONSTRATED, y_b, sigma_a=np.full(6, sigma), sigma_b=np.full(6, sigma),
                        birge=True)
        for fit, fit_birge in ((plain.fit_a, birge.fit_a), (plain.fit_b, birge.fit_b)):
            factor = fit.chi2 / fit.dof
            assert (factor > 1) == widened
            np.testing.assert_allclose(fit_birge.cov, fit.cov * max(1.0, factor), rtol=1e-12)
            assert fit_birge.covariance == ("scaled" if widened else "absolute")


DRAWS = 200
TOLERANCE = 3 * np.sqrt(0.68 * 0.32 / DRAWS)
"""Three standard errors of a proportion 0.68 measured on DRAWS draws: the window rejects a 1σ off by 25 %
(coverage 0.55 or 0.79)."""


def test_ratio_error_covers_the_true_ratio_at_the_stated_rate():
    """Two seeds per point, seed noise 0.01 (the curves fall by 1.1 over the range): the headline
    ratio's 1σ (pooled seed SEM, Birge-widened) covers the true ratio in about 68 % of the draws."""
    hits = []
    for draw in range(DRAWS):
        _, fits = transfer_fits(_transfer_rows(np.random.default_rng(1000 + draw), 4.0), levels=5)
        assert fits["error_model"][WITH_AV]["model"] == "seeds"
        head = fits["headline"]
        hits.append(abs(np.log(head["ratio"] / 4.0)) < head["ratio_sigma_ln"])
    assert abs(np.mean(hits) - 0.68) < TOLERANCE


def test_isoloss_without_a_common_loss_range_says_why():
    rows = _transfer_rows(np.random.default_rng(0), 4.0)
    for row in rows:
        if row["variant"] == WITHOUT_AV and row["loss_av"] is not None:
            row["loss_av"] += 5.0
    _, fits = transfer_fits(rows, levels=5)
    assert "headline" not in fits and "do not overlap" in fits["error"]
    assert "no iso-loss ratio" in headline_text(fits)


def test_report_section_reads_the_transfer_results(tmp_path):
    folder = StudyFolder(tmp_path)
    assert report_section(folder, tmp_path / "figures", ("png",)) is None
    rows = _transfer_rows(np.random.default_rng(0), 3.0)
    _, fits = transfer_fits(rows, levels=5)
    folder.transfer.mkdir()
    (folder.transfer / ROWS_JSON).write_text(json.dumps(rows))
    (folder.transfer / FITS_JSON).write_text(json.dumps(fits))
    section = report_section(folder, tmp_path / "figures", ("png", "svg"))
    assert section.key == "transfer" and section.fits["headline"]["ratio"] == pytest.approx(3.0, rel=0.1)
    stems = {p.stem for p in section.figures}
    assert stems == {"transfer_loss_vs_compute", "transfer_isoloss_demonstrated", "transfer_isoloss_all_miles"}
    assert all(p.stat().st_size > 1000 for p in section.figures) and set(section.captions) == stems
    assert all(f"observed per {unit}" in section.body_html for unit in ("demonstrated mile", "mile seen with the AV"))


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
    # Every main-study run has a row (12), and each budget's compute-optimal shape one without the AV (4).
    assert "transfer: 16/16 runs done, 0 failed" in out
    with open(study / "transfer" / "transfer.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 16 and {r["variant"] for r in rows} == {WITH_AV, WITHOUT_AV}
    for row in rows:
        assert float(row["miles"]) > 0
        if row["variant"] == WITHOUT_AV:
            assert float(row["miles_demonstrated"]) == 0 and row["run_dir"].startswith(str(study / "transfer"))
            assert int(row["compute_optimal"]) == 1
        else:
            assert float(row["miles_demonstrated"]) > 0
        if int(row["compute_optimal"]):
            assert float(row["loss_av"]) > 0 and row["reason"]
            if row["variant"] == WITH_AV:
                # The zero-shot evaluation of a run on its own data is the trainer's validation pass.
                assert float(row["loss"]) == pytest.approx(float(row["own_val_loss"]), rel=1e-6)
        else:
            assert row["loss_av"] == "" and row["reason"] == ""
    chosen = {(r["budget_flops"], r["layers"], r["width"]) for r in rows if int(r["compute_optimal"])}
    assert len(chosen) == 4 and sum(int(r["compute_optimal"]) for r in rows) == 8  # one per variant and budget
    fits = json.loads((study / "transfer" / "fits.json").read_text())
    assert ("headline" in fits) != ("error" in fits)
    report = (study / "report" / "report.html").read_text()
    assert "Cross-agent transfer" in report
    # A second pass redoes nothing: every run is found done, the zero-shot losses are cached.
    assert main(["study", "transfer", str(study), "--quiet"]) == 0
    assert "transfer: 16/16 runs done" in capsys.readouterr().out


def test_transfer_on_a_study_with_unfinished_runs_is_refused(tmp_path, capsys):
    from motionscale.study.plan import data_digest

    spec = preset_spec("cpu-mini-transfer")
    (tmp_path / "spec.toml").write_text(spec.to_toml())
    assert main(["study", "transfer", str(tmp_path)]) == 2
    assert "study run --out" in capsys.readouterr().err  # no data yet
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "ready.json").write_text(json.dumps({"digest": data_digest(spec)}))
    assert main(["study", "transfer", str(tmp_path)]) == 2
    assert "80 of the study's 80 runs are not done" in capsys.readouterr().err
