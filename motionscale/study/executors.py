"""Executors: how a study's runs are carried out, behind one small interface.

``executor.execute(jobs, progress)`` runs every :class:`Job` (each a run directory with its
``job.json``) and returns ``{job id: Outcome}``; ``progress`` is told when a run starts and ends.
A job's success or failure is only ever read from its run directory (``summary.json``,
``error.json``), so every executor leaves the same state behind.

- :class:`LocalExecutor`: a pool of worker processes on this machine, ``slots`` at a time, each
  with ``threads`` torch threads (so ``slots x threads`` = the cores: runs never oversubscribe) or
  one GPU each; longest runs first, which packs a pool best. Workers die with the study
  (``PR_SET_PDEATHSIG``), so a killed study leaves no orphan training on the cores.
- :class:`SlurmExecutor`: one submitit job array; each job is a checkpointable callable that
  submitit requeues on preemption or timeout, and that resumes the run from its checkpoint.
  A multi-GPU run is ``torchrun --nproc_per_node G`` inside its job. ``cluster="local"`` runs
  the same code path with submitit's local executor (CI).
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from motionscale.study.folder import StudyFolder
from motionscale.train.run_paths import RunPaths


@dataclass(frozen=True)
class Job:
    """One run to execute: its id, directory, threads and expected seconds (for packing)."""

    id: str
    run_dir: Path
    threads: int
    estimate_s: float


@dataclass(frozen=True)
class Outcome:
    """How a job ended: ``ok``, or ``error`` (one line)."""

    ok: bool
    error: str = ""
    wall_s: float = 0.0


class Progress(Protocol):
    """What an executor reports to."""

    def started(self, job: Job) -> None: ...

    def finished(self, job: Job, outcome: Outcome) -> None: ...

    def tick(self) -> None: ...


def outcome_of(run_dir: Path, fallback: str, wall_s: float = 0.0) -> Outcome:
    """A finished job's outcome from its directory: ``error.json`` wins, else ``summary.json``."""
    import json

    paths = RunPaths(run_dir)
    if paths.error.exists():
        try:
            return Outcome(False, json.loads(paths.error.read_text())["error"], wall_s)
        except (OSError, ValueError, KeyError):
            return Outcome(False, f"{paths.error}: unreadable error record", wall_s)
    if paths.summary.exists() and not fallback:
        return Outcome(True, "", wall_s)
    return Outcome(False, fallback or "the worker ended without a summary", wall_s)


def _die_with_parent() -> None:
    # Linux only (prctl); elsewhere the workers merely outlive a killed study.
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def worker_env(threads: int, gpu: int | None = None) -> dict[str, str]:
    """Environment of a worker: thread pools capped at ``threads``; one GPU or none."""
    env = dict(os.environ)
    if threads:
        for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env[name] = str(threads)
    if gpu is not None:
        env["CUDA_VISIBLE_DEVICES"] = str(gpu)
    return env


class LocalExecutor:
    """Worker processes on this machine, ``slots`` at once (one per GPU when ``gpus``)."""

    name = "local"

    def __init__(self, slots: int, gpus: list[int] | None = None, poll_s: float = 0.2) -> None:
        self.slots = max(1, slots)
        self.gpus = gpus or []
        self.poll_s = poll_s

    def execute(self, jobs: list[Job], progress: Progress) -> dict[str, Outcome]:
        """Run ``jobs`` to their end, longest first; returns their outcomes."""
        pending = sorted(jobs, key=lambda j: -j.estimate_s)
        free_gpus = list(self.gpus)
        running: dict[int, tuple[subprocess.Popen, Job, float, int | None, object]] = {}
        outcomes: dict[str, Outcome] = {}
        try:
            while pending or running:
                while pending and len(running) < self.slots:
                    job = pending.pop(0)
                    gpu = free_gpus.pop(0) if free_gpus else None
                    log = open(RunPaths(job.run_dir).log, "ab")
                    proc = subprocess.Popen([sys.executable, "-m", "motionscale.study.worker", str(job.run_dir)],
                                            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            env=worker_env(job.threads, gpu), preexec_fn=_die_with_parent)
                    with open(RunPaths(job.run_dir).worker_pid, "w") as handle:
                        handle.write(f"{proc.pid}\n")
                    running[proc.pid] = (proc, job, time.perf_counter(), gpu, log)
                    progress.started(job)
                time.sleep(self.poll_s)
                for pid, (proc, job, started, gpu, log) in list(running.items()):
                    code = proc.poll()
                    if code is None:
                        continue
                    log.close()
                    del running[pid]
                    if gpu is not None:
                        free_gpus.append(gpu)
                    fallback = "" if code == 0 else (
                        f"worker killed by signal {-code}" if code < 0 else f"worker exited with status {code}")
                    outcomes[job.id] = outcome_of(job.run_dir, fallback, time.perf_counter() - started)
                    progress.finished(job, outcomes[job.id])
                progress.tick()
        finally:
            for proc, *_ in running.values():
                proc.kill()
                proc.wait()
        return outcomes


