"""Training end to end on a small SUMO dataset: loss goes down, exact resume after SIGKILL, DDP
equivalence, divergence handling, run-directory rules."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from motionscale.cli import main
from motionscale.errors import MotionscaleError
from motionscale.train import trainer as trainer_module
from motionscale.train.config import TrainConfig
from motionscale.train.trainer import TrainingDiverged, load_trained_model, train

CLI = [sys.executable, "-m", "motionscale.cli"]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("train_data")
    assert main(["data", "synth", "--out", str(root / "sumo"), "--scenarios", "24", "--seed", "5",
                 "--segment-seconds", "9.1"]) == 0
    assert main(["data", "prepare", str(root / "sumo"), "--preset", "womd", "--out", str(root / "shards"),
                 "--val-fraction", "0.25"]) == 0
    return root / "shards"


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
    real = trainer_module.batch_loss_sums
    calls = {"n": 0}

    def poisoned(logits, batch):
        calls["n"] += 1
        sums = real(logits, batch)
        if calls["n"] == 5:
            sums["all"] = sums["all"] * float("nan")
        return sums

    monkeypatch.setattr(trainer_module, "batch_loss_sums", poisoned)
    with pytest.raises(TrainingDiverged, match="step 4"):
        train(tiny(shards, tmp_path / "run", checkpoint_every=2, eval_every=100), progress=False)
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["step"] == 4
    assert all(torch.isfinite(p).all() for p in state["model"].values())
