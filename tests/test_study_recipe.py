"""The report's recipe where a preset claims it (the paper preset's warm-up, model family, data and
plan), the epoch limit every plan is held to, the plain mode shares of a study's evaluations, and the
gpu-quick preset's size."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.cli import main
from motionscale.errors import ConfigError
from motionscale.study.plan import (JobTarget, calibrate, estimate_seconds, estimated_unique_examples,
                                    over_max_epochs, params_of, plan_study, shape_for)
from motionscale.study.spec import build_spec, load_spec, preset_spec

REPORT_TRAIN_EXAMPLES = 541e6
"""The report's Table 1."""
REPORT_SIZES = (0.9e6, 118e6)
"""The report's §4: "84 models ranging in size from 900K to 118M parameters"."""


def test_the_paper_preset_plans_the_reports_grid_and_recipe():
    spec = preset_spec("paper")
    runs = plan_study(spec)
    assert len(runs) == 84 and len(spec.budgets.flops) == 7
    assert max(spec.budgets.flops) / min(spec.budgets.flops) > 100  # "more than two orders of magnitude"
    # 3000 warm-up steps in every run: no cap, and every run longer than its warm-up.
    assert {r.warmup_steps for r in runs} == {3000} and min(r.steps for r in runs) > 3000
    # Encoder and decoder grow together (one L for both stacks) at width/depth 8 or 16 exactly.
    assert {r.width / r.layers for r in runs} == {8.0, 16.0}
    assert all(r.params == 28 * r.layers * r.width**2 for r in runs)
    smallest, largest = min(r.params for r in runs), max(r.params for r in runs)
    assert abs(math.log(smallest / REPORT_SIZES[0])) < 0.05 and abs(math.log(largest / REPORT_SIZES[1])) < 0.05
    for budget in spec.budgets.flops:
        assert len({(r.layers, r.width) for r in runs if r.budget_flops == budget}) == 12
    # Its data is the report's 541M training examples, so no run repeats them.
    train, _ = estimated_unique_examples(spec)
    assert REPORT_TRAIN_EXAMPLES <= train < 1.001 * REPORT_TRAIN_EXAMPLES
    assert max(r.examples for r in runs) < train and over_max_epochs(spec, runs, train) == []


@settings(max_examples=60, deadline=None)
@given(st.floats(1e3, 1e9), st.sampled_from([(8, 16), (16,), (8,), (4, 8, 16)]), st.integers(1, 6))
def test_exact_ratio_shapes_are_the_nearest_free_family_member(target, ratios, tens_of_layers):
    spec = build_spec({"grid": {"exact_ratios": list(ratios), "min_layers": 1, "max_layers": 10 * tens_of_layers}})
    family = [(layers, r * layers) for r in ratios for layers in range(1, 10 * tens_of_layers + 1)]
    distance = {s: abs(math.log(params_of(*s) / target)) for s in family}
    first = shape_for(target, spec)
    assert first in family and distance[first] == min(distance.values())
    second = shape_for(target, spec, {first})
    assert second != first and distance[second] == min(d for s, d in distance.items() if s != first)


def test_plans_beyond_max_epochs_are_refused_by_name_unless_allowed():
    small = build_spec({"preset": "paper", "data": {"synth_scenarios": 100000}})
    runs = plan_study(small)
    train, _ = estimated_unique_examples(small)
    worst = max(runs, key=lambda r: r.examples)
    with pytest.raises(ConfigError) as refused:
        over_max_epochs(small, runs, train)
    message = str(refused.value)
    assert "\n" not in message and message.startswith("recipe.max_epochs: 84 of 84 planned runs")
    assert f"{worst.id} (L{worst.layers} d{worst.width}, C {worst.budget_flops:.3g}): " \
           f"{worst.examples / train:.1f}" in message and "more than 4 times" in message
    assert "recipe.allow_over_max_epochs = true" in message and "and 76 more" in message
    allowed = build_spec({"preset": "paper", "data": {"synth_scenarios": 100000},
                          "recipe": {"allow_over_max_epochs": True}})
    lines = over_max_epochs(allowed, plan_study(allowed), train)
    assert len(lines) == 84 and lines[0].startswith(f"run {worst.id} ")
    # The limit is "more than": a run at exactly max_epochs is planned; unknown data (0) is not judged.
    at_limit = max(r.examples for r in runs) / small.recipe.max_epochs
    assert over_max_epochs(small, [worst], math.ceil(at_limit)) == []
    assert over_max_epochs(small, runs, 0) == []


