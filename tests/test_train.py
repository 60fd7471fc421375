"""Training end to end on a small SUMO dataset: loss goes down, exact resume after SIGKILL, DDP
equivalence, divergence handling, run-directory rules."""

import json
import os
from dataclasses import dataclass
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from factories import sumo_shards
from motionscale.cli import main
from motionscale.errors import MotionscaleError
from motionscale.train import step as step_module
from motionscale.train.config import TrainConfig
from motionscale.train.checkpoint import load_trained_model
from motionscale.train.trainer import TrainingDiverged, train

CLI = [sys.executable, "-m", "motionscale.cli"]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return sumo_shards(tmp_path_factory.mktemp("train_data"), scenarios=24, seed=5)


def tiny(shards, out, **changes):
    base = dict(data=str(shards), out=str(out), layers=1, width=16, batch=4, budget_flops=1e15, max_steps=12,
                peak_lr=3e-3, min_lr=3e-4, warmup_steps=2, log_every=1, eval_every=6, checkpoint_every=3, threads=1)
    base.update(changes)
    return TrainConfig(**base)


def train_losses(run_dir: Path) -> list[tuple[int, float]]:
    lines = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["train_loss"]) for r in lines if "train_loss" in r]


def test_loss_goes_down_and_run_directory_is_complete(shards, tmp_path):
    summary = train(tiny(shards, tmp_path / "run", max_steps=40), progress=False)
    losses = [loss for _, loss in train_losses(tmp_path / "run")]
    assert len(losses) == 40
    assert sum(losses[-5:]) / 5 < sum(losses[:5]) / 5 - 0.3
    for name in ("config.json", "metrics.jsonl", "checkpoint.pt", "summary.json"):
        assert (tmp_path / "run" / name).exists(), name
    assert list((tmp_path / "run" / "tb").glob("events.out.tfevents.*"))
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert saved["steps"] == 40 and saved["examples_seen"] == 160
    assert saved["flops_spent"] == 160 * saved["train_flops_per_example"]
    for key in ("val_loss", "val_loss_av", "val_loss_vehicle", "train_loss", "params", "wall_time_s", "examples_per_s"):
        assert key in saved
    assert summary["val_loss"] == saved["val_loss"]
    unique = len(__import__("motionscale.shards", fromlist=["open_shards"]).open_shards(shards).split("train"))
    assert saved["unique_train_examples"] == unique and saved["epochs"] == pytest.approx(160 / unique)
    assert saved["warmup_steps"] == 2
    # Miles of the modeled targets seen, the AV's (demonstrated) apart from everyone else's (observed).
    assert saved["miles_demonstrated_seen"] > 0 and saved["miles_observed_seen"] > saved["miles_demonstrated_seen"]
    model, example_config = load_trained_model(tmp_path / "run")
    assert model.cfg.width == 16 and example_config.future_steps == 16

    # The runs table takes compute from the run's own Appendix A count, and carries the epochs.
    assert main(["fit", "collect", str(tmp_path / "run"), "--out", str(tmp_path / "runs.csv")]) == 0
    from motionscale.scaling.table import read_runs, training_compute

    table = read_runs(tmp_path / "runs.csv")
    compute, rule = training_compute(table)
    assert compute.tolist() == [saved["flops_spent"]] and rule == "compute column"
    assert table.numeric("epochs").tolist() == [pytest.approx(160 / unique)]
    assert table.numeric("unique_examples").tolist() == [unique]


def test_budget_sets_the_number_of_steps(shards, tmp_path):
    probe = train(tiny(shards, tmp_path / "probe", max_steps=1), progress=False)
    per_example = probe["train_flops_per_example"]
    summary = train(tiny(shards, tmp_path / "run", max_steps=0, budget_flops=per_example * 4 * 5.5), progress=False)
    assert summary["steps"] == 6  # ceil(5.5 batches)


def test_existing_run_is_not_overwritten(shards, tmp_path):
    train(tiny(shards, tmp_path / "run", max_steps=2), progress=False)
    with pytest.raises(MotionscaleError, match="--resume"):
        train(tiny(shards, tmp_path / "run", max_steps=2), progress=False)


