"""The SLURM and CUDA rules of a study and of the sampler, checked on the CPU: calibration and
precision for the jobs' GPUs, resources from the spec, the launch command, requeue on preemption
(submitit's local executor, a fake worker), memory planning, host syncs, device-independent
sampling, and bench/gpu_check.py without CUDA. No test here runs a real cluster or a GPU."""

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch

from motionscale.errors import ConfigError
from motionscale.study.executors import (PREEMPTED_STATUSES, WORKER, RunJob, launch_command, make_executor,
                                         slurm_parameters)
from motionscale.study.folder import StudyFolder
from motionscale.study.gpus import GPUS, gpu_for_device_name
from motionscale.study.plan import (CPU, GPU_MEMORY_FRACTION, calibrate, choose_precision, job_settings, job_target,
                                    memory_plan, model_config, plan_study, study_example_config, training_bytes)
from motionscale.study.runner import execute_runs
from motionscale.study.spec import build_spec, preset_spec
from motionscale.train.config import from_dict

REPO = Path(__file__).resolve().parents[1]


def _slurm_spec(**execution):
    return build_spec({"preset": "cpu-mini", "execution": {"executor": "slurm", "slurm_gpus_per_run": 1, **execution}})


# -- 1. calibration and precision on the jobs' device -------------------------------------------


def test_a_gpu_slurm_study_is_estimated_from_flops_not_timed_on_the_submit_host(monkeypatch):
    import motionscale.study.plan as plan

    monkeypatch.setattr(plan, "_step_seconds", lambda *a, **k: pytest.fail("timed a step on the submitting host"))
    spec = _slurm_spec(gpu_mfu=0.25)
    target = job_target(spec)
    assert target.device == "cuda" and target.gpu.name == "h100" and target.ranks == 1
    runs = plan_study(spec)
    timings = calibrate(spec, runs, threads=1, target=target)
    run = runs[0]
    expected = spec.recipe.batch * run.train_flops_per_example / (0.25 * GPUS["h100"].bf16_flops)
    assert timings[f"{run.layers}x{run.width}"]["bf16"] == pytest.approx(expected)
    # auto resolves as the jobs' GPU will: bf16 with native bf16 (sm80+), fp32 on a V100
    assert choose_precision(spec, run, timings, target) == "bf16"
    v100 = _slurm_spec(slurm_gpu="v100")
    assert choose_precision(v100, run, calibrate(v100, runs, threads=1), job_target(v100)) == "fp32"
    bf16_on_v100 = build_spec({"preset": "cpu-mini", "recipe": {"precision": "bf16"},
                               "execution": {"executor": "slurm", "slurm_gpu": "v100"}})
    with pytest.raises(ConfigError, match="v100.*no native bf16"):
        choose_precision(bf16_on_v100, run, {}, job_target(bf16_on_v100))
    with pytest.raises(ConfigError, match="execution.slurm_gpu must be one of"):
        _slurm_spec(slurm_gpu="k80")


class _RecordingExecutor:
    def __init__(self, target):
        self.target, self.jobs = target, []

    def execute(self, jobs, progress):
        self.jobs += jobs
        return {}


def test_the_runner_writes_the_jobs_device_settings_into_job_json(tmp_path, monkeypatch):
    import motionscale.study.plan as plan

    monkeypatch.setattr(plan, "_step_seconds", lambda *a, **k: pytest.fail("timed a step on the submitting host"))
    spec = _slurm_spec()
    folder = StudyFolder(tmp_path / "study")
    executor = make_executor("slurm", spec, folder, threads=2, cluster="slurm")
    assert executor.target == job_target(spec, "slurm")
    assert make_executor("slurm", spec, folder, threads=2, cluster="local").target == job_target(spec, "local")
    runs = plan_study(spec)[:2]
    recorder = _RecordingExecutor(executor.target)
    execute_runs(spec, folder, runs, {r.id: "pending" for r in runs}, tmp_path / "shards", recorder, threads=2,
                 validation=10, calibration=folder.calibration_file, retry_failed=False, quiet=True)
    assert len(recorder.jobs) == 2 and all(j.estimate_s > 0 for j in recorder.jobs)
    train = json.loads(folder.run(runs[0].id).job.read_text())["train"]
    assert (train["precision"], train["device"], train["threads"], train["micro_batch"],
            train["activation_checkpointing"]) == ("bf16", "cuda", 8, 0, False)
    from_dict(train)  # a TrainConfig the worker can load


# -- 2. resources and the launch command --------------------------------------------------------


