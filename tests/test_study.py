"""`motionscale study`: spec refusals, plan determinism, the lock, a killed study resumed to the same
runs table, a failed run that does not stop the study, the submitit executor (its local cluster),
and the report on a synthetic runs table with known exponents, checked in headless Chromium."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from motionscale.cli import main
from motionscale.errors import ConfigError
from motionscale.study.plan import plan_study
from motionscale.study.folder import StudyFolder
from motionscale.study.spec import PRESETS, build_spec, load_spec, preset_spec

TINY = {
    "name": "tiny",
    "data": {"synth_scenarios": 12, "synth_segment_seconds": 12.0, "max_agents": 16, "max_roadgraph_segments": 32,
             "max_traffic_lights": 4, "val_fraction": 0.25, "workers": 1},
    "grid": {"width_multiple": 4, "sizes_per_budget": 3, "max_layers": 1},
    "budgets": {"flops": [7.5e8]},
    "window": {"guess_params": 1000.0, "guess_compute": 7.5e8, "half_width_decades": 0.3, "widen_sizes": 0},
    # fp32 fixed: "auto" picks per shape from a timing, which may differ between the tests' studies.
    # Its 54 training examples are seen up to 9 times: the mechanics, not the results, are tested.
    "recipe": {"batch": 4, "peak_lr": 3e-3, "min_lr": 3e-4, "log_every": 5, "precision": "fp32",
               "allow_over_max_epochs": True},
    "evaluation": {"open_loop": "none"},
}
LOSS_COLUMNS = ("params", "examples", "compute", "steps", "precision", "loss", "loss_av", "loss_vehicle", "train_loss")


def _toml(values: dict, shards: Path | None = None) -> str:
    lines = [f'name = "{values["name"]}"']
    for section, table in values.items():
        if section == "name":
            continue
        table = dict(table)
        if section == "data" and shards is not None:
            table = {"shards": str(shards)}
        lines.append(f"[{section}]")
        for key, value in table.items():
            lines.append(f"{key} = {json.dumps(value)}")
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def tiny_spec(tmp_path_factory) -> Path:
    """A tiny study's spec, its SUMO data made once by a first study (the reference table)."""
    root = tmp_path_factory.mktemp("study")
    spec = root / "tiny.toml"
    spec.write_text(_toml(TINY))
    assert main(["study", "run", str(spec), "--out", str(root / "reference"), "--quiet"]) == 0
    return spec


def _table(study: Path) -> list[dict]:
    """The runs table by config (ids hash the data spec too, and the tests share one data folder)."""
    with open(study / "runs.csv") as handle:
        return sorted(({k: row[k] for k in LOSS_COLUMNS} for row in csv.DictReader(handle)),
                      key=lambda row: float(row["params"]))


def _shards_spec(tiny_spec: Path, tmp_path: Path, name: str = "shared.toml") -> Path:
    """The tiny spec on the reference study's prepared shards (data made once for every test)."""
    spec = tmp_path / name
    spec.write_text(_toml(TINY, shards=tiny_spec.parent / "reference" / "data" / "shards"))
    return spec