def test_resume_after_sigkill_gives_the_same_loss_curve(shards, tmp_path):
    args = ["train", "--data", str(shards), "--layers", "1", "--width", "16", "--batch", "4", "--budget-flops", "1e15",
            "--max-steps", "30", "--peak-lr", "3e-3", "--min-lr", "3e-4", "--warmup-steps", "2", "--log-every", "1",
            "--eval-every", "10", "--checkpoint-every", "4", "--threads", "1", "--quiet"]
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    subprocess.run(CLI + args + ["--out", str(reference)], check=True, capture_output=True)
    proc = subprocess.Popen(CLI + args + ["--out", str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        metrics = killed / "metrics.jsonl"
        if metrics.exists() and len(train_losses(killed)) >= 14:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(train_losses(killed)) < 30, "the run finished before it could be killed"
    subprocess.run(CLI + ["train", "--resume", str(killed), "--quiet"], check=True, capture_output=True)
    assert train_losses(killed) == train_losses(reference)  # bitwise: same threads, same order
    ref_summary = json.loads((reference / "summary.json").read_text())
    resumed = json.loads((killed / "summary.json").read_text())
    assert resumed["val_loss"] == ref_summary["val_loss"]


def test_two_ddp_ranks_match_one(shards, tmp_path):
    common = ["--data", str(shards), "--layers", "1", "--width", "16", "--batch", "4", "--budget-flops", "1e15",
              "--max-steps", "8", "--peak-lr", "3e-3", "--warmup-steps", "2", "--log-every", "1", "--threads", "1",
              "--quiet"]
    subprocess.run(CLI + ["train", *common, "--out", str(tmp_path / "one")], check=True, capture_output=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                           "29517", "-m", "motionscale.cli", "train", *common, "--out", str(tmp_path / "two")],
                          capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    one, two = train_losses(tmp_path / "one"), train_losses(tmp_path / "two")
    assert [s for s, _ in one] == [s for s, _ in two]
    # The same global batch, summed over ranks: equal up to float reduction order.
    for (_, a), (_, b) in zip(one, two):
        assert b == pytest.approx(a, rel=1e-4)
    assert json.loads((tmp_path / "two" / "summary.json").read_text())["world_size"] == 2


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(shards, tmp_path, monkeypatch):
    real = step_module.batch_loss_sums
    calls = {"n": 0}

    def poisoned(logits, batch):
        calls["n"] += 1
        sums = real(logits, batch)
        if calls["n"] == 5:
            sums["all"] = sums["all"] * float("nan")
        return sums

    monkeypatch.setattr(step_module, "batch_loss_sums", poisoned)
    with pytest.raises(TrainingDiverged, match="step 4"):
        train(tiny(shards, tmp_path / "run", checkpoint_every=2, eval_every=100), progress=False)
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["step"] == 4
    assert all(torch.isfinite(p).all() for p in state["model"].values())


# -- what a run guarantees (issue 13): nothing lost, nothing silently wrong ------------------------

@dataclass
class Done:
    returncode: int
    stderr: str


@pytest.fixture()
def cli(capsys):
    """Run a motionscale command in this process (no interpreter start-up per call)."""
    def run(*argv):
        capsys.readouterr()
        code = main([str(a) for a in argv])
        return Done(code, capsys.readouterr().err)
    return run


def _tiny_args(shards, out, *extra):
    return ["train", "--data", shards, "--out", out, "--layers", 1, "--width", 16, "--batch", 4, "--budget-flops", 1e15,
            "--max-steps", 6, "--warmup-steps", 2, "--log-every", 1, "--eval-every", 3, "--checkpoint-every", 3,
            "--threads", 1, "--quiet", *extra]


def test_resuming_a_finished_run_changes_nothing(shards, tmp_path):
    run = tmp_path / "run"
    train(tiny(shards, run, max_steps=6), progress=False)
    before = {name: (run / name).read_bytes() for name in ("summary.json", "metrics.jsonl", "checkpoint.pt")}
    assert main(["train", "--resume", str(run), "--quiet"]) == 0
    assert {name: (run / name).read_bytes() for name in before} == before


def test_a_run_killed_before_its_summary_gets_the_same_summary(shards, tmp_path):
    run = tmp_path / "run"
    original = train(tiny(shards, run, max_steps=6), progress=False)
    (run / "summary.json").unlink()  # as if killed between the last checkpoint and the summary
    recomputed = train(load_run_config_for(run), resume=True, progress=False)
    def comparable(summary):  # NaN (a group without tokens) compares equal as JSON text
        return json.dumps({k: v for k, v in summary.items() if k not in ("wall_time_s", "examples_per_s")},
                          sort_keys=True)

    assert comparable(recomputed) == comparable(original)
    assert recomputed["wall_time_s"] <= original["wall_time_s"]  # the finished attempt's time, not grown


def load_run_config_for(run):
    from motionscale.train.checkpoint import load_run_config

    return load_run_config(run).replace(out=str(run))


def test_a_second_process_on_the_same_run_directory_is_refused(shards, tmp_path, cli):
    from motionscale.io import exclusive_lock

    run = tmp_path / "run"
    with exclusive_lock(run, "run directory"):  # flock is per open file: this holds it like another process
        done = cli(*_tiny_args(shards, run))
    assert done.returncode == 2, done.stderr
    assert "in use by pid" in done.stderr and str(os.getpid()) in done.stderr
    assert not (run / "config.json").exists()


def test_settings_edited_after_the_start_are_refused_by_name(shards, tmp_path, cli):
    run = tmp_path / "run"
    assert cli(*_tiny_args(shards, run)).returncode == 0
    saved = json.loads((run / "config.json").read_text())
    for section, key, value, field in (("examples", "tokens", None, "examples.tokens.num_bins"),
                                       ("train", "budget_flops", 2e15, "train.budget_flops"),
                                       ("model", "width", 32, "model.width")):
        edited = json.loads(json.dumps(saved))
        if key == "tokens":
            edited["examples"]["tokens"]["num_bins"] = 64
        else:
            edited[section][key] = value
        (run / "config.json").write_text(json.dumps(edited))
        for argv in (["train", "--resume", run, "--quiet"],
                     ["evaluate", "--checkpoint", run, "--data", shards, "--rollouts", 2, "--max-examples", 1]):
            done = cli(*argv)
            assert done.returncode == 2 and field in done.stderr, (argv[0], field, done.stderr[-500:])
    (run / "config.json").write_text(json.dumps(saved))
    assert cli("train", "--resume", run, "--quiet").returncode == 0


@pytest.mark.parametrize("content", [b"", b"\x80\x02garbage", None])
def test_a_damaged_checkpoint_is_one_line(shards, tmp_path, content, cli):
    run = tmp_path / "run"
    assert cli(*_tiny_args(shards, run, "--max-steps", 3)).returncode == 0
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 2] if content is None else content)
    for argv in (["train", "--resume", run, "--quiet"], ["evaluate", "--checkpoint", run, "--data", shards]):
        done = cli(*argv)
        assert done.returncode == 2 and "checkpoint.pt" in done.stderr and len(done.stderr.splitlines()) == 1, done.stderr


