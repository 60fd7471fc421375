"""``study run``: the loop that executes a study's plan in its folder (:mod:`motionscale.study.folder`).

A finished run (``summary.json``, plus ``evaluation.json`` when it has open-loop metrics) is
never redone; a run with a checkpoint resumes from it; a failed run is recorded in its
``error.json`` and skipped by later runs of the study unless ``retry_failed``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from motionscale.io import read_json, write_json
from motionscale.study.collect import collect_study
from motionscale.study.executors import Job, Outcome, make_executor
from motionscale.study.folder import StudyFolder, read_record
from motionscale.study.plan import (PlannedRun, calibrate, estimate_seconds, exceeds_max_epochs, job_settings,
                                    over_max_epochs, plan_band, widened_shapes)
from motionscale.study.spec import StudySpec


class ProgressLine:
    """Runs done / running / failed and an ETA, printed as runs start and end and every
    ``every_s`` seconds. The ETA is the calibrated estimate of what is left, spread over the
    slots and corrected by the ratio of measured to estimated time of the runs finished so far."""

    def __init__(self, total: int, done: int, failed: int, slots: int, quiet: bool, every_s: float = 30.0) -> None:
        self.total, self.done, self.failed, self.slots = total, done, failed, max(1, slots)
        self.quiet, self.every_s = quiet, every_s
        self.running: dict[str, tuple[Job, float]] = {}
        self.left_estimate = 0.0
        self.measured = self.estimated = 0.0
        self.last = 0.0

    def queue(self, jobs: list[Job]) -> None:
        """The jobs about to be executed."""
        self.left_estimate = sum(j.estimate_s for j in jobs)

    def eta_s(self) -> float:
        """Seconds until every queued run is done, by the (corrected) estimates."""
        ratio = self.measured / self.estimated if self.estimated else 1.0
        now = time.perf_counter()
        running_left = sum(max(0.0, j.estimate_s * ratio - (now - t)) for j, t in self.running.values())
        queued = self.left_estimate - sum(j.estimate_s for j, _ in self.running.values())
        return (queued * ratio + running_left) / self.slots

    def line(self) -> str:
        """The progress line."""
        eta = max(0.0, self.eta_s())  # rounding leaves -1e-9 s at the end, printed as -1m59s
        return (f"study: {self.done}/{self.total} done, {len(self.running)} running, {self.failed} failed; "
                f"ETA {int(eta // 60)}m{int(eta % 60):02d}s")

    def show(self, note: str = "") -> None:
        """Print the line (and a note)."""
        self.last = time.perf_counter()
        if not self.quiet:
            print(self.line() + (f"  [{note}]" if note else ""), flush=True)

    def started(self, job: Job) -> None:
        """A run started."""
        self.running[job.id] = (job, time.perf_counter())
        self.show(f"started {job.id}")

    def finished(self, job: Job, outcome: Outcome) -> None:
        """A run ended."""
        self.running.pop(job.id, None)
        self.left_estimate -= job.estimate_s
        if outcome.ok:
            self.done += 1
            if job.estimate_s > 0:
                self.measured += outcome.wall_s
                self.estimated += job.estimate_s
            self.show(f"finished {job.id} in {outcome.wall_s:.0f}s")
        else:
            self.failed += 1
            self.show(f"FAILED {job.id}: {outcome.error}")

    def tick(self) -> None:
        """Called while waiting."""
        if time.perf_counter() - self.last >= self.every_s:
            self.show()


def _job(spec: StudySpec, run: PlannedRun, folder: StudyFolder, shards: Path, threads: int, settings: dict,
         estimate: float | None) -> Job:
    paths = folder.run(run.id)
    paths.root.mkdir(parents=True, exist_ok=True)
    train = {**run.train, "data": str(shards.resolve()), "out": str(paths.root.resolve()), "threads": threads,
             **settings}
    e = spec.evaluation
    evaluate = ({"rollouts": e.rollouts, "modes": e.modes, "max_examples": e.max_examples,
                 "plot_examples": e.plot_examples, "score_temperature": e.score_temperature} if run.open_loop else None)
    write_json(paths.job, {"id": run.id, "train": train, "evaluate": evaluate, "plan": run.to_dict()})
    return Job(run.id, paths.root, threads, estimate or 0.0)


def pending_runs(runs: list[PlannedRun], states: dict[str, str], retry_failed: bool) -> list[PlannedRun]:
    """The runs to execute: pending and partial ones, and the failed ones when ``retry_failed``."""
    return [r for r in runs if states[r.id] in ("pending", "partial") or (retry_failed and states[r.id] == "failed")]


def execute_runs(spec: StudySpec, folder: StudyFolder, runs: list[PlannedRun], states: dict[str, str], shards: Path,
                 executor, *, threads: int, validation: int, calibration: Path, retry_failed: bool,
                 quiet: bool) -> None:
    """Calibrate and execute the :func:`pending_runs` of ``runs`` (``states``: their
    :meth:`~StudyFolder.run_states` in ``folder``) on ``shards``, in the folder's ``runs/<id>``,
    by ``executor`` (:func:`~motionscale.study.executors.make_executor`), with a progress line
    over all of ``runs``. The calibration, precision and memory settings are those of the
    executor's :class:`~motionscale.study.plan.JobTarget` (``executor.target``): the device its
    jobs train on, not this host's unless they run here."""
    todo = pending_runs(runs, states, retry_failed)
    if not todo:
        return
    timings = calibrate(spec, todo, threads=threads, cache=calibration, target=executor.target)
    jobs = []
    for r in todo:
        folder.run(r.id).error.unlink(missing_ok=True)
        settings = job_settings(spec, r, timings, executor.target)
        jobs.append(_job(spec, r, folder, shards, threads, settings,
                         estimate_seconds(r, timings, settings["precision"], validation, spec.recipe.batch)))
    failed_before = 0 if retry_failed else sum(s == "failed" for s in states.values())
    progress = ProgressLine(len(runs), sum(s == "done" for s in states.values()), failed_before,
                            getattr(executor, "slots", 1), quiet)
    progress.queue(jobs)
    progress.show("calibrated; starting")
    executor.execute(jobs, progress)


