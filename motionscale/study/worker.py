"""One run of a study: ``python -m motionscale.study.worker RUN_DIR``, or many runs in one process:
``python -m motionscale.study.worker --serve``.

``RUN_DIR/job.json`` holds the resolved TrainConfig and, for runs with open-loop metrics, the
evaluation's settings. The worker trains (:func:`~motionscale.train.trainer.train`, resuming from
the checkpoint when an earlier attempt was killed), then evaluates
(:func:`~motionscale.evaluate.run.evaluate`), each step skipped when its output exists; so the
same command finishes any partial run. A failure is written to ``RUN_DIR/error.json`` and the
exit status is 1; the study records it and goes on.

With ``--serve`` the worker reads one RUN_DIR a line from its standard input and finishes each in
turn, its output appended to the run's ``log.txt``, answering each with a line ``STATUS RUN_DIR``
(0 done, 1 failed) on its standard output; the local executor keeps one such process per slot, so
interpreter, torch and optimiser start-up are paid once per slot instead of once per run. Every run
seeds torch, numpy and Python's RNGs itself, so a run trained in a served worker is the run a
fresh process trains.
"""

from __future__ import annotations

import gc
import json
import os
import shutil
import sys
import time
import traceback
from typing import TYPE_CHECKING

from motionscale.train.run_paths import RunPaths

if TYPE_CHECKING:
    from motionscale.evaluate.settings import EvaluationSettings


def evaluation_settings(paths: RunPaths, job: dict) -> EvaluationSettings:
    """The :class:`~motionscale.evaluate.settings.EvaluationSettings` of a run's open-loop
    evaluation, from ``job.json``'s evaluate and train sections (mode probabilities the plain
    shares unless the spec set ``evaluation.score_temperature``)."""
    from motionscale.evaluate.settings import EvaluationSettings
    from motionscale.study.spec import EvaluationSpec

    e, train = job["evaluate"], job["train"]
    return EvaluationSettings(checkpoint=str(paths.root), data=(train["data"],), rollouts=(e["rollouts"],),
                              modes=e["modes"], womd_modes=min(6, e["modes"]), max_examples=e["max_examples"],
                              score_temperature=e.get("score_temperature", EvaluationSpec.score_temperature),
                              seed=train["seed"], threads=train["threads"], out=str(paths.evaluation),
                              plots=str(paths.plots) if e["plot_examples"] else None,
                              plot_examples=e["plot_examples"])


def run_job(paths: RunPaths) -> dict:
    """Train and evaluate the run of the folder ``paths`` to completion; returns its summary."""
    from motionscale.evaluate.report import format_report
    from motionscale.evaluate.run import evaluate
    from motionscale.train.config import from_dict
    from motionscale.train.runtime import is_main_process
    from motionscale.train.trainer import train

    job = json.loads(paths.job.read_text())
    config = from_dict(job["train"], source=str(paths.job))
    paths.error.unlink(missing_ok=True)
    if not paths.summary.exists():
        resume = paths.checkpoint.exists()
        if not resume:
            # Killed before its first checkpoint: what it logged is not part of any resumable state.
            paths.metrics.unlink(missing_ok=True)
            shutil.rmtree(paths.tensorboard, ignore_errors=True)
            paths.config.unlink(missing_ok=True)
        train(config, resume=resume, progress=False)
    summary = json.loads(paths.summary.read_text())
    if job.get("evaluate") and is_main_process() and not paths.evaluation.exists():
        started = time.perf_counter()
        print(format_report(evaluate(evaluation_settings(paths, job))))  # the run's log keeps the table
        with open(paths.evaluation_wall, "w") as handle:
            handle.write(f"{time.perf_counter() - started}\n")
    return summary


def record_error(paths: RunPaths, exc: BaseException) -> None:
    """Write the run's ``error.json`` (one-line message and the traceback's tail)."""
    from motionscale.io import atomic_write

    message = f"{type(exc).__name__}: {exc}".splitlines()[0]
    with atomic_write(paths.error, "w") as handle:
        json.dump({"error": message, "traceback": traceback.format_exc()[-4000:], "time": time.time()}, handle)


def run_logged(run_dir: str) -> int:
    """:func:`main` on ``run_dir`` with this process's standard output and error appended to the
    run's ``log.txt`` for its duration; returns its exit status."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    try:
        with open(RunPaths(run_dir).log, "ab") as log:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            try:
                return main([run_dir])
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])


def serve() -> int:
    """Finish the runs named on standard input, one RUN_DIR a line, until it closes; answer each
    with ``STATUS RUN_DIR`` on standard output (see the module docstring)."""
    replies = os.fdopen(os.dup(1), "w", buffering=1)
    try:
        for line in sys.stdin:
            run_dir = line.rstrip("\n")
            if not run_dir:
                continue
            status = run_logged(run_dir)
            gc.collect()  # the last run's model, optimiser and loaders, before the next one allocates
            replies.write(f"{status} {run_dir}\n")
    except KeyboardInterrupt:  # the study was interrupted; the run saved its checkpoint and said so in its log
        return 130
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run one study run (exit status 0 when finished, 1 when it failed: ``error.json`` says
    why), or serve runs with ``--serve``."""
    argv = sys.argv[1:] if argv is None else argv
    if argv == ["--serve"]:
        return serve()
    if len(argv) != 1:
        print("usage: python -m motionscale.study.worker RUN_DIR | --serve", file=sys.stderr)
        return 2
    paths = RunPaths(argv[0])
    try:
        run_job(paths)
    except Exception as exc:  # every failure of a run is recorded; the study decides what follows
        if paths.root.is_dir():
            record_error(paths, exc)
        print(f"motionscale study worker: {paths.root}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
