"""Issue 13 (the non-training part): bad settings, bad inputs, unwritable outputs and killed runs
give one line and exit 2, or a result that says what happened — never a traceback or a silently
wrong number."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from motionscale.cli import main
from motionscale.data.sources import read_scenes, write_scenes
from motionscale.errors import SchemaError
from motionscale.scaling.parametric import MAX_CONDITION, fit_parametric
from motionscale.scaling.synthetic import ChinchillaLaw, random_runs
from motionscale.scaling.table import write_runs_csv

LAW = ChinchillaLaw()


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(code, err, *fragments):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("motionscale: error: "), err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def scene(womd_scenario_path):
    return next(iter(read_scenes(womd_scenario_path)))


def with_state(scene, state):
    return dataclasses.replace(scene, tracks=dataclasses.replace(scene.tracks, state=state))


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "a_file"
    path.write_text("not a folder")
    return path


# --- item 4: --womd-modes above what the WOMD metrics score ------------------------------------

def test_womd_modes_above_six_is_refused_before_reading_data(capsys, tmp_path):
    # Before: K = 8 was reported while the metrics config kept scoring 6 predictions.
    code, _, err = run(capsys, "evaluate", "--baseline", "constant-velocity", "--data", tmp_path / "missing",
                       "--womd-modes", "8", "--no-progress")
    one_line_error(code, err, "--womd-modes 8", "at most 6")


# --- item 6: parametric fits on designs that cannot identify the exponents ----------------------

def _runs(n, d):
    return np.asarray(n, float), np.asarray(d, float), LAW.loss(np.asarray(n, float), np.asarray(d, float))


@pytest.mark.parametrize("n, d, reason", [
    (np.full(8, 1e7), np.geomspace(1e8, 1e11, 8), "1 distinct params value(s): alpha is not identified"),
    (np.repeat([1e6, 1e8], 4), np.tile(np.geomspace(1e8, 1e11, 4), 2), "2 distinct params value(s)"),
    (np.tile(np.geomspace(1e8, 1e11, 4), 2), np.repeat([1e6, 1e8], 4), "beta is not identified"),
    (np.tile([1e6, 1e7, 1e8], 3), np.tile([1e9, 3e9, 1e11], 3), "3 distinct (params, examples) points in 9 runs"),
    (np.geomspace(1e6, 1e9, 8), 20 * np.geomspace(1e6, 1e9, 8), "the N and D terms cannot be told apart"),
])
def test_parametric_refuses_unidentifiable_designs(n, d, reason):
    # Before: converged True with tiny errors for exponents the runs do not determine.
    with pytest.raises(SchemaError, match="the parametric fit cannot be made") as info:
        fit_parametric(*_runs(n, d))
    assert reason in str(info.value)


def test_parametric_reports_design_and_condition(tmp_path, capsys):
    cols = random_runs(LAW, 30, rng=np.random.default_rng(1))
    path = tmp_path / "runs.csv"
    write_runs_csv(path, cols)
    code, out, _ = run(capsys, "fit", "parametric", path, "--json")
    payload = json.loads(out)
    assert code == 0 and payload["identified"] is True and payload["converged"] is True
    assert payload["design"] == {"runs": 30, "distinct_params": 30, "distinct_examples": 30, "distinct_points": 30,
                                 "collinear": False}
    assert 1 < payload["condition_number"] < MAX_CONDITION


def test_parametric_flags_a_nearly_collinear_design():
    rng = np.random.default_rng(0)
    n = np.geomspace(1e6, 1e9, 12)
    d = 20 * n * np.exp(1e-4 * rng.standard_normal(12))  # D ~ 20 N: barely independent
    fit = fit_parametric(n, d, LAW.loss(n, d) * np.exp(0.005 * rng.standard_normal(12)))
    assert not fit.identified and fit.to_dict()["identified"] is False and fit.condition_number > MAX_CONDITION


def test_parametric_cli_duplicated_rows_is_one_line(tmp_path, capsys):
    cols = random_runs(LAW, 3, rng=np.random.default_rng(0))
    path = tmp_path / "dup.csv"
    tiled = {k: np.tile(v, 3) for k, v in cols.items()}
    tiled["loss"] = tiled["loss"] * np.repeat([1.0, 1.01, 0.99], 3)  # replicates: same points, other losses
    write_runs_csv(path, tiled)
    code, _, err = run(capsys, "fit", "parametric", path)
    one_line_error(code, err, str(path), "3 distinct (params, examples) points in 9 runs")


def test_fit_bootstrap_negative_and_show_radius_zero_are_usage_errors(capsys, tmp_path, womd_scenario_path):
    for argv in (["fit", "parametric", "x.csv", "--bootstrap", "-1"],
                 ["data", "show", str(womd_scenario_path), "--out", str(tmp_path / "x.png"), "--radius", "0"]):
        with pytest.raises(SystemExit) as info:
            main(argv)
        assert info.value.code == 2
        assert "must be" in capsys.readouterr().err


def test_fit_non_utf8_csv_is_one_line(tmp_path, capsys):
    path = tmp_path / "latin1.csv"
    path.write_bytes(b"params,examples,loss\n1e6,1e9,2.5\n1e7,1e9,2.4 \xe9t\xe9\n")
    code, _, err = run(capsys, "fit", "parametric", path)
    one_line_error(code, err, str(path), "line 3: not UTF-8", "0xe9")


# --- item 7: killed synth folders; values no float32 shard can hold -----------------------------

def _synth_folder(folder, scene, *, shards_present, num_shards=2, complete):
    from motionscale.data.sources import SYNTH_MANIFEST_FORMAT as MANIFEST_FORMAT
    from motionscale.data.sources import SYNTH_MANIFEST_NAME as MANIFEST_NAME
    from motionscale.data.sources import synth_shard_path as shard_path

    folder.mkdir()
    for k in shards_present:
        write_scenes(shard_path(folder, k, num_shards), [dataclasses.replace(scene, scenario_id=f"s{k}")])
    manifest = {"settings": {"format": MANIFEST_FORMAT, "num_shards": num_shards}, "complete": complete,
                "shards": {f"{k:05d}": {"scenarios": 1} for k in shards_present}}
    (folder / MANIFEST_NAME).write_text(json.dumps(manifest))
    return folder


def test_incomplete_synth_folder_is_refused(capsys, tmp_path, scene):
    # Before: inspect and prepare read the shards present without a word.
    folder = _synth_folder(tmp_path / "killed", scene, shards_present=[0], complete=False)
    code, _, err = run(capsys, "data", "inspect", folder)
    one_line_error(code, err, str(folder), "incomplete `data synth` output (1 of 2 shards missing")
    code, _, err = run(capsys, "data", "prepare", folder, "--preset", "womd", "--out", tmp_path / "shards",
                       "--no-progress")
    one_line_error(code, err, "incomplete `data synth` output")
    code, out, _ = run(capsys, "data", "inspect", folder / "synth.tfrecord-*", "--json")
    assert code == 0 and json.loads(out)["scenarios"] == 1  # shards named explicitly are read as given
    nothing_written = _synth_folder(tmp_path / "killed-early", scene, shards_present=[], complete=False)
    code, _, err = run(capsys, "data", "inspect", nothing_written)
    one_line_error(code, err, "incomplete `data synth` output (2 of 2 shards missing")


def test_complete_synth_folder_is_read_by_every_reader(capsys, tmp_path, scene):
    # Before: evaluate --data took synth's manifest.json for a shards manifest.
    folder = _synth_folder(tmp_path / "synth", scene, shards_present=[0, 1], complete=True)
    # what a SIGKILL during a write leaves beside the shards: an atomic-write temporary
    (folder / ".synth.tfrecord-00001-of-00002.k9x2.tmp").write_bytes(b"\x00" * 7)
    code, out, _ = run(capsys, "data", "inspect", folder, "--json")
    assert code == 0 and json.loads(out)["scenarios"] == 2
    code, out, _ = run(capsys, "tokens", "check", folder, "--json")
    assert code == 0 and json.loads(out)["scenes"] == 2
    code, out, err = run(capsys, "evaluate", "--baseline", "constant-velocity", "--data", folder, "--json",
                         "--no-progress")
    assert code == 0, err
    report = json.loads(out)
    assert report["data"]["kind"] == "scenarios" and report["metrics"]["examples"] == 2


def test_huge_finite_coordinates_are_treated_as_non_finite(capsys, tmp_path, scene):
    # Before: 1e300 became inf in the float32 shards and "Infinity" in the manifest.
    state = scene.tracks.state.copy()
    state[scene.tracks_to_predict[0], :, 0] = 1e300
    path = tmp_path / "huge.tfrecord"
    write_scenes(path, [with_state(scene, state)])
    back = next(iter(read_scenes(path)))
    assert np.isnan(back.tracks.state[scene.tracks_to_predict[0], :, 0]).all()
    out = tmp_path / "shards"
    code, _, err = run(capsys, "data", "prepare", path, "--preset", "womd", "--out", out, "--no-progress")
    assert code == 0, err
    text = (out / "manifest.json").read_text()
    assert "Infinity" not in text and "NaN" not in text
    manifest = json.loads(text)
    assert manifest["counts"]["examples"] == 0 and manifest["skipped"] == {"non_finite_state": 1}


# --- tracebacks that are now one line (exit 2) or an honest result ------------------------------

def test_unwritable_outputs_are_refused_before_the_work(capsys, tmp_path, a_file, womd_scenario_path):
    # Before: FileExistsError / NotADirectoryError tracebacks, for evaluate after the evaluation ran.
    missing = tmp_path / "no-such-data.tfrecord"  # the output check must come before reading it
    cases = [
        (["evaluate", "--baseline", "ctrv", "--data", missing, "--out", a_file / "r.json"], "--out", "is a file"),
        (["evaluate", "--baseline", "ctrv", "--data", missing, "--out", tmp_path], "--out", "is a folder"),
        (["evaluate", "--baseline", "ctrv", "--data", missing, "--plots", a_file], "--plots", "is a file"),
        (["data", "prepare", missing, "--preset", "womd", "--out", a_file], "--out", "is a file, not a folder"),
        (["data", "show", missing, "--out", a_file / "x.png"], "--out", "is a file, not a folder"),
        (["fit", "isoflop", missing, "--plots", a_file], "--plots", "is a file, not a folder"),
    ]
    for argv, option, reason in cases:
        code, _, err = run(capsys, *argv)
        one_line_error(code, err, option, reason)


def test_synth_out_that_is_a_file_is_one_line(capsys, a_file):
    code, _, err = run(capsys, "data", "synth", "--out", a_file, "--scenarios", "1", "--quiet")
    one_line_error(code, err, str(a_file), "a file is where a folder is needed")


def test_output_folder_without_write_permission_is_refused(monkeypatch, tmp_path):
    from motionscale.errors import OutputError, check_output_dir, check_output_file

    # as root every folder is writable, so the permission answer is what is replaced here
    monkeypatch.setattr(os, "access", lambda path, mode: os.fspath(path) != os.fspath(tmp_path))
    with pytest.raises(OutputError, match="no permission"):
        check_output_dir(tmp_path, "--out")
    with pytest.raises(OutputError, match=f"--plots {tmp_path}/new/deeper: cannot write in {tmp_path}"):
        check_output_dir(tmp_path / "new" / "deeper", "--plots")
    with pytest.raises(OutputError, match="cannot write in"):
        check_output_file(tmp_path / "r.json", "--out")


def test_full_disk_during_prepare_is_one_line(tmp_path, womd_scenario_path):
    import resource

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    proc = subprocess.run([sys.executable, "-m", "motionscale.cli", "data", "prepare", str(womd_scenario_path),
                           "--preset", "womd", "--out", str(tmp_path / "shards"), "--no-progress"],
                          capture_output=True, text=True, preexec_fn=small_files, timeout=120)
    one_line_error(proc.returncode, proc.stderr, str(tmp_path / "shards"))  # names the file being written
    assert not list((tmp_path / "shards").rglob("*.tmp"))


def test_show_scene_with_nan_av_and_without_steps(capsys, tmp_path, scene):
    state = scene.tracks.state.copy()
    state[scene.sdc_index, scene.current_index, 0] = np.nan
    nan_av = tmp_path / "nan_av.tfrecord"
    write_scenes(nan_av, [with_state(scene, state)])
    code, out, err = run(capsys, "data", "show", nan_av, "--out", tmp_path / "nan.png")
    assert code == 0, err  # before: ValueError "Axis limits cannot be NaN or Inf"
    assert (tmp_path / "nan.png").read_bytes()[:4] == b"\x89PNG"

    empty_tracks = type(scene.tracks)(np.zeros((scene.num_tracks, 0, 9)), np.zeros((scene.num_tracks, 0), bool),
                                      scene.tracks.ids, scene.tracks.object_type)
    no_steps = dataclasses.replace(scene, tracks=empty_tracks, timestamps=np.zeros(0), current_index=0,
                                   traffic_lights=type(scene.traffic_lights).empty())
    zero = tmp_path / "zero.tfrecord"
    write_scenes(zero, [no_steps])
    code, _, err = run(capsys, "data", "show", zero, "--out", tmp_path / "zero.png")
    one_line_error(code, err, scene.scenario_id, "no time steps")  # before: IndexError

    code, out, err = run(capsys, "tokens", "check", zero, nan_av, "--json")
    assert code == 0, err  # before: IndexError on the zero-step scene
    report = json.loads(out)
    assert report["skipped_scenes"] == 1 and report["scenes"] == 1
    assert report["non_finite_agents"] == 1  # the AV: before, it was dropped without a count


def test_empty_tfrecord_says_so(capsys, tmp_path):
    path = tmp_path / "empty.tfrecord"
    path.write_bytes(b"")
    code, out, err = run(capsys, "data", "inspect", path)
    assert code == 0 and out.startswith("scenarios            0")
    assert "no scenario in" in err and "no records" in err
    code, _, err = run(capsys, "data", "show", path, "--out", tmp_path / "x.png")
    one_line_error(code, err, str(path), "the files hold no scenario")  # before: "scenario None not found"


def test_sigterm_runs_the_cleanup(tmp_path):
    from motionscale.cli import _sigterm_unwinds

    before = signal.getsignal(signal.SIGTERM)
    cleaned = []
    with pytest.raises(SystemExit) as info:
        with _sigterm_unwinds():
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)  # the handler interrupts this
            finally:
                cleaned.append(True)
    assert info.value.code == 128 + signal.SIGTERM and cleaned == [True]
    assert signal.getsignal(signal.SIGTERM) is before


def test_scratch_folders_of_killed_synth_runs_are_removed(tmp_path):
    import socket

    from motionscale.synth.build import OWNER_FILE, remove_abandoned_scratch

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    owners = {"killed": dead.pid, "mine": os.getpid(), "parent": os.getppid()}
    for name, pid in owners.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / OWNER_FILE).write_text(f"{socket.gethostname()} {pid}\n")
    (tmp_path / "other-host").mkdir()
    (tmp_path / "other-host" / OWNER_FILE).write_text(f"elsewhere {dead.pid}\n")
    (tmp_path / "unmarked").mkdir()
    assert remove_abandoned_scratch(tmp_path) == [tmp_path / "killed"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine", "other-host", "parent", "unmarked"]


def test_a_terminated_prepare_worker_exits_quietly_with_143():
    """Leaving prepare's process pool terminates its forked workers; they inherit the command
    line's SIGTERM handler, whose exception multiprocessing would print as a traceback per worker.
    The pool's initializer makes SIGTERM a quiet exit with status 143 instead."""
    import multiprocessing
    import os
    import signal
    import time

    from motionscale.shards.prepare import exit_on_sigterm

    def worker(ready):
        signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(RuntimeError("inherited handler")))
        exit_on_sigterm()
        ready.set()
        time.sleep(30)

    context = multiprocessing.get_context("fork")
    ready = context.Event()
    process = context.Process(target=worker, args=(ready,))
    process.start()
    assert ready.wait(10)
    os.kill(process.pid, signal.SIGTERM)
    process.join(10)
    assert process.exitcode == 143
