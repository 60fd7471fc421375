"""The served study worker (``worker --serve``) and the local pool built on it: a run trained in a
process that trained other runs before is the run a fresh process trains, failures stay the run's,
and a worker that dies fails only its own job."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from factories import sumo_shards
from motionscale.study.executors import Job, LocalExecutor, Outcome
from motionscale.train.run_paths import RunPaths


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return sumo_shards(tmp_path_factory.mktemp("worker_data"), scenarios=8, seed=3)


def _job(root: Path, shards: Path, width: int, seed: int, evaluate: bool = True) -> Path:
    """A run directory with the job.json a study writes (train, then a small open-loop evaluation)."""
    root.mkdir(parents=True)
    train = {"data": str(shards), "out": str(root), "layers": 1, "width": width, "batch": 4, "budget_flops": 2e9,
             "seed": seed, "peak_lr": 3e-3, "min_lr": 3e-4, "log_every": 5, "precision": "fp32", "threads": 1}
    e = {"rollouts": 4, "modes": 2, "max_examples": 4, "plot_examples": 0} if evaluate else None
    (root / "job.json").write_text(json.dumps({"id": root.name, "train": train, "evaluate": e}))
    return root


def _metrics(run: Path) -> list[dict]:
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in line.items() if k != "examples_per_s"} for line in lines]


def _evaluation(run: Path) -> dict:
    report = json.loads((run / "evaluation.json").read_text())
    report["metrics"].pop("timing", None)
    report["predictor"].pop("checkpoint", None)
    return report


def test_served_runs_equal_fresh_process_runs_and_a_failure_stays_its_own(shards, tmp_path):
    shapes = [(8, 0), (12, 1)]  # (width, seed) of each run
    served = [_job(tmp_path / "served" / f"r{i}", shards, width, seed) for i, (width, seed) in enumerate(shapes)]
    broken = _job(tmp_path / "served" / "broken", shards, 8, 0)
    (broken / "job.json").write_text(json.dumps({**json.loads((broken / "job.json").read_text()),
                                                 "train": {"data": str(shards), "widht": 8}}))
    order = [served[0], broken, served[1]]
    reply = subprocess.run([sys.executable, "-m", "motionscale.study.worker", "--serve"], check=True, text=True,
                           capture_output=True, input="".join(f"{run}\n" for run in order), timeout=600).stdout
    assert reply.splitlines() == [f"0 {order[0]}", f"1 {order[1]}", f"0 {order[2]}"]
    assert "widht" in json.loads(RunPaths(broken).error.read_text())["error"]
    logs = [RunPaths(run).log.read_text() for run in order]
    assert "minADE" in logs[0] and "minADE" in logs[2] and "widht" in logs[1]  # each run's output in its own log
    assert "widht" not in logs[0] + logs[2]
    for run, (width, seed) in zip(served, shapes):
        fresh = _job(tmp_path / "fresh" / run.name, shards, width, seed)
        subprocess.run([sys.executable, "-m", "motionscale.study.worker", str(fresh)], check=True, timeout=600,
                       capture_output=True)
        assert _metrics(run) == _metrics(fresh), run.name
        assert _evaluation(run) == _evaluation(fresh), run.name


class _Recorder:
    def __init__(self) -> None:
        self.ended: dict[str, Outcome] = {}

    def started(self, job: Job) -> None:
        pass

    def finished(self, job: Job, outcome: Outcome) -> None:
        self.ended[job.id] = outcome

    def tick(self) -> None:
        pass


def test_pool_replaces_a_worker_that_died_and_fails_only_its_job(shards, tmp_path):
    runs = [_job(tmp_path / f"r{i}", shards, 8, i, evaluate=False) for i in range(3)]
    executor = LocalExecutor(1, poll_s=0.05)
    jobs = [Job(run.name, run, 1, float(3 - i)) for i, run in enumerate(runs)]
    recorder = _Recorder()

    def kill_first_worker() -> None:  # as the kernel's OOM killer would, while it trains the first job
        pid_file = RunPaths(runs[0]).worker_pid
        for _ in range(600):
            if pid_file.exists() and pid_file.read_text().strip():
                os.kill(int(pid_file.read_text()), signal.SIGKILL)
                return
            threading.Event().wait(0.05)

    killer = threading.Thread(target=kill_first_worker)
    killer.start()
    outcomes = executor.execute(jobs, recorder)
    killer.join()
    assert not outcomes[runs[0].name].ok and "signal 9" in outcomes[runs[0].name].error
    assert outcomes[runs[1].name].ok and outcomes[runs[2].name].ok
    assert RunPaths(runs[1]).worker_pid.read_text() == RunPaths(runs[2]).worker_pid.read_text()  # one process
    assert RunPaths(runs[1]).worker_pid.read_text() != RunPaths(runs[0]).worker_pid.read_text()  # a new one