def test_study_plan_refuses_and_warns_on_the_command_line(tmp_path, capsys):
    spec = tmp_path / "small.toml"
    spec.write_text('preset = "paper"\n[data]\nsynth_scenarios = 100000\n')
    assert main(["study", "plan", str(spec), "--no-calibration"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "recipe.max_epochs: 84 of 84 planned runs" in err[0]
    spec.write_text('preset = "paper"\n[data]\nsynth_scenarios = 100000\n[recipe]\nallow_over_max_epochs = true\n')
    assert main(["study", "plan", str(spec), "--no-calibration", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert len(payload["warnings"]) == 84 and payload["spec"]["recipe"]["allow_over_max_epochs"] is True
    for name in ("cpu-mini", "cpu-mini-transfer", "gpu-quick", "paper"):
        assert main(["study", "plan", "--preset", name, "--no-calibration", "--json"]) == 0, name
        assert json.loads(capsys.readouterr().out)["warnings"] == [], name


def test_new_settings_are_written_only_where_given_and_read_back(tmp_path):
    mini = preset_spec("cpu-mini")
    text = mini.to_toml()
    assert "exact_ratios" not in text and "score_temperature" not in text and "allow_over_max_epochs" not in text
    given = build_spec({"preset": "cpu-mini", "grid": {"exact_ratios": [8, 16]},
                        "evaluation": {"score_temperature": 0.5}, "recipe": {"allow_over_max_epochs": True}})
    text = given.to_toml()
    assert "exact_ratios = [8, 16]" in text and "score_temperature = 0.5" in text
    assert "allow_over_max_epochs = true" in text and given.digest() != mini.digest()
    path = tmp_path / "given.toml"
    path.write_text(text)
    assert load_spec(path) == given
    # The run ids hash what the runs compute: the epoch override and the scoring are not part of it.
    plain = build_spec({"preset": "cpu-mini", "evaluation": {"score_temperature": 0.5},
                        "recipe": {"allow_over_max_epochs": True}})
    assert [r.id for r in plan_study(plain)] == [r.id for r in plan_study(mini)]
    for values, field in (({"grid": {"exact_ratios": [8, 8]}}, r"grid\.exact_ratios"),
                          ({"grid": {"exact_ratios": [0]}}, r"grid\.exact_ratios"),
                          ({"evaluation": {"score_temperature": 0.0}}, r"evaluation\.score_temperature"),
                          ({"recipe": {"allow_over_max_epochs": 1}}, r"recipe\.allow_over_max_epochs")):
        with pytest.raises(ConfigError, match=field):
            build_spec(values)


def test_study_evaluations_use_the_plain_shares_unless_the_spec_sets_a_temperature(tmp_path):
    from motionscale.study.folder import StudyFolder
    from motionscale.study.runner import _job
    from motionscale.study.worker import evaluation_settings

    folder = StudyFolder(tmp_path / "study")
    for values, temperature in (({}, 1.0), ({"evaluation": {"score_temperature": 0.5}}, 0.5)):
        spec = build_spec({"preset": "cpu-mini", **values})
        run = plan_study(spec)[0]
        assert run.open_loop
        _job(spec, run, folder, tmp_path / "shards", 1, {"precision": "fp32"}, None)
        paths = folder.run(run.id)
        job = json.loads(paths.job.read_text())
        assert evaluation_settings(paths, job).aggregation_config().score_temperature == temperature
    del job["evaluate"]["score_temperature"]  # a job written before the setting existed: the plain shares
    assert evaluation_settings(paths, job).aggregation_config().score_temperature == 1.0


def test_the_runs_table_says_the_score_temperature_of_each_evaluation(tmp_path):
    from motionscale.study.collect import study_rows
    from motionscale.study.folder import StudyFolder

    shutil.copytree(Path(__file__).parent / "data" / "study_folder" / "tiny", tmp_path / "tiny")
    folder = StudyFolder(tmp_path / "tiny")
    first, *rest = folder.plan()
    displacement = {"all": {"min_ade": 1.0, "min_fde": 2.0, "wade": 1.5}}
    (folder.run(first.id).evaluation).write_text(json.dumps({"settings": {"score_temperature": 0.5},
                                                             "metrics": {"displacement": displacement}}))
    rows = {row["id"]: row for row in study_rows(folder)}
    assert rows[first.id]["score_temperature"] == 0.5 and rows[first.id]["wade"] == 1.5
    assert all("score_temperature" not in rows[r.id] for r in rest)  # not evaluated: no temperature


def test_gpu_quick_fits_eight_minutes_of_one_h100_by_the_plans_estimate():
    from motionscale.study.gpus import gpu_type

    spec = preset_spec("gpu-quick")
    runs = plan_study(spec)
    assert len(spec.budgets.flops) >= 3 and spec.grid.sizes_per_budget >= 5 and len(runs) >= 15
    assert spec.execution.executor == "local" and spec.window.widen_sizes == 0
    train, validation = estimated_unique_examples(spec)
    assert over_max_epochs(spec, runs, train) == []
    h100 = JobTarget("cuda", gpu_type("h100"), 1, 1, spec.execution.gpu_mfu)
    timings = calibrate(spec, runs, threads=1, target=h100)
    total = sum(estimate_seconds(r, timings, "bf16", validation, spec.recipe.batch) for r in runs)
    assert 0 < total <= 8 * 60


def _finished_band(tmp_path: Path, spec, losses_by_size) -> tuple:
    """A study folder whose one band's runs are done with the given loss per run (smallest size first)."""
    from motionscale.io import write_json
    from motionscale.study.folder import StudyFolder

    folder = StudyFolder(tmp_path / "study")
    folder.root.mkdir()
    folder.bind(spec)
    runs = sorted(folder.current_plan(spec), key=lambda r: r.params)
    for run, loss in zip(runs, losses_by_size):
        folder.run(run.id).root.mkdir(parents=True)
        write_json(folder.run(run.id).summary, {"val_loss": loss})
    return folder, runs


def test_a_widening_past_the_epoch_limit_is_left_out_not_refused_after_the_band_trained(tmp_path):
    from motionscale.study.runner import _widen

    spec = build_spec({"grid": {"width_multiple": 2, "sizes_per_budget": 4, "max_layers": 1},
                       "budgets": {"flops": [2.5e11]}, "evaluation": {"open_loop": "none"},
                       "window": {"guess_params": 4e3, "guess_compute": 2.5e11, "half_width_decades": 0.3,
                                  "widen_sizes": 1, "max_widenings": 1},
                       "recipe": {"batch": 16, "max_epochs": 5.0}})
    folder, runs = _finished_band(tmp_path, spec, [1.0, 1.1, 1.2, 1.3])  # the minimum at the small edge
    smaller = max(r.examples for r in runs)  # a smaller model than all of them sees more examples still
    unique = math.ceil(smaller / spec.recipe.max_epochs)  # every run fits the limit; the added size would not
    assert over_max_epochs(spec, runs, unique) == []
    notes, widened = _widen(spec, folder, runs, unique)
    assert not widened and folder.widenings() == {}
    assert len(notes) == 1 and "not adding" in notes[0] and "recipe.max_epochs 5" in notes[0]
    # With room for it, the same band is widened.
    notes, widened = _widen(spec, folder, runs, 100 * unique)
    assert widened and "adding" in notes[0] and len(folder.widenings()["250000000000.0"]) == 1