class RunJob:
    """The callable a slurm job runs: the worker in this process, or under torchrun for several
    GPUs. Submitit pickles it; its ``checkpoint`` requeues it (the run resumes from its checkpoint)."""

    def __init__(self, gpus: int = 1) -> None:
        self.gpus = gpus

    def __call__(self, run_dir: str) -> str:
        """Finish the run in ``run_dir``; returns ``"ok"`` or the one-line error (never raises, so
        a failed run does not cost requeues)."""
        from motionscale.study import worker

        if self.gpus > 1:
            code = subprocess.call(["torchrun", "--standalone", f"--nproc_per_node={self.gpus}", "-m",
                                    "motionscale.study.worker", run_dir])
        else:
            code = worker.main([run_dir])
        return "ok" if code == 0 else outcome_of(Path(run_dir), f"worker exited with status {code}").error

    def checkpoint(self, run_dir: str):
        """Requeue the same run (called by submitit on preemption or timeout)."""
        import submitit

        return submitit.helpers.DelayedSubmission(self, run_dir)


class SlurmExecutor:
    """One submitit job array over the runs (``cluster="local"``: submitit's local executor)."""

    name = "slurm"

    def __init__(self, folder: Path, *, cluster: str | None = None, partition: str = "", account: str = "",
                 timeout_min: int = 240, cpus_per_run: int = 8, gpus_per_run: int = 1, array_parallelism: int = 64,
                 max_requeues: int = 3, poll_s: float = 2.0) -> None:
        self.folder = folder
        self.cluster = cluster
        self.gpus = gpus_per_run
        self.poll_s = poll_s
        self.parameters: dict = {"timeout_min": timeout_min, "cpus_per_task": cpus_per_run,
                                 "slurm_array_parallelism": array_parallelism, "name": "motionscale-study"}
        self.max_requeues = max_requeues
        if gpus_per_run:
            self.parameters["gpus_per_node"] = gpus_per_run
        if partition:
            self.parameters["slurm_partition"] = partition
        if account:
            self.parameters["slurm_account"] = account

    def execute(self, jobs: list[Job], progress: Progress) -> dict[str, Outcome]:
        """Submit the array, wait for every job, return the outcomes."""
        import submitit

        # Requeues are the slurm executor's own setting, not a job parameter.
        executor = submitit.AutoExecutor(folder=str(self.folder), cluster=self.cluster,
                                         slurm_max_num_timeout=self.max_requeues)
        params = dict(self.parameters)
        if executor.cluster != "slurm":
            params.pop("gpus_per_node", None)  # the local executor would demand visible GPUs
        executor.update_parameters(**params)
        ordered = sorted(jobs, key=lambda j: -j.estimate_s)
        submitted = executor.map_array(RunJob(self.gpus), [str(j.run_dir) for j in ordered])
        started = time.perf_counter()
        for job in ordered:
            progress.started(job)
        outcomes: dict[str, Outcome] = {}
        waiting = dict(zip((j.id for j in ordered), zip(ordered, submitted)))
        while waiting:
            time.sleep(self.poll_s)
            for job_id, (job, handle) in list(waiting.items()):
                if not handle.done():
                    continue
                del waiting[job_id]
                try:
                    result = handle.result()
                    error = "" if result == "ok" else str(result)
                except Exception as exc:  # a job killed by the scheduler, or out of requeues
                    error = f"slurm job {handle.job_id}: {type(exc).__name__}: {str(exc).strip().splitlines()[-1:]}"
                outcomes[job_id] = outcome_of(job.run_dir, error, time.perf_counter() - started)
                progress.finished(job, outcomes[job_id])
            progress.tick()
        return outcomes


def make_executor(name: str, spec, folder: StudyFolder, *, threads: int, cluster: str | None = None):
    """The executor ``name`` configured from the spec's ``[execution]`` section (the slurm one
    keeps submitit's files in the folder's ``slurm/``)."""
    x = spec.execution
    if name == "local":
        gpus = _gpus()
        slots = len(gpus) if gpus else max(1, (os.cpu_count() or 1) // max(1, threads))
        return LocalExecutor(slots, gpus)
    return SlurmExecutor(folder.slurm, cluster=cluster, partition=x.slurm_partition, account=x.slurm_account,
                         timeout_min=x.slurm_timeout_min, cpus_per_run=x.slurm_cpus_per_run,
                         gpus_per_run=x.slurm_gpus_per_run, array_parallelism=x.slurm_array_parallelism,
                         max_requeues=x.slurm_max_requeues)


def _gpus() -> list[int]:
    try:
        import torch

        return list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    except ImportError:
        return []