def _widen(spec: StudySpec, folder: StudyFolder, runs: list[PlannedRun], unique: int) -> tuple[list[str], bool]:
    """Add sizes to bands whose loss minimum is not inside their sizes (none whose runs would see
    the ``unique`` training examples more than ``recipe.max_epochs`` times, unless allowed); returns
    the notes and whether any size was added."""
    import numpy as np

    from motionscale.scaling.isoflop import VERTEX_OUTSIDE_RANGE, fit_band

    widenings = folder.widenings()
    notes = []
    added = False
    for budget in sorted(spec.budgets.flops):
        band = [r for r in runs if r.budget_flops == budget]
        key = repr(float(budget))
        done_so_far = max([r.widening for r in band], default=0)
        if done_so_far >= spec.window.max_widenings or spec.window.widen_sizes == 0:
            continue
        finished = [r for r in band if folder.run_state(r) == "done"]
        if len(finished) < len(band) or len(finished) < 3:
            continue  # a band with failed runs is not widened: its missing sizes are the problem
        losses = {}
        for r in finished:
            losses.setdefault(r.params, []).append(read_json(folder.run(r.id).summary, "the run's summary")["val_loss"])
        params = np.array(sorted(losses), dtype=float)
        loss = np.array([np.mean(losses[p]) for p in sorted(losses)])
        fit = fit_band(key, budget, np.arange(len(params)), params, loss, band_errors="gaussian")
        best = int(np.argmin(loss))
        side = None
        # A parabola opening downwards has a maximum for vertex: then the best run says where to go.
        curved_up = fit.parabola is not None and fit.parabola.coef[0] > 0
        if curved_up and VERTEX_OUTSIDE_RANGE in fit.flags and fit.x_opt is not None:
            side = "small" if fit.x_opt < params.min() else "large"
        elif best in (0, len(params) - 1):
            side = "small" if best == 0 else "large"
        if side is None:
            continue
        shapes = [(r.layers, r.width, r.widening) for r in band]
        new = widened_shapes(spec, budget, list(dict.fromkeys(shapes)), side, done_so_far + 1)
        if not spec.recipe.allow_over_max_epochs:
            # A widening the epoch limit would refuse is left out here, not refused after its band trained.
            planned = plan_band(spec, budget, new, reference=band[0].warmup_reference_steps)
            repeating = {(r.layers, r.width) for r in planned if exceeds_max_epochs(spec, r, unique)}
            if repeating:
                notes.append(f"budget {budget:.3g}: loss minimum at the {side} edge of the sizes; not adding "
                             + ", ".join(f"L{l} d{w}" for l, w in sorted(repeating))
                             + f": their runs would see the {unique} unique training examples more than "
                               f"recipe.max_epochs {spec.recipe.max_epochs:g} times")
                new = [shape for shape in new if shape[:2] not in repeating]
        if not new:
            continue
        widenings.setdefault(key, []).extend([list(s) for s in new])
        added = True
        notes.append(f"budget {budget:.3g}: loss minimum at the {side} edge of the sizes; adding "
                     + ", ".join(f"L{l} d{w}" for l, w, _ in new))
    if added:
        write_json(folder.widenings_file, widenings)
    return notes, added


