"""Evaluation benchmark: rollout sampling throughput of the default small model in the evaluate
path (memory-bounded rollout chunks, decoding to the world frame) and end-to-end examples/s of
the evaluation (reading and building included), against the constant-velocity baseline through the same loop. One JSON object.

    python bench/evaluate.py [--layers 2] [--width 64] [--rollouts 64,1024] [--threads 1]
                             [--memory-mb 1024] [--min-seconds 2]

Inputs are the real WOMD samples in tests/data/womd (womd preset, 3 examples); the model is
randomly initialised (throughput does not depend on the weights).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from motionscale.evaluate.evaluator import run_evaluation
from motionscale.examples import stack_arrays
from motionscale.predict.predictors import BaselinePredictor, ModelPredictor, rollout_bytes, rollout_chunks
from motionscale.evaluate.sources import open_eval_data
from motionscale.examples import preset
from motionscale.model import MotionLM
from motionscale.model.inputs import model_config_for

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "womd"


def _timed(fn, min_seconds: float) -> float:
    """Seconds per call of ``fn`` after one warm-up call (at least two timed calls)."""
    fn()
    reps, start = 0, time.perf_counter()
    while reps < 2 or time.perf_counter() - start < min_seconds:
        fn()
        reps += 1
    return (time.perf_counter() - start) / reps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layers", type=int, default=2)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--rollouts", default="64,1024")
    parser.add_argument("--threads", default="1")
    parser.add_argument("--memory-mb", type=float, default=1024.0)
    parser.add_argument("--min-seconds", type=float, default=2.0)
    args = parser.parse_args()

    config = preset("womd")
    data = open_eval_data([str(DATA)], config)
    items = list(data.items())
    arrays = stack_arrays(items)
    torch.manual_seed(0)
    example = {k: v[0] for k, v in arrays.items()}
    model = MotionLM(model_config_for(example, vocab_size=config.tokens.offsets_per_axis ** 2,
                                      layers=args.layers, width=args.width)).eval()
    row_bytes = rollout_bytes(model.cfg)
    first = {k: v[:1] for k, v in arrays.items()}  # sampling is timed on one example (scenario 637f20cafde22ff8)
    out: dict = {
        "model": {"layers": args.layers, "width": args.width, "scene_tokens": model.cfg.scene_tokens},
        "examples": len(items), "memory_mb": args.memory_mb, "rollout_row_bytes": row_bytes,
        "sampling": [], "end_to_end": [],
    }
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        for rollouts in (int(r) for r in args.rollouts.split(",")):
            predictor = ModelPredictor(model, config, rollouts=rollouts, seed=0, memory_mb=args.memory_mb)
            seconds = _timed(lambda: predictor.rollouts_world(first), args.min_seconds)
            out["sampling"].append({
                "threads": threads, "rollouts": rollouts,
                "chunks": rollout_chunks(1, rollouts, row_bytes, args.memory_mb * 2**20),
                "seconds": seconds, "rollouts_per_s": rollouts / seconds,
            })
        predictor = ModelPredictor(model, config, rollouts=64, seed=0, memory_mb=args.memory_mb)
        for name, pred in (("model_R64", predictor), ("constant_velocity", BaselinePredictor("constant-velocity", config))):
            seconds = _timed(lambda: run_evaluation(open_eval_data([str(DATA)], config).items(), pred, config=config,
                                                    batch_size=len(items)), args.min_seconds)
            out["end_to_end"].append({"threads": threads, "predictor": name, "seconds": seconds,
                                      "examples_per_s": len(items) / seconds})
    by = {(e["threads"], e["predictor"]): e["examples_per_s"] for e in out["end_to_end"]}
    out["model_vs_constant_velocity_examples_per_s"] = {
        str(t): by[(t, "model_R64")] / by[(t, "constant_velocity")] for t, _ in by if _ == "model_R64"}
    out["note"] = ("shared 2-core machine, noisy; end-to-end = reading the scenes, building the examples, sampling, "
                   "decoding, aggregation to 12 and 6 modes and both metric accumulators")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
