"""Training-loop throughput vs the bare model step, in the same run. Prints one JSON object.

    python bench/train_throughput.py [--layers 2] [--width 64] [--batch 16] [--steps 60] [--threads 2]

Generates a small SUMO dataset and its shards in a temporary directory, then measures
1. the bare step: forward + backward + AdamW on one loader batch reused (no data loading), and
2. the whole loop of ``motionscale train`` (loading, host->device, logging, evaluation and
   checkpoint cadence as configured) from its metrics log, ignoring the first log window.
Achieved FLOP/s use the report's convention (3 x Appendix A forward FLOPs per example).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from motionscale.cli import main as cli
from motionscale.model.motionlm import MotionLM
from motionscale.shards import open_shards
from motionscale.shards.loader import ShardLoader
from motionscale.model.inputs import batch_loss_sums, model_config_for, modality_names, to_model_batch
from motionscale.train.config import TrainConfig
from motionscale.train.trainer import plan_run, train


def bare_step_rate(shards_dir: Path, config: TrainConfig, seconds: float = 5.0) -> float:
    """Examples/s of forward + backward + optimiser step on one batch already in memory."""
    shards = open_shards(shards_dir)
    example = shards.get(0)
    names = modality_names(example)
    model = MotionLM(model_config_for(example, vocab_size=shards.config.tokens.vocab_size, layers=config.layers,
                                      width=config.width))
    opt = torch.optim.AdamW(model.parameter_groups(0.01), lr=1e-4)
    raw = next(iter(ShardLoader(shards, "train", config.batch, seed=0)))
    batch = to_model_batch(raw, names)

    def step():
        sums = batch_loss_sums(model(batch.scene, batch.agents, batch.tokens), batch)
        loss = sums["all"][0] / sums["all"][1].clamp_min(1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    step()
    reps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds or reps < 3:
        step()
        reps += 1
    return reps * config.batch / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layers", type=int, default=2)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--scenarios", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        cli(["data", "synth", "--out", str(root / "sumo"), "--scenarios", str(args.scenarios), "--seed", "0",
             "--segment-seconds", "9.1"])
        cli(["data", "prepare", str(root / "sumo"), "--preset", "womd", "--out", str(root / "shards")])
        config = TrainConfig(data=str(root / "shards"), out=str(root / "run"), layers=args.layers, width=args.width,
                             batch=args.batch, budget_flops=1e18, max_steps=args.steps, log_every=5,
                             threads=args.threads)
        bare = bare_step_rate(root / "shards", config)
        summary = train(config, progress=False)
        windows = [json.loads(line) for line in (root / "run" / "metrics.jsonl").read_text().splitlines()]
        rates = [w["examples_per_s"] for w in windows if "examples_per_s" in w][1:]
        loop = statistics.median(rates)
        shards = open_shards(root / "shards")
        per_example = plan_run(config, model_config_for(shards.get(0), vocab_size=shards.config.tokens.vocab_size,
                                                        layers=args.layers, width=args.width)).train_flops_per_example
    print(json.dumps({
        "benchmark": "train_throughput", "layers": args.layers, "width": args.width, "batch": args.batch,
        "threads": args.threads, "train_flops_per_example": per_example,
        "bare_step_examples_per_s": bare, "bare_step_gflops": bare * per_example / 1e9,
        "loop_examples_per_s_median": loop, "loop_gflops": loop * per_example / 1e9,
        "loop_over_bare": loop / bare,
        "run_examples_per_s_incl_startup_eval_checkpoints": summary["examples_per_s"],
    }, indent=1))


if __name__ == "__main__":
    main()