def run_study(spec: StudySpec, folder: StudyFolder, *, executor_name: str | None = None, retry_failed: bool = False,
              quiet: bool = False, cluster: str | None = None) -> dict:
    """Execute (or finish) the study in ``folder`` with the executor ``executor_name`` (``local``
    or ``slurm``; default the spec's); returns the counts and the table paths."""
    from motionscale.study.data import prepare_data, split_sizes

    executor_name = executor_name or spec.execution.executor
    with folder.lock():
        started = time.time()
        folder.bind(spec)
        if not quiet:
            print("== data ==", flush=True)
        shards = prepare_data(spec, folder, quiet=quiet)
        data_s = time.time() - started
        unique, validation = split_sizes(shards)
        threads = spec.execution.threads_per_run or (os.cpu_count() or 1)
        executor = make_executor(executor_name, spec, folder, threads=threads, cluster=cluster)
        slots = getattr(executor, "slots", 1)
        notes: list[str] = []
        rounds = 0
        while True:
            runs = folder.current_plan(spec)
            folder.write_plan(runs, unique, validation)
            notes += over_max_epochs(spec, runs, unique)  # refused here, before any run trains, unless allowed
            states = folder.run_states(runs)
            todo = pending_runs(runs, states, retry_failed)
            if not quiet:
                print(f"== runs (round {rounds + 1}): {len(runs)} planned, {sum(s == 'done' for s in states.values())} "
                      f"done, {len(todo)} to run ==", flush=True)
            execute_runs(spec, folder, runs, states, shards, executor, threads=threads, validation=validation,
                         calibration=folder.calibration_file, retry_failed=retry_failed, quiet=quiet)
            rounds += 1
            widen_notes, widened = _widen(spec, folder, runs, unique)
            notes += widen_notes
            if not quiet:
                for note in widen_notes:
                    print(f"widening: {note}", flush=True)
            if not widened:
                break
        table = collect_study(folder)
        sessions = read_record(folder.timing_file, [])
        sessions.append({"started": started, "total_s": time.time() - started, "data_s": data_s, "rounds": rounds,
                         "executor": executor_name, "parallel_runs": slots, "threads_per_run": threads,
                         "cpu_count": os.cpu_count(), "load_average_at_end": list(os.getloadavg())})
        write_json(folder.timing_file, sessions)
    final = folder.run_states(folder.current_plan(spec))
    summary = {"runs": len(final), "done": sum(s == "done" for s in final.values()),
               "failed": sum(s == "failed" for s in final.values()), "notes": list(dict.fromkeys(notes)), **table}
    return summary
