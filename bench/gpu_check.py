"""The first-GPU check: everything the CPU tests cannot run, in one short run. Prints one JSON object.

    python bench/gpu_check.py [--out FILE] [--seconds 3] [--no-compile] [--no-data]

On a machine without CUDA it prints ``{"cuda": false, ...}`` with a one-line message and exits 0.
On one GPU (about 5 minutes, most of it SUMO data and torch.compile) it measures and checks:

- ``train_step``: forward + backward + AdamW at L8 d512 with the paper preset's E = 673 scene
  tokens, batch ``--batch``, in strict fp32 (TF32 off), fp32 with TF32, bf16 autocast and bf16
  compiled: examples/s, achieved FLOP/s (3 x the Appendix A forward count per example) and MFU
  against the device's peak for that arithmetic (``motionscale.study.gpus``; null for a GPU the
  table does not know);
- ``nccl``: a one-rank NCCL process group: an all-reduce of a CUDA tensor and one DDP step whose
  gradients match the plain step's;
- ``resume`` (SUMO data, skipped with ``--no-data``): ``motionscale train`` on CUDA stopped by
  SIGUSR2 (submitit's preemption signal) exits as preempted with a checkpoint, resumes, and its
  losses match an uninterrupted run's;
- ``accumulation``: the same run with micro-batches of a quarter of the batch gives the full
  batch's losses (float tolerance);
- ``sampling``: R = 1024 rollouts of one example at L8 d512: seconds, rollouts/s, and the nucleus
  token of the torch path against the numpy path on the GPU's probabilities.

Nothing here is a claim until it ran on a GPU: the JSON names the device it ran on.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

from motionscale.train.run_paths import RunPaths

CLI = [sys.executable, "-m", "motionscale.cli"]


def _timed(step, seconds: float) -> float:
    """Seconds per call of ``step`` (after two warm-up calls), CUDA-synchronised."""
    import torch

    step()
    step()
    torch.cuda.synchronize()
    reps, start = 0, time.perf_counter()
    while reps < 3 or time.perf_counter() - start < seconds:
        step()
        reps += 1
    torch.cuda.synchronize()
    return (time.perf_counter() - start) / reps


def _paper_model_config(layers: int, width: int):
    from motionscale.examples.config import preset
    from motionscale.study.plan import model_config

    return model_config(preset("paper"), layers, width)


def train_step(batch: int, seconds: float, compile_too: bool, gpu) -> dict:
    """Throughput of the bare training step at L8 d512, E = 673, in each arithmetic."""
    import torch

    from motionscale.study.plan import synthetic_step
    from motionscale.train.config import TrainConfig
    from motionscale.train.trainer import plan_run

    cfg = _paper_model_config(8, 512)
    per_example = plan_run(TrainConfig(layers=8, width=512, batch=batch), cfg).train_flops_per_example
    out = {"layers": 8, "width": 512, "scene_tokens": cfg.scene_tokens, "batch": batch,
           "train_flops_per_example": per_example, "modes": {}}
    modes = [("fp32-strict", False, False, False), ("fp32", True, False, False), ("bf16", True, True, False)]
    if compile_too:
        modes.append(("bf16-compiled", True, True, True))
    for name, tf32, bf16, compiled in modes:
        torch.backends.cuda.matmul.allow_tf32 = tf32
        torch.backends.cudnn.allow_tf32 = tf32
        step = synthetic_step(cfg, batch, bf16=bf16, device="cuda", compiled=compiled)
        started = time.perf_counter()
        seconds_per_step = _timed(step, seconds)
        flops = batch * per_example / seconds_per_step
        precision = "bf16" if bf16 else ("fp32" if tf32 else "fp32-strict")
        peak = gpu.peak_flops(precision) if gpu is not None else 0.0
        out["modes"][name] = {"step_s": seconds_per_step, "examples_per_s": batch / seconds_per_step,
                              "achieved_flops": flops, "peak_flops": peak or None,
                              "mfu": flops / peak if peak else None, "wall_s": time.perf_counter() - started,
                              "max_memory_gb": torch.cuda.max_memory_allocated() / 1e9}
        del step
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True
    return out


def nccl_step() -> dict:
    """A one-rank NCCL group: an all-reduce and a DDP step against the plain one."""
    import torch
    import torch.distributed as dist

    from motionscale.model.accounting import dummy_batch
    from motionscale.model.config import ModelConfig
    from motionscale.model.loss import token_loss
    from motionscale.model.motionlm import MotionLM

    dist.init_process_group("nccl", init_method="tcp://127.0.0.1:29611", rank=0, world_size=1)
    try:
        flag = torch.ones(3, device="cuda")
        dist.all_reduce(flag)
        cfg = ModelConfig(layers=2, width=64)
        torch.manual_seed(0)
        plain = MotionLM(cfg).cuda()
        ddp_model = MotionLM(cfg).cuda()
        ddp_model.load_state_dict(plain.state_dict())
        ddp = torch.nn.parallel.DistributedDataParallel(ddp_model, device_ids=[0])
        scene, agents, tokens = dummy_batch(cfg, 8, device="cuda")
        valid = torch.ones_like(tokens, dtype=torch.bool)
        for net in (plain, ddp):
            token_loss(net(scene, agents, tokens), tokens, valid).backward()
        diff = max(float((a.grad - b.grad).abs().max()) for a, b in zip(plain.parameters(), ddp_model.parameters()))
        return {"all_reduce": flag.tolist(), "ddp_grad_max_abs_diff": diff, "ok": flag.tolist() == [1.0] * 3 and diff < 1e-5}
    finally:
        dist.destroy_process_group()


def make_shards(root: Path) -> Path:
    """A small SUMO dataset prepared as shards (as tests/test_train.py makes it)."""
    subprocess.run(CLI + ["data", "synth", "--out", str(root / "sumo"), "--scenarios", "24", "--seed", "5",
                          "--segment-seconds", "9.1"], check=True, capture_output=True)
    subprocess.run(CLI + ["data", "prepare", str(root / "sumo"), "--preset", "womd", "--out", str(root / "shards"),
                          "--val-fraction", "0.25"], check=True, capture_output=True)
    return root / "shards"


TRAIN_ARGS = ["--layers", "2", "--width", "64", "--batch", "8", "--budget-flops", "1e15", "--max-steps", "40",
              "--peak-lr", "3e-3", "--min-lr", "3e-4", "--warmup-steps", "2", "--log-every", "1", "--eval-every",
              "20", "--checkpoint-every", "1000", "--device", "cuda", "--quiet"]


def _losses(run: Path) -> list[float]:
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["train_loss"] for r in lines if "train_loss" in r]


def resume_and_accumulation(shards: Path, root: Path) -> dict:
    """SIGUSR2 -> preempted exit with a checkpoint -> resume, against an uninterrupted run; and
    micro-batches of 2 against the batch of 8."""
    base = CLI + ["train", "--data", str(shards)] + TRAIN_ARGS
    reference, stopped, micro = root / "reference", root / "stopped", root / "micro"
    subprocess.run(base + ["--out", str(reference)], check=True, capture_output=True)
    proc = subprocess.Popen(base + ["--out", str(stopped)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if (stopped / "metrics.jsonl").exists() and len(_losses(stopped)) >= 15:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGUSR2)
    status = proc.wait()
    at_stop = len(_losses(stopped))
    resumed = subprocess.run(CLI + ["train", "--resume", str(stopped), "--quiet"], capture_output=True, text=True)
    subprocess.run(base + ["--out", str(micro), "--micro-batch", "2"], check=True, capture_output=True)
    ref, again, accumulated = _losses(reference), _losses(stopped), _losses(micro)
    resume_diff = max(abs(a - b) for a, b in zip(ref, again)) if len(ref) == len(again) else None
    micro_diff = max(abs(a - b) for a, b in zip(ref, accumulated)) if len(ref) == len(accumulated) else None
    return {
        "resume": {"exit_status_on_sigusr2": status, "preempted_status": 128 + signal.SIGUSR2,
                   "steps_before_stop": at_stop, "checkpoint_saved": RunPaths(stopped).checkpoint.exists(),
                   "resume_status": resumed.returncode, "resume_stderr_tail": resumed.stderr[-300:],
                   "losses_max_abs_diff": resume_diff,
                   "ok": status == 128 + signal.SIGUSR2 and resumed.returncode == 0 and resume_diff is not None
                   and resume_diff < 1e-3},
        "accumulation": {"micro_batch": 2, "batch": 8, "losses_max_abs_diff": micro_diff,
                         "ok": micro_diff is not None and micro_diff < 1e-3},
    }


def sampling(rollouts: int = 1024) -> dict:
    """R rollouts of one example at L8 d512 on the GPU, and the two nucleus paths on its probabilities."""
    import torch

    from motionscale.model.accounting import dummy_batch
    from motionscale.model.motionlm import MotionLM
    from motionscale.predict import sampling as sampler

    cfg = _paper_model_config(8, 512)
    torch.manual_seed(0)
    model = MotionLM(cfg).cuda().eval()
    scene, agents, _ = dummy_batch(cfg, 1, device="cuda")
    run = lambda: sampler.sample_rollouts(model, scene, agents, rollouts, generator=torch.Generator().manual_seed(0))  # noqa: E731
    seconds = _timed(run, 0.0)
    logits = torch.randn(rollouts * cfg.num_agents, cfg.vocab_size, device="cuda", generator=torch.Generator(
        device="cuda").manual_seed(1)) * 3
    probs = torch.softmax(logits, dim=-1)
    uniform = torch.rand(probs.shape[0], device="cuda", generator=torch.Generator(device="cuda").manual_seed(2))
    on_gpu = sampler._nucleus_token_torch(probs, 0.95, uniform).cpu().numpy()
    on_cpu = sampler._nucleus_token_cpu(probs.cpu().numpy(), 0.95, uniform.cpu().numpy())
    return {"rollouts": rollouts, "layers": 8, "width": 512, "seconds": seconds, "rollouts_per_s": rollouts / seconds,
            "nucleus_rows": int(probs.shape[0]), "nucleus_torch_vs_numpy_mismatches": int((on_gpu != on_cpu).sum()),
            "max_memory_gb": torch.cuda.max_memory_allocated() / 1e9}


def main(argv: list[str] | None = None) -> int:
    """Run the checks; print (and with ``--out`` write) the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="also write the JSON here")
    parser.add_argument("--batch", type=int, default=64, help="batch of the L8 d512 train step (64)")
    parser.add_argument("--seconds", type=float, default=3.0, help="timing window per measurement (3)")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile'd step")
    parser.add_argument("--no-data", action="store_true", help="skip the checks that need SUMO data")
    args = parser.parse_args(argv)
    import torch

    if not torch.cuda.is_available():
        result = {"cuda": False, "message": "gpu_check: no CUDA device here; nothing was measured"}
        print(json.dumps(result))
        return 0
    from motionscale.study.gpus import gpu_for_device_name

    name = torch.cuda.get_device_name(0)
    gpu = gpu_for_device_name(name)
    result: dict = {"cuda": True, "device": name, "capability": list(torch.cuda.get_device_capability(0)),
                    "memory_gb": torch.cuda.get_device_properties(0).total_memory / 1e9,
                    "table_type": gpu.name if gpu else None, "torch": torch.__version__,
                    "cuda_version": torch.version.cuda, "checks": {}}
    started = time.perf_counter()
    checks = [("train_step", lambda: train_step(args.batch, args.seconds, not args.no_compile, gpu)),
              ("nccl", nccl_step), ("sampling", sampling)]
    with tempfile.TemporaryDirectory() as tmp:
        if not args.no_data:
            checks.append(("resume_and_accumulation", lambda: resume_and_accumulation(make_shards(Path(tmp)),
                                                                                      Path(tmp))))
        for key, check in checks:
            began = time.perf_counter()
            try:
                result["checks"][key] = check()
            except Exception as exc:  # one failed check must not hide the others' numbers
                result["checks"][key] = {"error": f"{type(exc).__name__}: {exc}".splitlines()[0],
                                         "traceback": traceback.format_exc()[-1500:]}
            result["checks"][key]["check_s"] = time.perf_counter() - began
    result["total_s"] = time.perf_counter() - started
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