def test_slurm_resources_come_from_the_spec_and_scale_with_the_gpus(tmp_path, monkeypatch):
    spec = _slurm_spec(slurm_gpus_per_run=4, slurm_nodes=2, slurm_cpus_per_run=6, slurm_partition="gpu",
                       slurm_account="acct", slurm_constraint="h100", slurm_timeout_min=120)
    parameters = slurm_parameters(spec)
    assert parameters == {"name": "motionscale-study", "timeout_min": 120, "nodes": 2, "tasks_per_node": 1,
                          "cpus_per_task": 24, "mem_gb": 96, "gpus_per_node": 4, "slurm_partition": "gpu",
                          "slurm_account": "acct", "slurm_constraint": "h100", "slurm_array_parallelism": 64}
    assert slurm_parameters(_slurm_spec(slurm_mem_gb=500))["mem_gb"] == 500
    assert slurm_parameters(_slurm_spec(slurm_gpus_per_run=0))["cpus_per_task"] == 8
    # The sbatch script submitit writes from them (a fake srun on PATH: no cluster is reached).
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 0\n")
    (bin_dir / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    import submitit

    executor = submitit.AutoExecutor(folder=str(tmp_path / "slurm"), cluster="slurm")
    executor.update_parameters(**parameters)
    script = executor._executor._make_submission_file_text("python -m submitit.core._submit x", "uid")
    for line in ("--cpus-per-task=24", "--gpus-per-node=4", "--mem=96GB", "--nodes=2", "--ntasks-per-node=1",
                 "--partition=gpu", "--account=acct", "--constraint=h100", "--time=120", "--signal=USR2@90"):
        assert f"#SBATCH {line}" in script, line


def test_runs_are_launched_from_this_interpreter_with_torch_distributed_run(monkeypatch):
    assert launch_command("RUN", gpus=1) == [sys.executable, "-m", WORKER, "RUN"]
    assert launch_command("RUN", gpus=4) == [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=4",
                                             "--standalone", "-m", WORKER, "RUN"]
    for name, value in {"SUBMITIT_EXECUTOR": "slurm", "SLURM_JOB_ID": "4242", "SLURM_JOB_NODELIST": "gpu[003-004]",
                        "SLURM_NODEID": "1", "SLURM_JOB_NUM_NODES": "2", "SLURM_NTASKS": "2", "SLURM_PROCID": "1",
                        "SLURM_LOCALID": "0"}.items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("SLURM_ARRAY_JOB_ID", raising=False)
    command = launch_command("RUN", gpus=8, nodes=2)
    assert command[:4] == [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=8"]
    assert "--nnodes=2" in command and "--rdzv_backend=c10d" in command and "--rdzv_id=4242" in command
    endpoint = next(a for a in command if a.startswith("--rdzv_endpoint="))
    assert endpoint.startswith("--rdzv_endpoint=gpu003:") and 29500 <= int(endpoint.rsplit(":", 1)[1]) < 49500
    assert launch_command("RUN", gpus=8, nodes=2) == command  # every node computes the same rendezvous
    assert not any("torchrun" in a for a in command)


def test_the_requeued_job_is_the_same_run_without_its_process():
    job = RunJob(gpus=4, nodes=2)
    job._child = subprocess.Popen([sys.executable, "-c", "pass"])
    job._child.wait()
    delayed = job.checkpoint("RUN")
    again = pickle.loads(pickle.dumps(delayed.function))
    assert (again.gpus, again.nodes, again.module, delayed.args) == (4, 2, WORKER, ("RUN",))
    assert again._child is None


# -- 3. requeue on preemption (submitit's local executor) ---------------------------------------

FAKE_WORKER = '''
import json, os, signal, sys, time
run = sys.argv[1]
with open(os.path.join(run, "attempts"), "a") as handle:
    handle.write("start\\n")
if os.path.exists(os.path.join(run, "checkpoint")):
    json.dump({"val_loss": 1.0}, open(os.path.join(run, "summary.json"), "w"))
    sys.exit(0)
stop = []
for sig in (signal.SIGTERM, signal.SIGUSR2):
    signal.signal(sig, lambda signum, frame: stop.append(signum))
open(os.path.join(run, "ready"), "w").write(f"{os.getpid()} {os.getppid()}")
deadline = time.time() + 60
while not stop and time.time() < deadline:
    time.sleep(0.02)
open(os.path.join(run, "checkpoint"), "w").write("saved")
sys.exit(128 + stop[0] if stop else 1)
'''


@pytest.mark.parametrize("who, sig", [("job", signal.SIGUSR2), ("job", signal.SIGTERM), ("worker", signal.SIGTERM)])
def test_a_preempted_job_checkpoints_and_is_requeued_not_failed(tmp_path, monkeypatch, who, sig):
    import submitit

    (tmp_path / "fake_worker.py").write_text(FAKE_WORKER)
    monkeypatch.setenv("PYTHONPATH", f"{tmp_path}{os.pathsep}{REPO}")
    run = tmp_path / "run"
    run.mkdir()
    executor = submitit.AutoExecutor(folder=str(tmp_path / "slurm"), cluster="local")
    executor.update_parameters(timeout_min=3)
    job = executor.submit(RunJob(gpus=1, module="fake_worker"), str(run))
    ready = run / "ready"
    deadline = time.time() + 60
    while not ready.exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.2)
    worker_pid, job_pid = (int(p) for p in ready.read_text().split())
    signalled = time.time()
    os.kill(job_pid if who == "job" else worker_pid, sig)  # the scheduler signals the job; or the worker alone
    assert job.result() == "ok"
    assert time.time() - signalled < 30  # the job saw its worker's checkpoint, it did not wait out its patience
    assert (run / "attempts").read_text().splitlines() == ["start", "start"]  # resumed once, from its checkpoint
    assert (run / "checkpoint").read_text() == "saved" and (run / "summary.json").exists()


def test_preempted_statuses_are_those_of_the_trainers_preempted_exit():
    from motionscale.train.trainer import Preempted

    assert {Preempted(s, 3, "run").code for s in (signal.SIGTERM, signal.SIGUSR2)} == set(PREEMPTED_STATUSES)


# -- 4. memory planning -------------------------------------------------------------------------


def test_gpu_runs_get_the_largest_micro_batch_that_fits_then_activation_checkpointing():
    spec = preset_spec("paper")
    runs = plan_study(spec)
    largest = max(runs, key=lambda r: r.params)
    cfg = model_config(study_example_config(spec), largest.layers, largest.width, spec.grid.heads)
    memory = GPUS["h100"].memory_bytes
    micro, checkpointing = memory_plan(cfg, 512, bf16=True, memory_bytes=memory)
    assert training_bytes(cfg, 512, bf16=True, checkpointing=False) > GPU_MEMORY_FRACTION * memory  # the case
    assert micro and 512 % micro == 0 and not checkpointing
    assert training_bytes(cfg, micro, bf16=True, checkpointing=False) <= GPU_MEMORY_FRACTION * memory
    bigger = min(m for m in range(micro + 1, 513) if 512 % m == 0)
    assert training_bytes(cfg, bigger, bf16=True, checkpointing=False) > GPU_MEMORY_FRACTION * memory
    small = int(training_bytes(cfg, 1, bf16=True, checkpointing=True) / GPU_MEMORY_FRACTION) + 1
    assert memory_plan(cfg, 512, bf16=True, memory_bytes=small)[1] is True
    with pytest.raises(ConfigError, match="even at one example per micro-batch with activation checkpointing"):
        memory_plan(cfg, 512, bf16=True, memory_bytes=small // 2)
    settings = job_settings(spec, largest, {}, job_target(spec))
    assert (settings["micro_batch"], settings["activation_checkpointing"]) == (micro, False)
    assert from_dict({**largest.train, **settings}).micro_batch == micro


def test_cpu_plans_get_no_memory_settings():
    spec = preset_spec("cpu-mini")
    run = plan_study(spec)[0]
    assert job_target(spec, "local", local_gpus=0) == CPU
    assert job_settings(spec, run, {"2x8": {}}, CPU) == {"precision": "fp32"}


# -- 5. host syncs and device-independent sampling ----------------------------------------------


class _HostTensors(torch.utils._python_dispatch.TorchDispatchMode):
    """Records every op that produces or reads a CPU tensor while the model runs on ``meta``: on a
    GPU each would be a host tensor copied to the device."""

    def __init__(self):
        super().__init__()
        self.ops = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        tensors = [t for t in torch.utils._pytree.tree_leaves((args, kwargs, out)) if isinstance(t, torch.Tensor)]
        if any(t.device.type == "cpu" for t in tensors):
            self.ops.append(str(func))
        return out


def test_forward_and_decode_steps_copy_no_host_tensor():
    from motionscale.model import ModelConfig, MotionLM
    from motionscale.model.accounting import dummy_batch

    for encoding in ("per_step", "per_element"):
        cfg = ModelConfig(layers=1, width=32, num_steps=4, scene_encoding=encoding)
        with torch.device("meta"):
            model = MotionLM(cfg).eval()
        scene, agents, tokens = dummy_batch(cfg, 2, device="meta")
        with torch.no_grad(), _HostTensors() as seen:
            model(scene, agents, tokens)
        assert seen.ops == [], encoding
        # start_decode reads two flags to the host per sampling call: every agent valid, every scene key valid
        # (meta has no values: say all valid)
        with torch.no_grad(), mock.patch.object(torch.Tensor, "__bool__", lambda self: True):
            state = model.start_decode(model.encode(scene), agents, 3)
        # torch.tensor(values, device=...) copies from the host without passing the dispatcher
        with torch.no_grad(), _HostTensors() as seen, mock.patch("torch.tensor", side_effect=AssertionError):
            previous = None
            for _ in range(cfg.num_steps):
                previous = model.decode_step(state, previous).argmax(-1)
        assert seen.ops == [], encoding


def _rows_with_ties(generator, rows=3000, vocab=169):
    logits = torch.randn(rows, vocab, generator=generator) * torch.rand(rows, 1, generator=generator) * 8
    logits[::3, 1::7] = logits[::3, :1]  # exact ties with the first token in every third row
    logits[1::3, 10:40] = 0.0
    return torch.softmax(logits, dim=-1)


def test_the_torch_nucleus_path_gives_the_cpu_fast_paths_tokens():
    from motionscale.predict.sampling import _nucleus_token_cpu, _nucleus_token_torch

    g = torch.Generator().manual_seed(0)
    for top_p in (0.3, 0.9, 0.95, 0.999):
        probs = _rows_with_ties(g)
        uniform = torch.rand(probs.shape[0], generator=g)
        fast = _nucleus_token_cpu(probs.numpy(), top_p, uniform.numpy())
        assert np.array_equal(_nucleus_token_torch(probs, top_p, uniform).numpy(), fast), top_p


def test_rollouts_are_token_identical_through_either_nucleus_path(monkeypatch):
    from motionscale.model import ModelConfig, MotionLM
    from motionscale.model.accounting import dummy_batch
    from motionscale.predict import sampling

    cfg = ModelConfig(layers=1, width=32, num_steps=6)
    torch.manual_seed(0)
    model = MotionLM(cfg)
    scene, agents, _ = dummy_batch(cfg, batch=3)
    run = lambda: sampling.sample_rollouts(model, scene, agents, 16, generator=torch.Generator().manual_seed(7))  # noqa: E731
    fast = run()
    monkeypatch.setattr(sampling, "_nucleus_token_cpu", lambda probs, top_p, uniform: sampling._nucleus_token_torch(
        torch.from_numpy(probs), top_p, torch.from_numpy(uniform)).numpy())
    assert torch.equal(run(), fast)


def test_the_predictor_encodes_each_batch_once_and_samples_as_before(monkeypatch):
    from motionscale.model import ModelConfig, MotionLM
    from motionscale.model.accounting import dummy_batch
    from motionscale.predict import sampling

    cfg = ModelConfig(layers=1, width=32, num_steps=5)
    torch.manual_seed(0)
    model = MotionLM(cfg)
    scene, agents, _ = dummy_batch(cfg, batch=2)
    # Chunks of 3 + 3 + 1 rollouts, each encoding the scene (the former way) ...
    generators = [torch.Generator().manual_seed(s) for s in (1, 2)]
    before = torch.cat([sampling.sample_rollouts(model, scene, agents, n, generator=generators) for n in (3, 3, 1)], 1)
    # ... and with the encoding made once.
    calls = []
    encode = model.encode
    monkeypatch.setattr(model, "encode", lambda s: calls.append(1) or encode(s))
    encoding = sampling.encode_scene(model, scene)
    generators = [torch.Generator().manual_seed(s) for s in (1, 2)]
    after = torch.cat([sampling.sample_rollouts(model, scene, agents, n, generator=generators, encoding=encoding)
                       for n in (3, 3, 1)], 1)
    assert torch.equal(after, before) and len(calls) == 1


def test_the_sampling_memory_default_is_by_device():
    from motionscale.predict.predictors import CPU_SAMPLING_MB, sampling_memory_mb

    assert sampling_memory_mb("cpu") == CPU_SAMPLING_MB == 1024.0


def test_gpu_names_map_to_their_table_entries():
    assert gpu_for_device_name("NVIDIA H100 80GB HBM3").name == "h100"
    assert gpu_for_device_name("NVIDIA A100-SXM4-40GB").name == "a100-40gb"
    assert gpu_for_device_name("NVIDIA A10").name == "a10"
    assert gpu_for_device_name("Tesla V100-SXM2-32GB").peak_flops("bf16") == 0.0
    assert gpu_for_device_name("NVIDIA GeForce GTX 1080") is None


# -- 6. bench/gpu_check.py without CUDA ---------------------------------------------------------


def test_gpu_check_says_there_is_no_cuda_and_exits_0():
    script = REPO / "bench" / "gpu_check.py"
    help_text = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, check=True)
    assert "usage" in help_text.stdout
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is here: the check would run for minutes")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True)
    assert done.returncode == 0
    assert json.loads(done.stdout.strip().splitlines()[-1]) == {
        "cuda": False, "message": "gpu_check: no CUDA device here; nothing was measured"}