@pytest.mark.parametrize("budget, message", [(1e30, "more than 1e+08"), (1.0, "less than half of one step")])
def test_absurd_budgets_are_refused(shards, tmp_path, budget, message, cli):
    done = cli("train", "--data", shards, "--out", tmp_path / "run", "--layers", 1, "--width", 16,
                "--budget-flops", budget, "--quiet")
    assert done.returncode == 2 and message in done.stderr and "train.budget_flops" in done.stderr


def test_sigint_saves_a_checkpoint_and_the_run_resumes_to_the_same_metrics(shards, tmp_path):
    args = ["--data", str(shards), "--layers", "1", "--width", "16", "--batch", "4", "--budget-flops", "1e15",
            "--max-steps", "40", "--warmup-steps", "2", "--log-every", "1", "--eval-every", "10",
            "--checkpoint-every", "1000", "--threads", "1", "--quiet"]
    reference, stopped = tmp_path / "reference", tmp_path / "stopped"
    subprocess.run(CLI + ["train", *args, "--out", str(reference)], check=True, capture_output=True)
    proc = subprocess.Popen(CLI + ["train", *args, "--out", str(stopped)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(train_losses(stopped) if (stopped / "metrics.jsonl").exists() else []) < 12:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "checkpoint saved" in err, err
    state = torch.load(stopped / "checkpoint.pt", weights_only=False)
    assert 12 <= state["step"] < 40  # saved where it stopped, not at a step cadence (every 1000)
    subprocess.run(CLI + ["train", "--resume", str(stopped), "--quiet"], check=True, capture_output=True)

    def lines(run):  # every field but the wall-clock throughput
        return [{k: v for k, v in json.loads(line).items() if k != "examples_per_s"}
                for line in (run / "metrics.jsonl").read_text().splitlines()]

    assert lines(stopped) == lines(reference)
