"""Model step benchmark: training throughput and achieved FLOP/s vs the matmul peak, and cached vs
uncached rollout sampling. Prints one JSON object.

    python bench/model_step.py [--widths 64,128,256] [--layers 2,4] [--batch 8] [--rollouts 64,1024]
                               [--uncached-rollouts 64] [--threads 2] [--bf16]

FLOPs of a training step are the report's convention, 3 x the Appendix A forward formula x batch.
The peak is a large square fp32 (and bf16) matmul measured in the same process.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from motionscale.model import ModelConfig, MotionLM, token_loss
from motionscale.model.accounting import dummy_batch, forward_flops_formula
from motionscale.predict.sampling import SamplingConfig, sample_rollouts, top_p_sample


def _timed(fn, min_seconds: float, min_reps: int = 3) -> float:
    """Seconds per call of ``fn`` after one warm-up call."""
    fn()
    reps, start = 0, time.perf_counter()
    while reps < min_reps or time.perf_counter() - start < min_seconds:
        fn()
        reps += 1
    return (time.perf_counter() - start) / reps


def matmul_peak(dtype: torch.dtype, size: int = 2048) -> float:
    """FLOP/s of a square ``size`` matmul in ``dtype``."""
    a = torch.randn(size, size, dtype=dtype)
    b = torch.randn(size, size, dtype=dtype)
    seconds = _timed(lambda: torch.mm(a, b), 1.0)
    return 2 * size**3 / seconds


def train_step_rate(cfg: ModelConfig, batch: int, bf16: bool) -> dict:
    """Examples/s and FLOP/s of forward + backward + AdamW on a synthetic batch."""
    torch.manual_seed(0)
    model = MotionLM(cfg)
    opt = torch.optim.AdamW(model.parameter_groups(0.01), lr=1e-4)
    scene, agents, tokens = dummy_batch(cfg, batch)
    target_valid = torch.ones_like(tokens, dtype=torch.bool)

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = token_loss(model(scene, agents, tokens), tokens, target_valid)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    seconds = _timed(step, 2.0)
    flops = 3 * forward_flops_formula(cfg.layers, cfg.layers, cfg.width, cfg.scene_tokens, cfg.decoder_tokens) * batch
    return {"step_s": seconds, "examples_per_s": batch / seconds, "flops_per_s": flops / seconds}


@torch.no_grad()
def sample_uncached(model: MotionLM, scene, agents, rollouts: int, cfg: SamplingConfig, generator) -> torch.Tensor:
    """Reference sampler without a KV cache: a full forward over all steps for every new step."""
    expand = lambda x: x.repeat_interleave(rollouts, dim=0)
    scene_r = {k: (expand(f), expand(m)) for k, (f, m) in scene.items()}
    agents_r = agents.repeat(rollouts)
    steps = model.cfg.num_steps
    tokens = torch.zeros(agents_r.types.shape[0], model.cfg.num_agents, steps, dtype=torch.long)
    for t in range(steps):
        logits = model(scene_r, agents_r, tokens)[:, :, t]
        tokens[:, :, t] = top_p_sample(logits, cfg, generator)
    return tokens


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", default="64,128,256")
    parser.add_argument("--layers", default="2,4")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--rollouts", default="64,1024")
    parser.add_argument("--uncached-rollouts", default="64", help="rollout counts also timed without the cache")
    parser.add_argument("--sample-width", type=int, default=128)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--bf16", action="store_true", help="also time bf16 autocast")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    result: dict = {"benchmark": "model_step", "threads": args.threads, "batch": args.batch,
                    "flops_convention": "3 x Appendix A forward FLOPs x batch"}
    peak32 = matmul_peak(torch.float32)
    result["matmul_peak_fp32_gflops"] = peak32 / 1e9
    if args.bf16:
        result["matmul_peak_bf16_gflops"] = matmul_peak(torch.bfloat16) / 1e9
    rows = []
    for layers in map(int, args.layers.split(",")):
        for width in map(int, args.widths.split(",")):
            cfg = ModelConfig(layers=layers, width=width)
            row = {"layers": layers, "width": width, "E": cfg.scene_tokens, "D": cfg.decoder_tokens}
            fp32 = train_step_rate(cfg, args.batch, bf16=False)
            row.update({f"fp32_{k}": v for k, v in fp32.items()})
            row["fp32_fraction_of_peak"] = fp32["flops_per_s"] / peak32
            if args.bf16:
                bf16 = train_step_rate(cfg, args.batch, bf16=True)
                row.update({f"bf16_{k}": v for k, v in bf16.items()})
                row["bf16_speedup"] = fp32["step_s"] / bf16["step_s"]
            rows.append(row)
            print(json.dumps(row), flush=True, file=__import__("sys").stderr)
    result["train"] = rows

    cfg = ModelConfig(layers=2, width=args.sample_width)
    model = MotionLM(cfg).eval()
    scene, agents, _ = dummy_batch(cfg, 1)
    sampling = SamplingConfig()
    uncached = set(map(int, args.uncached_rollouts.split(","))) if args.uncached_rollouts else set()
    samples = []
    for rollouts in map(int, args.rollouts.split(",")):
        g = torch.Generator().manual_seed(0)
        start = time.perf_counter()
        sample_rollouts(model, scene, agents, rollouts, sampling, g)
        entry = {"rollouts": rollouts, "width": args.sample_width, "layers": 2,
                 "cached_s": time.perf_counter() - start}
        if rollouts in uncached:
            start = time.perf_counter()
            sample_uncached(model, scene, agents, rollouts, sampling, g)
            entry["uncached_s"] = time.perf_counter() - start
            entry["cache_speedup"] = entry["uncached_s"] / entry["cached_s"]
        samples.append(entry)
    result["sampling"] = samples
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
