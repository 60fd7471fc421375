"""One run of a study, as a process of its own: ``python -m motionscale.study.worker RUN_DIR``.

``RUN_DIR/job.json`` holds the resolved TrainConfig and, for runs with open-loop metrics, the
``motionscale evaluate`` settings. The worker trains (resuming from the checkpoint when an
earlier attempt was killed), then evaluates, each step skipped when its output exists; so the
same command finishes any partial run. A failure is written to ``RUN_DIR/error.json`` and the
exit status is 1; the study records it and goes on.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
import traceback
from pathlib import Path

JOB = "job.json"
ERROR = "error.json"
EVALUATION = "evaluation.json"
PLOTS = "plots"


def evaluation_argv(run_dir: Path, job: dict) -> list[str]:
    """``motionscale evaluate`` arguments of a run's open-loop evaluation."""
    e, train = job["evaluate"], job["train"]
    argv = ["evaluate", "--checkpoint", str(run_dir), "--data", train["data"], "--rollouts", str(e["rollouts"]),
            "--modes", str(e["modes"]), "--womd-modes", str(min(6, e["modes"])),
            "--max-examples", str(e["max_examples"]), "--seed", str(train["seed"]),
            "--threads", str(train["threads"]), "--out", str(run_dir / EVALUATION), "--no-progress"]
    if e["plot_examples"]:
        argv += ["--plots", str(run_dir / PLOTS), "--plot-examples", str(e["plot_examples"])]
    return argv


def run_job(run_dir: str | os.PathLike) -> dict:
    """Train and evaluate the run in ``run_dir`` to completion; returns its summary."""
    from motionscale.cli import main
    from motionscale.errors import MotionscaleError
    from motionscale.train.config import from_dict
    from motionscale.train.checkpoint import RunDirectory
    from motionscale.train.runtime import is_main_process
    from motionscale.train.trainer import train

    run_dir = Path(run_dir)
    job = json.loads((run_dir / JOB).read_text())
    config = from_dict(job["train"], source=str(run_dir / JOB))
    run = RunDirectory(run_dir)
    (run_dir / ERROR).unlink(missing_ok=True)
    if not run.summary.exists():
        resume = run.checkpoint.exists()
        if not resume:
            # Killed before its first checkpoint: what it logged is not part of any resumable state.
            run.metrics.unlink(missing_ok=True)
            shutil.rmtree(run.tensorboard, ignore_errors=True)
            run.config.unlink(missing_ok=True)
        train(config, resume=resume, progress=False)
    summary = json.loads(run.summary.read_text())
    if job.get("evaluate") and is_main_process() and not (run_dir / EVALUATION).exists():
        started = time.perf_counter()
        status = main(evaluation_argv(run_dir, job))
        if status:
            raise MotionscaleError(f"{run_dir}: motionscale evaluate failed (status {status})")
        with open(run_dir / "evaluation_wall_s.txt", "w") as handle:
            handle.write(f"{time.perf_counter() - started}\n")
    return summary


def record_error(run_dir: Path, exc: BaseException) -> None:
    """Write ``error.json`` (one-line message and the traceback's tail)."""
    from motionscale.io import atomic_write

    message = f"{type(exc).__name__}: {exc}".splitlines()[0]
    with atomic_write(run_dir / ERROR, "w") as handle:
        json.dump({"error": message, "traceback": traceback.format_exc()[-4000:], "time": time.time()}, handle)


def main(argv: list[str] | None = None) -> int:
    """Run one study run; exit status 0 when finished, 1 when it failed (``error.json`` says why)."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m motionscale.study.worker RUN_DIR", file=sys.stderr)
        return 2
    run_dir = Path(argv[0])
    try:
        run_job(run_dir)
    except Exception as exc:  # every failure of a run is recorded; the study decides what follows
        if run_dir.is_dir():
            record_error(run_dir, exc)
        print(f"motionscale study worker: {run_dir}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