def test_spec_refuses_unknown_and_out_of_range_fields_by_name(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"recipe\.batchsize"):
        build_spec({"recipe": {"batchsize": 4}})
    with pytest.raises(ConfigError, match=r"\[budget\]|budget"):
        build_spec({"budget": {"flops": [1e12]}})
    with pytest.raises(ConfigError, match=r"grid\.sizes_per_budget"):
        build_spec({"grid": {"sizes_per_budget": 2}})
    with pytest.raises(ConfigError, match=r"budgets\.flops must be a list"):
        build_spec({"budgets": {"flops": 1e12}})
    bad = tmp_path / "bad.toml"
    bad.write_text('[recipe]\nprecision = "fp8"\n')
    assert main(["study", "plan", str(bad), "--no-calibration"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "recipe.precision" in err[0]


def test_presets_resolve_and_round_trip_through_toml(tmp_path):
    for name in PRESETS:
        spec = preset_spec(name)
        path = tmp_path / f"{name}.toml"
        path.write_text(spec.to_toml())
        assert load_spec(path) == spec
    mini = preset_spec("cpu-mini")
    assert len(mini.budgets.flops) >= 3 and mini.grid.sizes_per_budget >= 5 and not mini.data.shards
    paper = plan_study(preset_spec("paper"))
    assert len(paper) == 84 and {r.train["batch"] for r in paper} == {512}


def test_plan_is_deterministic_and_ids_follow_the_resolved_config(capsys):
    spec = preset_spec("cpu-mini")
    first, second = plan_study(spec), plan_study(spec)
    assert [r.id for r in first] == [r.id for r in second]
    assert len({r.id for r in first}) == len(first)
    changed = plan_study(build_spec({"preset": "cpu-mini", "recipe": {"peak_lr": 1e-3}}))
    assert not {r.id for r in changed} & {r.id for r in first}
    for budget in spec.budgets.flops:
        band = [r for r in first if r.budget_flops == budget]
        assert len(band) == spec.grid.sizes_per_budget
        # Every run of a band warms up against the band's shortest run.
        assert {r.warmup_reference_steps for r in band} == {min(r.steps for r in band)}
        assert all(abs(r.examples * r.train_flops_per_example / budget - 1) < 0.05 for r in band)
    assert main(["study", "plan", "--preset", "cpu-mini", "--json", "--no-calibration"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in payload["runs"]] == [r.id for r in first]
    assert {"id", "layers", "width", "params", "budget_flops", "examples", "epochs", "steps"} <= set(payload["runs"][0])


# A study folder records its spec's digest and names its runs by their ids: the presets' resolved
# TOML, digests and plans (sha256 of the runs' JSON, keys sorted) must not move.
PRESET_PINS = {
    "": ("b4045266d5667ad4", "89a8bb01da9f0a0d", "57e4693c33428cfc"),
    "cpu-mini": ("ebec2c911157c520", "59fe4a8622255e84", "6682aeed306d4bf4"),
    "cpu-mini-transfer": ("127e85462010ecf6", "1f6a8941472b2801", "8b0a04d07d10b72b"),
    "paper": ("53b3c40cd34f4b2c", "358a2727308c448f", "89fa98fdb062e119"),
    "gpu-quick": ("992e43cd664ddb35", "01c216a37ffcbc08", "68aa1d7a5be39635"),
}


def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def test_presets_keep_their_spec_text_digest_and_plan():
    assert set(PRESET_PINS) == {"", *PRESETS}
    for name, (digest, toml, plan) in PRESET_PINS.items():
        spec = preset_spec(name) if name else build_spec({})
        assert (spec.digest(), _sha(spec.to_toml())) == (digest, toml), name
        assert _sha(json.dumps([r.to_dict() for r in plan_study(spec)], sort_keys=True)) == plan, name


def test_recipe_is_train_config_settings_checked_by_train_config(tmp_path):
    for name, section in (("layers", "grid"), ("width", "grid"), ("seed", "seeds"), ("budget_flops", "budgets"),
                          ("data", "data"), ("out", "folder"), ("warmup_reference_steps", "band")):
        with pytest.raises(ConfigError, match=rf"recipe\.{name} is not the recipe's to set: .*{section}"):
            build_spec({"recipe": {name: 1}})
    for values, message in (({"min_lr": 1.0}, r"recipe\.min_lr \(1\.0\) must be in \(0, peak_lr"),
                            ({"batch": 0}, r"recipe\.batch must be >= 1"), ({"beta1": 1.5}, r"recipe\.beta1"),
                            ({"compile": "yes"}, r"recipe\.compile must be true or false"),
                            ({"device": "tpu"}, r"recipe\.device must be auto, cpu or cuda"),
                            ({"max_epochs": 0}, r"recipe\.max_epochs must be > 0")):
        with pytest.raises(ConfigError, match=message):
            build_spec({"recipe": values})
    mini = build_spec({"preset": "cpu-mini"})
    # A setting at TrainConfig's default is the spec without it; another value is another spec and other runs.
    assert build_spec({"preset": "cpu-mini", "recipe": {"beta2": 0.95, "peak_lr": 2e-3}}) == mini
    tuned = build_spec({"preset": "cpu-mini", "recipe": {"beta2": 0.9, "checkpoint_every_s": 60}})
    assert tuned.digest() != mini.digest() and "beta2 = 0.9\ncheckpoint_every_s = 60.0\n" in tuned.to_toml()
    path = tmp_path / "tuned.toml"
    path.write_text(tuned.to_toml())
    assert load_spec(path) == tuned
    runs, base = plan_study(tuned), plan_study(mini)
    assert [{**r.train, "beta2": 0.95, "checkpoint_every_s": 900.0} for r in base] == \
        [{**r.train, "checkpoint_every_s": 900.0, "beta2": 0.95} for r in runs]
    assert not {r.id for r in runs} & {r.id for r in base}
    assert {r.train["batch"] for r in base} == {mini.recipe.batch} == {16} and mini.recipe.precision == "auto"


def test_data_step_prepares_the_sources_as_data_prepare_does(data_dir, tmp_path, capsys):
    from motionscale.study.data import data_ready, prepare_data
    from motionscale.study.plan import data_digest

    spec = build_spec({"data": {"sources": [str(data_dir / "womd")], "workers": 1}})
    folder = StudyFolder(tmp_path / "study")
    shards = prepare_data(spec, folder, quiet=True)
    assert shards == tmp_path / "study" / "data" / "shards" and data_ready(spec, folder)
    assert json.loads(folder.data_ready.read_text()) == {"digest": data_digest(spec), "shards": str(shards)}
    assert capsys.readouterr().out.startswith("wrote 3 examples")
    d = spec.data
    assert main(["data", "prepare", str(data_dir / "womd"), "--preset", d.example_preset, "--out",
                 str(tmp_path / "cli"), "--val-fraction", str(d.val_fraction), "--workers", "1", "--window-stride",
                 str(d.window_stride_s), "--max-agents", str(d.max_agents), "--max-roadgraph-segments",
                 str(d.max_roadgraph_segments), "--max-traffic-lights", str(d.max_traffic_lights),
                 "--no-progress"]) == 0
    ours, cli = (json.loads((folder / "manifest.json").read_text()) for folder in (shards, tmp_path / "cli"))
    assert ours["config_hash"] == cli["config_hash"] and ours["counts"] == cli["counts"]
    for shard in ours["shards"]:
        assert (shards / "shards" / shard["file"]).read_bytes() == (tmp_path / "cli" / "shards" / shard["file"]).read_bytes()
    capsys.readouterr()
    assert prepare_data(spec, folder, quiet=True) == shards and capsys.readouterr().out == ""


def test_second_study_run_on_a_locked_folder_exits_2_naming_the_holder(tmp_path, capsys):
    with StudyFolder(tmp_path / "study").lock():
        assert main(["study", "run", "--preset", "cpu-mini", "--out", str(tmp_path / "study"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and f"in use by pid {os.getpid()}" in err


def test_rerun_of_a_finished_study_redoes_nothing(tiny_spec, capsys):
    reference = tiny_spec.parent / "reference"
    stamps = {p: p.stat().st_mtime_ns for p in reference.glob("runs/*/summary.json")}
    assert len(stamps) == 3
    assert main(["study", "run", "--out", str(reference), "--quiet"]) == 0
    assert {p: p.stat().st_mtime_ns for p in reference.glob("runs/*/summary.json")} == stamps
    assert "3/3 runs done, 0 failed" in capsys.readouterr().out


def test_killed_study_resumes_to_the_same_runs_table(tiny_spec, tmp_path):
    spec = _shards_spec(tiny_spec, tmp_path)
    study = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "motionscale.cli", "study", "run", str(spec), "--out", str(study),
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not any(
            (p.parent / "summary.json").exists() is False for p in study.glob("runs/*/checkpoint.pt")):
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = [p.parent for p in study.glob("runs/*/checkpoint.pt") if not (p.parent / "summary.json").exists()]
    assert partial, "the study was not caught mid-run"
    time.sleep(0.5)  # the workers get SIGKILL with their parent
    assert main(["study", "run", "--out", str(study), "--quiet"]) == 0
    assert _table(study) == _table(tiny_spec.parent / "reference")
    assert all(row["loss"] for row in _table(study))
    rows = list(csv.DictReader(open(study / "runs.csv")))
    assert all(float(row["miles_demonstrated"]) > 0 and float(row["miles_observed"]) > 0 for row in rows)


def test_failed_run_is_recorded_and_the_study_goes_on(tiny_spec, tmp_path, capsys):
    spec = _shards_spec(tiny_spec, tmp_path)
    study = tmp_path / "failing"
    victim = plan_study(load_spec(spec))[1].id
    (study / "runs" / victim).mkdir(parents=True)
    (study / "runs" / victim / "checkpoint.pt").write_bytes(b"not a checkpoint")  # a corrupted disk, say
    assert main(["study", "run", str(spec), "--out", str(study), "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "2/3 runs done, 1 failed" in out
    rows = {row["id"]: row for row in csv.DictReader(open(study / "runs.csv"))}
    assert rows[victim]["status"] == "failed" and rows[victim]["error"]
    assert [row["status"] for i, row in rows.items() if i != victim] == ["done", "done"]
    # A later run skips the failed one unless asked to retry it.
    assert main(["study", "run", "--out", str(study), "--quiet"]) == 1


def test_slurm_executor_through_submitits_local_cluster(tiny_spec, tmp_path):
    spec = _shards_spec(tiny_spec, tmp_path)
    study = tmp_path / "slurm"
    assert main(["study", "run", str(spec), "--out", str(study), "--executor", "slurm", "--cluster", "local",
                 "--quiet"]) == 0
    assert _table(study) == _table(tiny_spec.parent / "reference")
    assert list((study / "slurm").glob("*_submission.sh")) or list((study / "slurm").iterdir())


def _synthetic_study(folder: Path, seed: int = 0):
    from motionscale.scaling.synthetic import ChinchillaLaw, isoflop_runs
    from motionscale.scaling.table import write_runs_csv

    law = ChinchillaLaw()
    runs = isoflop_runs(law, np.geomspace(1e18, 1e21, 4), runs_per_band=9, noise=0.002,
                        rng=np.random.default_rng(seed))
    n = len(runs["params"])
    write_runs_csv(folder / "runs.csv", {"id": [f"r{i}" for i in range(n)], "status": ["done"] * n, **runs,
                                         "min_ade": runs["loss"] * 0.7, "wade": runs["loss"] * 1.3})
    return law


@pytest.fixture(scope="module")
def synthetic_report(tmp_path_factory):
    """``study report`` on a runs table drawn from a known law (4 budgets x 9 sizes)."""
    from motionscale.study.report import write_report

    folder = tmp_path_factory.mktemp("synthetic")
    law = _synthetic_study(folder)
    return law, write_report(StudyFolder(folder), bootstrap=4, formats=("png", "svg"))


def test_report_recovers_known_exponents_from_a_synthetic_table(synthetic_report):
    law, paths = synthetic_report
    fits = json.loads(Path(paths["fits"]).read_text())
    # The fits the report gave before its split into fits, figures and page (test_study_folder.py).
    assert fits == json.loads((Path(__file__).parent / "data" / "study_folder" / "expected" / "synthetic_fits.json")
                              .read_text())
    for key, truth in (("n_opt", law.n_opt_exponent), ("d_opt", law.d_opt_exponent)):
        assert abs(fits[key]["exponent"] - truth) < 3 * fits[key]["error"] + 0.01, (key, fits[key], truth)
    assert [b["usable"] for b in fits["bands"]] == [True] * 4
    assert {"budget", "usable", "n_opt", "d_opt", "flags"} <= set(fits["bands"][0])
    assert fits["parametric"]["n_opt_exponent"] == pytest.approx(law.n_opt_exponent, abs=0.05)
    assert set(fits["open_loop"]) == {"min_ade", "wade"}
    stems = {Path(p).stem for p in paths["figures"]}
    assert {"bands_params", "bands_examples", "optimal_params", "optimal_examples", "optimal_loss",
            "optimal_min_ade", "optimal_wade", "optimal_params_by_metric"} <= stems


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="chromium is not installed here (.ci/run installs it with apt-get; "
                                                 "this machine could not)")
def test_html_report_renders_in_headless_chromium(synthetic_report, tmp_path):
    import matplotlib.image

    _, paths = synthetic_report
    html_path = Path(paths["html"])
    pngs = [p for p in paths["figures"] if p.endswith(".png")]
    assert len(pngs) >= 10 and all(Path(p).with_suffix(".svg").exists() for p in pngs)
    flags = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
             f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run(flags + ["--virtual-time-budget=5000", "--dump-dom", html_path.as_uri()],
                         capture_output=True, text=True, timeout=120).stdout
    assert f"figures loaded: {len(pngs)}/{len(pngs)}" in dom
    shot = tmp_path / "shot.png"
    subprocess.run(flags + ["--window-size=1200,2400", f"--screenshot={shot}", html_path.as_uri()],
                   capture_output=True, timeout=120, check=True)
    pixels = matplotlib.image.imread(shot)[..., :3]
    assert pixels.std() > 0.05 and (pixels < 0.5).mean() > 0.005  # text and plots, not a blank page


@pytest.mark.slow
def test_cpu_mini_study_finds_iso_flop_vertices_inside_its_sizes(tmp_path):
    """The README's main job (about 20 minutes on 2 idle cores)."""
    study = tmp_path / "mini"
    started = time.time()
    assert main(["study", "run", "--preset", "cpu-mini", "--out", str(study), "--report", "--quiet"]) == 0
    fits = json.loads((study / "report" / "fits.json").read_text())
    inside = [b for b in fits["bands"] if "vertex_outside_range" not in b["flags"] and b["n_opt"] is not None]
    assert len(inside) >= 3, fits["bands"]
    assert fits["n_opt"] is not None and fits["d_opt"] is not None
    print(f"cpu-mini: {time.time() - started:.0f} s, load {os.getloadavg()}")


def test_run_refuses_a_plan_beyond_max_epochs_before_any_run_trains(tiny_spec, tmp_path, capsys):
    recipe = {k: v for k, v in TINY["recipe"].items() if k != "allow_over_max_epochs"}
    spec = tmp_path / "repeats.toml"
    spec.write_text(_toml({**TINY, "recipe": recipe}, shards=tiny_spec.parent / "reference" / "data" / "shards"))
    study = tmp_path / "study"
    assert main(["study", "run", str(spec), "--out", str(study), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(r"recipe\.max_epochs: [1-3] of 3 planned runs would see their \d+ unique", err[0])
    assert not list(study.glob("runs/*/job.json")) and not list(study.glob("runs/*/summary.json"))
