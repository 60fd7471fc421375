"""Executors: how a study's runs are carried out, behind one small interface.

``executor.execute(jobs, progress)`` runs every :class:`Job` (each a run directory with its
``job.json``) and returns ``{job id: Outcome}``; ``progress`` is told when a run starts and ends.
A job's success or failure is only ever read from its run directory (``summary.json``,
``error.json``), so every executor leaves the same state behind. ``executor.target`` (a
:class:`~motionscale.study.plan.JobTarget`) says where its jobs train, which the plan's
calibration, precision and memory settings follow.

- :class:`LocalExecutor`: a pool of ``slots`` worker processes on this machine, each with
  ``threads`` torch threads (so ``slots x threads`` = the cores: runs never oversubscribe) or one
  GPU, each running one run after another (``worker --serve``: start-up paid once per slot);
  longest runs first, which packs a pool best. Workers die with the study (``PR_SET_PDEATHSIG``),
  so a killed study leaves no orphan training on the cores.
- :class:`SlurmExecutor`: one submitit job array, its resources from the spec's ``[execution]``
  section (:func:`slurm_parameters`). Each job runs :class:`RunJob`: the worker as a child
  process (``python -m torch.distributed.run`` from this interpreter for several GPUs or nodes,
  :func:`launch_command`); on preemption or the time limit (submitit's USR2, or SIGTERM) the
  child saves a checkpoint and the job is requeued, to resume from it. ``cluster="local"`` runs
  the same code path with submitit's local executor (CI).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import subprocess
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from motionscale.study.folder import StudyFolder
from motionscale.study.plan import CPU, JobTarget, job_target
from motionscale.study.spec import MEM_GB_PER_CPU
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


WORKER = "motionscale.study.worker"
"""The module a job runs on its run directory."""


class _ServedWorker:
    """One ``python -m motionscale.study.worker --serve`` process of the local pool: its threads,
    its GPU (or none), and the job it is running."""

    def __init__(self, threads: int, gpu: int | None) -> None:
        self.threads, self.gpu = threads, gpu
        self.process = subprocess.Popen([sys.executable, "-m", WORKER, "--serve"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, text=True, bufsize=1,
                                        env=worker_env(threads, gpu), preexec_fn=_die_with_parent)
        self.job: Job | None = None
        self.started = 0.0

    def give(self, job: Job) -> None:
        """Start ``job`` (the worker is idle)."""
        with open(RunPaths(job.run_dir).worker_pid, "w") as handle:
            handle.write(f"{self.process.pid}\n")
        self.job, self.started = job, time.perf_counter()
        self.process.stdin.write(f"{job.run_dir}\n")
        self.process.stdin.flush()

    def reply(self) -> str:
        """The job's ending once the worker answered or died: "" when it finished, else the
        fallback error of :func:`outcome_of` (the job is then no longer the worker's)."""
        line = self.process.stdout.readline()
        if line:
            return "" if line.split(" ", 1)[0] == "0" else "the worker reported a failure"
        code = self.process.wait()
        return f"worker killed by signal {-code}" if code < 0 else f"worker exited with status {code}"

    def alive(self) -> bool:
        """Whether the process still runs."""
        return self.process.poll() is None

    def stop(self, kill: bool) -> None:
        """End the process: close its input (it finishes the job it runs), or kill it."""
        if kill:
            self.process.kill()
        else:
            try:
                self.process.stdin.close()
            except OSError:
                pass
        self.process.wait()


class LocalExecutor:
    """A pool of ``slots`` served worker processes on this machine (one per GPU when ``gpus``),
    training on ``target``: each worker runs one job after another (``worker --serve``), so
    process start-up is paid once per slot; a worker that dies fails its job and is replaced."""

    name = "local"

    def __init__(self, slots: int, gpus: list[int] | None = None, poll_s: float = 0.2,
                 target: JobTarget = CPU) -> None:
        self.slots = max(1, slots)
        self.gpus = gpus or []
        self.poll_s = poll_s
        self.target = target

    def execute(self, jobs: list[Job], progress: Progress) -> dict[str, Outcome]:
        """Run ``jobs`` to their end, longest first; returns their outcomes."""
        import select

        pending = sorted(jobs, key=lambda j: -j.estimate_s)
        workers: list[_ServedWorker | None] = [None] * self.slots
        outcomes: dict[str, Outcome] = {}
        try:
            while pending or any(w is not None and w.job is not None for w in workers):
                for slot, worker in enumerate(workers):
                    if not pending or (worker is not None and worker.job is not None):
                        continue
                    job = pending[0]
                    if worker is None or not worker.alive() or worker.threads != job.threads:
                        if worker is not None:
                            worker.stop(kill=False)
                        gpu = self.gpus[slot] if slot < len(self.gpus) else None
                        workers[slot] = worker = _ServedWorker(job.threads, gpu)
                    worker.give(pending.pop(0))
                    progress.started(job)
                busy = {w.process.stdout: w for w in workers if w is not None and w.job is not None}
                ready, _, _ = select.select(list(busy), [], [], self.poll_s)
                for stream in ready:
                    worker = busy[stream]
                    job, fallback = worker.job, worker.reply()
                    worker.job = None
                    outcomes[job.id] = outcome_of(job.run_dir, fallback, time.perf_counter() - worker.started)
                    progress.finished(job, outcomes[job.id])
                progress.tick()
        finally:
            for worker in workers:
                if worker is not None:
                    worker.stop(kill=worker.job is not None)
        return outcomes


PREEMPTED_STATUSES = (128 + signal.SIGTERM, 128 + signal.SIGUSR2)
"""Exit statuses of a worker whose training stopped on SIGTERM / SIGUSR2 after saving its
checkpoint (:class:`motionscale.train.trainer.Preempted`): requeued, not failed."""

PREEMPTION_WAIT_S = 60.0
"""How long a job told to stop waits for its worker's checkpoint before it is requeued anyway
(submitit signals 90 s before the time limit)."""

RENDEZVOUS_PORTS = (29500, 20000)
"""A multi-node run's rendezvous port: the first + (crc32 of the job id) mod the second, so jobs
sharing a first node do not collide."""


def preemption_signal() -> int:
    """The signal submitit sends before preemption or the time limit (``SUBMITIT_PREEMPT_SIGNAL``,
    default USR2)."""
    return getattr(signal, "SIG" + os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2"))


def rendezvous() -> tuple[str, int, str]:
    """``(host, port, id)`` of this SLURM job's ``torch.distributed.run`` rendezvous: its first
    node (``SLURM_JOB_NODELIST``), a port from the job id (:data:`RENDEZVOUS_PORTS`), the job id."""
    import submitit

    env = submitit.JobEnvironment()
    base, spread = RENDEZVOUS_PORTS
    return env.hostnames[0], base + zlib.crc32(str(env.job_id).encode()) % spread, str(env.job_id)


def launch_command(run_dir: str, gpus: int, nodes: int = 1, module: str = WORKER) -> list[str]:
    """The command a job runs on one node: ``python -m MODULE RUN_DIR`` for one GPU or none, else
    ``python -m torch.distributed.run`` (from this interpreter, so the venv's torch whatever PATH
    holds) with ``gpus`` processes, ``--standalone`` on one node, a c10d rendezvous at the job's
    first node (:func:`rendezvous`) over ``nodes``."""
    if nodes <= 1 and gpus <= 1:
        return [sys.executable, "-m", module, run_dir]
    command = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={max(1, gpus)}"]
    if nodes <= 1:
        command.append("--standalone")
    else:
        host, port, job = rendezvous()
        command += [f"--nnodes={nodes}", "--rdzv_backend=c10d", f"--rdzv_endpoint={host}:{port}", f"--rdzv_id={job}"]
    return command + ["-m", module, run_dir]


def _job_child() -> None:
    # The launcher must outlive submitit's signal (torch.distributed.run would die of USR2); the
    # trainer installs its own handler, so an ignored USR2 reaches it as a stop request.
    signal.signal(preemption_signal(), signal.SIG_IGN)
    _die_with_parent()


class RunJob:
    """The callable a slurm job runs: the worker on its run directory as a child process
    (:func:`launch_command`). Submitit pickles it. On submitit's signal its :meth:`checkpoint`
    passes the signal to the worker, waits for its checkpoint and returns the same job for
    submitit to requeue; a SIGTERM (the scheduler preempting) or a worker ending as preempted
    (:data:`PREEMPTED_STATUSES`) requeues the same way."""

    def __init__(self, gpus: int = 1, nodes: int = 1, module: str = WORKER) -> None:
        self.gpus, self.nodes, self.module = gpus, nodes, module
        self._child: subprocess.Popen | None = None
        self._terminated = False

    def __getstate__(self) -> dict[str, Any]:
        return {"gpus": self.gpus, "nodes": self.nodes, "module": self.module}  # not the running child

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state)

    def __call__(self, run_dir: str) -> str:
        """Finish the run in ``run_dir``; returns ``"ok"`` or the one-line error (never raises, so
        a failed run does not cost requeues), or requeues the job."""
        previous = signal.signal(signal.SIGTERM, self._on_sigterm)
        try:
            self._child = subprocess.Popen(launch_command(run_dir, self.gpus, self.nodes, self.module),
                                           stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_job_child)
            code = self._child.wait()
        finally:
            signal.signal(signal.SIGTERM, previous)
        if self._terminated or code in PREEMPTED_STATUSES:
            # What submitit does on its own signal: checkpoint(), then requeue (rank 0 only).
            handler = signal.getsignal(preemption_signal())
            if callable(handler):
                handler(preemption_signal(), None)
            return "preempted"
        return "ok" if code == 0 else outcome_of(Path(run_dir), f"worker exited with status {code}").error

    def _on_sigterm(self, signum, frame) -> None:
        self._terminated = True
        self._signal_child(signum)

    def _signal_child(self, signum: int) -> None:
        if self._child is not None and self._child.returncode is None:
            try:
                os.killpg(self._child.pid, signum)
            except ProcessLookupError:
                pass

    def _wait_for_child(self, timeout_s: float) -> None:
        # Called from a signal handler that interrupted Popen.wait, which holds the Popen's lock:
        # watch for the exit without reaping it (WNOWAIT), the interrupted wait still does.
        deadline = time.monotonic() + timeout_s
        while self._child is not None and self._child.returncode is None and time.monotonic() < deadline:
            try:
                if os.waitid(os.P_PID, self._child.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
                    return
            except ChildProcessError:
                return
            time.sleep(0.05)

    def checkpoint(self, run_dir: str):
        """Have the worker save its checkpoint (the signal passed on to its process group, at
        most :data:`PREEMPTION_WAIT_S` of waiting), then requeue the same run (submitit calls
        this on its signal)."""
        import submitit

        self._signal_child(preemption_signal())
        self._wait_for_child(PREEMPTION_WAIT_S)
        return submitit.helpers.DelayedSubmission(self, run_dir)


def slurm_parameters(spec, name: str = "motionscale-study") -> dict[str, Any]:
    """The submitit parameters of a study's slurm jobs, from its ``[execution]`` section: one task
    per node on ``slurm_nodes`` nodes, ``slurm_gpus_per_run`` GPUs and ``slurm_cpus_per_run`` CPUs
    per GPU (per job without GPUs) on each, ``slurm_mem_gb`` of memory per node (0:
    :data:`~motionscale.study.spec.MEM_GB_PER_CPU` per CPU), the time limit, partition, account,
    constraint and array parallelism."""
    x = spec.execution
    cpus = x.slurm_cpus_per_run * max(1, x.slurm_gpus_per_run)
    parameters: dict[str, Any] = {
        "name": name, "timeout_min": x.slurm_timeout_min, "nodes": x.slurm_nodes, "tasks_per_node": 1,
        "cpus_per_task": cpus, "mem_gb": x.slurm_mem_gb or MEM_GB_PER_CPU * cpus,
        "slurm_array_parallelism": x.slurm_array_parallelism}
    if x.slurm_gpus_per_run:
        parameters["gpus_per_node"] = x.slurm_gpus_per_run
    for name in ("slurm_partition", "slurm_account", "slurm_constraint"):
        if getattr(x, name):
            parameters[name] = getattr(x, name)
    return parameters


class SlurmExecutor:
    """One submitit job array over the runs (``cluster="local"``: submitit's local executor), with
    submitit ``parameters`` (:func:`slurm_parameters`), each job a :class:`RunJob` of ``gpus``
    GPUs on each of ``nodes`` nodes, training on ``target``."""

    name = "slurm"

    def __init__(self, folder: Path, parameters: dict[str, Any], *, cluster: str | None = None, gpus: int = 1,
                 nodes: int = 1, max_requeues: int = 3, target: JobTarget = CPU, poll_s: float = 2.0) -> None:
        self.folder = folder
        self.cluster = cluster
        self.parameters = dict(parameters)
        self.gpus, self.nodes = gpus, nodes
        self.max_requeues = max_requeues
        self.target = target
        self.poll_s = poll_s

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
        submitted = executor.map_array(RunJob(self.gpus, self.nodes), [str(j.run_dir) for j in ordered])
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
    keeps submitit's files in the folder's ``slurm/``), with the
    :func:`~motionscale.study.plan.job_target` of where its jobs run (submitit's local cluster:
    this machine)."""
    x = spec.execution
    if name == "local":
        gpus = _gpus()
        slots = len(gpus) if gpus else max(1, (os.cpu_count() or 1) // max(1, threads))
        return LocalExecutor(slots, gpus, target=job_target(spec, "local", len(gpus)))
    # submitit's own choice when no cluster is named: SLURM where srun is, else this machine.
    on_slurm = (cluster or ("slurm" if shutil.which("srun") else "local")) == "slurm"
    target = job_target(spec, "slurm") if on_slurm else job_target(spec, "local")
    return SlurmExecutor(folder.slurm, slurm_parameters(spec), cluster=cluster, gpus=x.slurm_gpus_per_run,
                         nodes=x.slurm_nodes, max_requeues=x.slurm_max_requeues, target=target)


def _gpus() -> list[int]:
    try:
        import torch

        return list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    except ImportError:
        return []

