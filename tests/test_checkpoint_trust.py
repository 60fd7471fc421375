"""What a run folder may not do to the code that reads it (issue 29): a checkpoint runs nothing
when loaded, on every path that loads a run; a resume refuses other data; a run started with a
relative --data resumes from anywhere; a killed run's loader workers do not keep its lock; a
diverged run names the checkpoint that is there."""

import builtins
import copy
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from factories import sumo_shards
from motionscale.cli import main
from motionscale.train import step as step_module
from motionscale.train.config import TrainConfig
from motionscale.train.trainer import TrainingDiverged, train

CLI = [sys.executable, "-m", "motionscale.cli"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two SUMO sets of 8 scenes (seeds 5 and 10: 5 training and 3 validation examples each, so
    their shards have the same size), the first also prepared for the planner."""
    root = tmp_path_factory.mktemp("trust_data")
    counts = []
    for seed in (5, 10):
        shards = sumo_shards(root, scenarios=8, seed=seed, name=str(seed))
        counts.append(json.loads((shards / "manifest.json").read_text())["counts"])
    assert [(c["train"], c["validation"]) for c in counts] == [(5, 3), (5, 3)], counts
    assert main(["data", "prepare", str(root / "sumo5"), "--preset", "womd", "--planner", "--out",
                 str(root / "planner"), "--val-fraction", "0.25"]) == 0
    return root


def tiny(shards, out, **changes) -> TrainConfig:
    base = dict(data=str(shards), out=str(out), layers=1, width=16, batch=4, budget_flops=1e15, max_steps=6,
                peak_lr=3e-3, min_lr=3e-4, warmup_steps=2, log_every=1, eval_every=3, checkpoint_every=3, threads=1)
    return TrainConfig(**{**base, **changes})


@pytest.fixture(scope="module")
def finished(data, tmp_path_factory):
    """A finished 6-step run on shards5."""
    run = tmp_path_factory.mktemp("trust_runs") / "run"
    train(tiny(data / "shards5", run), progress=False)
    return run


def cli(capsys, *argv) -> tuple[int, str]:
    capsys.readouterr()
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


class WritesMarker:
    """Unpickled, it opens (creates) the marker file: what a hostile checkpoint could run."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return builtins.open, (str(self.marker), "w")


# -- 1. checkpoints load without executing anything ------------------------------------------------

@pytest.mark.parametrize("form", ["torch.save", "raw pickle"])
def test_a_crafted_checkpoint_is_refused_on_every_path_and_runs_nothing(data, finished, tmp_path, capsys, form):
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    marker = tmp_path / "marker"
    crafted = {"model": WritesMarker(marker), "settings": {}, "step": 6}
    if form == "torch.save":
        torch.save(crafted, run / "checkpoint.pt")
    else:
        (run / "checkpoint.pt").write_bytes(pickle.dumps(crafted))
    for argv in (["train", "--resume", run, "--quiet"],
                 ["train", "--init", run, "--data", data / "planner", "--out", tmp_path / "tuned", "--quiet"],
                 ["evaluate", "--checkpoint", run, "--data", data / "shards5", "--rollouts", 2, "--max-examples", 1],
                 ["sim", "run", "--planner", run, "--data", data / "sumo5", "--out", tmp_path / "sim", "--limit", 1,
                  "--no-progress"],
                 ["sim", "run", "--planner", "log", "--agents", f"model:{run}", "--data", data / "sumo5", "--out",
                  tmp_path / "sim_agents", "--limit", 1, "--no-progress"]):
        code, err = cli(capsys, *argv)
        assert not marker.exists(), argv[:2]
        assert code == 2, (argv[:2], err[-800:])
        assert len(err.strip().splitlines()) == 1 and f"{run / 'checkpoint.pt'}: refused" in err, (argv[:2], err)


def test_a_new_checkpoint_holds_tensors_and_plain_data_only(finished):
    state = torch.load(finished / "checkpoint.pt", weights_only=True)  # no allow-list at all
    assert state["step"] == 6 and isinstance(state["rng"]["numpy"]["key"], torch.Tensor)


def _old_format(state: dict) -> dict:
    """``state`` as the code before plain RNG states saved it: numpy's state a tuple with its key
    array, and no data record."""
    numpy_state = state["rng"]["numpy"]
    old = {k: v for k, v in state.items() if k != "data"}
    old["rng"] = {**state["rng"], "numpy": (numpy_state["bit_generator"], numpy_state["key"].numpy().astype(np.uint32),
                                           numpy_state["pos"], numpy_state["has_gauss"], numpy_state["cached_gaussian"])}
    return old


def test_a_checkpoint_written_before_this_version_resumes_exactly(data, tmp_path, capsys, monkeypatch):
    from motionscale.train.checkpoint import RunDirectory

    reference = tmp_path / "reference"
    at_step_3 = {}
    save = RunDirectory.save_checkpoint

    def keeping_step_3(self, state):
        if state["step"] == 3:  # a copy: the state's tensors are the live model's and optimiser's
            at_step_3.update(copy.deepcopy(state))
        save(self, state)

    monkeypatch.setattr(RunDirectory, "save_checkpoint", keeping_step_3)
    train(tiny(data / "shards5", reference), progress=False)
    monkeypatch.undo()

    old = tmp_path / "old"
    old.mkdir()
    for name in ("config.json", "metrics.jsonl"):
        shutil.copy(reference / name, old / name)
    torch.save(_old_format(at_step_3), old / "checkpoint.pt")  # a full pickle, numpy array included
    code, err = cli(capsys, "train", "--resume", old, "--quiet")
    assert code == 0, err
    assert "does not record which data" in err and "unchecked" in err
    assert (old / "metrics.jsonl").read_text().count("\n") == (reference / "metrics.jsonl").read_text().count("\n")

    def without_throughput(run):  # as JSON text: NaN (a group without tokens) compares equal
        return [json.dumps({k: v for k, v in json.loads(line).items() if k != "examples_per_s"})
                for line in (run / "metrics.jsonl").read_text().splitlines()]

    assert without_throughput(old) == without_throughput(reference)


# -- 2. resume refuses other data ------------------------------------------------------------------

def test_resume_refuses_other_shards_of_the_same_size(data, tmp_path, capsys):
    shards, run = tmp_path / "shards", tmp_path / "run"
    shutil.copytree(data / "shards5", shards)
    train(tiny(shards, run), progress=False)
    record = json.loads((run / "config.json").read_text())["data"]
    assert record["path"] == str(shards) and record["sources"] and record["index"]
    (run / "summary.json").unlink()  # a run to be finished, not one found finished
    shutil.rmtree(shards)
    shutil.copytree(data / "shards10", shards)  # the same counts, shard files of the same size
    code, err = cli(capsys, "train", "--resume", run, "--quiet")
    assert code == 2, err
    assert f"{shards}: not the shards the run {run} trained on" in err, err
    assert "index" in err and "sources" in err and len(err.strip().splitlines()) == 1, err
    assert not (run / "summary.json").exists()
    shutil.rmtree(shards)
    shutil.copytree(data / "shards5", shards)  # the original data back: the run resumes
    assert cli(capsys, "train", "--resume", run, "--quiet")[0] == 0


# -- 3. paths resolved when a run starts -----------------------------------------------------------

def test_a_run_started_with_a_relative_data_path_resumes_from_another_directory(data, tmp_path, capsys,
                                                                                 monkeypatch):
    monkeypatch.chdir(data)
    run = tmp_path / "run"
    assert main(["train", "--data", "shards5", "--out", str(run), "--layers", "1", "--width", "16", "--batch", "4",
                 "--budget-flops", "1e15", "--max-steps", "3", "--warmup-steps", "2", "--threads", "1",
                 "--quiet"]) == 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["train"]["data"] == str(data / "shards5") and saved["data"]["given"] == "shards5"
    (run / "summary.json").unlink()
    monkeypatch.chdir(tmp_path)
    code, err = cli(capsys, "train", "--resume", run, "--quiet")
    assert code == 0, err
    assert (run / "summary.json").exists()


# -- 4. a lock a dead holder cannot keep -----------------------------------------------------------

def test_a_run_killed_with_loader_workers_leaves_its_lock_at_once(data, tmp_path, capsys):
    run = tmp_path / "run"
    proc = subprocess.Popen(CLI + ["train", "--data", str(data / "shards5"), "--out", str(run), "--layers", "1",
                                   "--width", "16", "--batch", "4", "--budget-flops", "1e15", "--max-steps", "100",
                                   "--warmup-steps", "2", "--log-every", "1", "--eval-every", "1000",
                                   "--checkpoint-every", "5", "--num-workers", "2", "--threads", "1", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        metrics = run / "metrics.jsonl"
        if (run / "checkpoint.pt").exists() and metrics.exists() and metrics.read_text().count("\n") >= 8:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (run / "summary.json").exists(), "the run finished before it could be killed"
    code, err = cli(capsys, "train", "--resume", run, "--quiet")  # at once: the workers may still be alive
    assert code == 0, err
    assert json.loads((run / "summary.json").read_text())["steps"] == 100


def test_forked_children_do_not_hold_the_lock(tmp_path):
    from motionscale.errors import LockedError
    from motionscale.io import exclusive_lock

    with exclusive_lock(tmp_path, "run directory"):
        release_read, release = os.pipe()
        ready, ready_write = os.pipe()
        child = os.fork()
        if child == 0:  # a worker: runs, and holds whatever it inherited, until told to stop
            os.close(release)
            os.close(ready)
            os.write(ready_write, b"r")
            os.read(release_read, 1)
            os._exit(0)
        os.close(release_read)
        os.close(ready_write)
        assert os.read(ready, 1) == b"r"
    try:
        with exclusive_lock(tmp_path, "run directory"):
            pass
    except LockedError:
        pytest.fail("a forked child kept the lock after its parent let it go")
    finally:
        os.close(release)
        os.close(ready)
        os.waitpid(child, 0)


# -- 5. the NaN-loss error names a file that exists ------------------------------------------------

@pytest.mark.parametrize("poisoned_call, checkpointed", [(1, None), (5, 4)])
def test_a_diverged_run_names_the_checkpoint_that_is_there(data, tmp_path, monkeypatch, poisoned_call, checkpointed):
    real = step_module.batch_loss_sums
    calls = {"n": 0}

    def poisoned(logits, batch):
        calls["n"] += 1
        sums = real(logits, batch)
        if calls["n"] == poisoned_call:
            sums["all"] = sums["all"] * float("nan")
        return sums

    monkeypatch.setattr(step_module, "batch_loss_sums", poisoned)
    run = tmp_path / "run"
    with pytest.raises(TrainingDiverged) as caught:
        train(tiny(data / "shards5", run, checkpoint_every=2, eval_every=100), progress=False)
    message = str(caught.value)
    if checkpointed is None:
        assert not (run / "checkpoint.pt").exists()
        assert "checkpoint.pt" not in message and "No checkpoint was written" in message, message
    else:
        assert f"of step {checkpointed}, is kept in {run / 'checkpoint.pt'}" in message, message
        assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == checkpointed
