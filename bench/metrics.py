"""Benchmark: WOMD motion metrics throughput and memory, and rollout aggregation.

Synthetic but WOMD-shaped data: per scenario 64 ground-truth objects over 91 steps (10 Hz), 80 %
car-sized, placed at random in a ~150 m square (denser than real traffic, so the overlap test
does more work than on WOMD), moving at 0-15 m/s with gently turning headings, 5 % of the states
invalid; 8 predicted agents x 6 modes x 16 steps (2 Hz) made of the truth plus noise of growing
spread, with random scores. Prints one JSON object:

- ``metrics``: the time to evaluate ``--scenarios`` scenarios (default: the WOMD validation
  split's 44,097) fed in batches of ``--batch`` through ``MotionMetricsAccumulator``, one thread
  (BLAS is pinned below), cycling through a few pre-generated batches; as the baseline measured in
  the same run, scenarios/s when fed one scenario per call (the official op's ~325 scenarios/s on
  2 cores is quoted from the issue, not measured: TensorFlow is not installed); and the peak traced
  memory (tracemalloc, separate passes) of accumulating ``--memory-scenarios`` vs a quarter of
  them — bounded by a batch plus the mAP samples (7 bytes per trajectory and step), it barely
  grows with the set;
- ``aggregation``: examples/s of NMS + k-means for 1024 rollouts x 8 agents x 16 steps -> 6 modes.

Usage: ``.venv/bin/python bench/metrics.py [--scenarios 44097] [--batch 256]`` (about a minute).
On a shared machine the wall-clock numbers are noisy; ``cpu_seconds`` (the process's CPU time
for the same pass, one thread) depends much less on the other load, so compare that.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
import tracemalloc

# One core, as the goal is stated: BLAS threads (k-means' matmuls) must be pinned before numpy loads.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from motionscale.predict.aggregate import aggregate_rollouts  # noqa: E402
from motionscale.metrics import MotionMetricsAccumulator  # noqa: E402

WOMD_VALIDATION_SCENARIOS = 44_097
OBJECTS, AGENTS, MODES, FUTURE, STEPS = 64, 8, 6, 16, 91


def synthetic_batch(rng: np.random.Generator, batch: int) -> dict[str, np.ndarray]:
    """One batch of the official op's arrays (float32, as a model would emit them)."""
    t = (np.arange(STEPS) - 10) * 0.1
    start = rng.uniform(-75, 75, size=(batch, OBJECTS, 1, 2))
    speed = rng.uniform(0, 15, size=(batch, OBJECTS, 1))
    heading0 = rng.uniform(-np.pi, np.pi, size=(batch, OBJECTS, 1))
    yaw_rate = rng.normal(scale=0.1, size=(batch, OBJECTS, 1))
    heading = heading0 + yaw_rate * t
    # Euler-integrated motion: positions consistent with the headings and speeds.
    step = 0.1 * speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    xy = start + np.cumsum(step, axis=2) - np.cumsum(step, axis=2)[:, :, 10:11]
    size = np.where(rng.random((batch, OBJECTS, 1, 2)) < 0.8, [4.5, 2.0], [0.8, 0.8])
    velocity = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    gt = np.concatenate([xy, np.broadcast_to(size, xy.shape), heading[..., None], velocity], axis=-1)
    valid = rng.random((batch, OBJECTS, STEPS)) > 0.05
    truth = xy[:, :AGENTS, 15::5]  # [B, 8, 16, 2]
    spread = rng.uniform(0.2, 2.0, size=(batch, AGENTS, MODES, 1, 1)) * np.sqrt(np.arange(1, FUTURE + 1))[:, None]
    noise = rng.normal(size=(batch, AGENTS, MODES, FUTURE, 2)) * spread
    pred = truth[:, :, None] + noise  # [B, M=8, K=6, 16, 2]
    score = rng.dirichlet(np.ones(MODES), size=(batch, AGENTS))
    return {
        "prediction_trajectory": pred[:, :, :, None].astype(np.float32),
        "prediction_score": score.astype(np.float32),
        "ground_truth_trajectory": gt.astype(np.float32),
        "ground_truth_is_valid": valid,
        "prediction_ground_truth_indices": np.broadcast_to(np.arange(AGENTS)[None, :, None], (batch, AGENTS, 1)).copy(),
        "prediction_ground_truth_indices_mask": np.ones((batch, AGENTS, 1), bool),
        "object_type": np.where(rng.random((batch, OBJECTS)) < 0.8, 1, rng.integers(2, 4, (batch, OBJECTS))),
    }


def run_metrics(batches: list[dict[str, np.ndarray]], num_batches: int) -> tuple[float, float, dict]:
    """Wall and CPU seconds to accumulate ``num_batches`` batches (cycling through ``batches``) and
    compute the result, and the result."""
    accumulator = MotionMetricsAccumulator()
    start, start_cpu = time.perf_counter(), time.process_time()
    for i in range(num_batches):
        accumulator.update(**batches[i % len(batches)])
    result = accumulator.result()
    return time.perf_counter() - start, time.process_time() - start_cpu, result


def run_per_scenario(batch: dict[str, np.ndarray]) -> float:
    """Scenarios per second when the accumulator is fed one scenario at a time (the baseline)."""
    accumulator = MotionMetricsAccumulator()
    count = batch["prediction_trajectory"].shape[0]
    start = time.perf_counter()
    for i in range(count):
        accumulator.update(**{key: value[i:i + 1] for key, value in batch.items()})
    accumulator.result()
    return count / (time.perf_counter() - start)


def traced_peak(rng: np.random.Generator, num_batches: int, batch: int) -> int:
    """Peak traced bytes while accumulating ``num_batches`` batches one at a time (the batch being
    processed included; its generation, which a data loader would do, excluded)."""
    tracemalloc.start()
    accumulator = MotionMetricsAccumulator()
    peak = 0
    for _ in range(num_batches):
        arrays = synthetic_batch(rng, batch)
        tracemalloc.reset_peak()
        accumulator.update(**arrays)
        peak = max(peak, tracemalloc.get_traced_memory()[1])
        del arrays
    tracemalloc.reset_peak()
    accumulator.result()
    peak = max(peak, tracemalloc.get_traced_memory()[1])
    tracemalloc.stop()
    return peak


def run_aggregation(rng: np.random.Generator, examples: int, chunk: int) -> float:
    """Examples per second of aggregating 1024 rollouts per example into 6 modes."""
    base = np.cumsum(rng.normal(scale=1.5, size=(chunk, 4, AGENTS, FUTURE, 2)), axis=3)
    rollouts = base[:, rng.integers(0, 4, 1024)] + rng.normal(scale=0.5, size=(chunk, 1024, AGENTS, FUTURE, 2))
    rollouts = rollouts.astype(np.float32)
    start = time.perf_counter()
    done = 0
    while done < examples:
        aggregate_rollouts(rollouts, num_modes=6)
        done += chunk
    return done / (time.perf_counter() - start)


def main() -> None:
    """Run the benchmark and print the JSON report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=WOMD_VALIDATION_SCENARIOS)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--distinct-batches", type=int, default=8,
                        help="batches generated up front and cycled through (generation is not timed)")
    parser.add_argument("--memory-scenarios", type=int, default=4096)
    parser.add_argument("--aggregation-examples", type=int, default=64)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    num_batches = max(1, -(-args.scenarios // args.batch))
    batches = [synthetic_batch(rng, args.batch) for _ in range(min(args.distinct_batches, num_batches))]
    seconds, cpu_seconds, result = run_metrics(batches, num_batches)
    scenarios = num_batches * args.batch
    rate = scenarios / seconds
    per_scenario = run_per_scenario(batches[0])
    rss_after_metrics = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    del batches
    memory_batches = max(4, args.memory_scenarios // args.batch)
    peak_full = traced_peak(np.random.default_rng(1), memory_batches, args.batch)
    peak_quarter = traced_peak(np.random.default_rng(1), memory_batches // 4, args.batch)
    report = {
        "benchmark": "metrics",
        "cpu_count": os.cpu_count(),
        "metrics": {
            "scenarios": scenarios,
            "batch": args.batch,
            "seconds": round(seconds, 3),
            "cpu_seconds": round(cpu_seconds, 3),
            "scenarios_per_cpu_second": round(scenarios / cpu_seconds, 1),
            "scenarios_per_second": round(rate, 1),
            "womd_validation_seconds": round(WOMD_VALIDATION_SCENARIOS / rate, 1),
            "goal_seconds": 30,
            "per_scenario_calls_scenarios_per_second": round(per_scenario, 1),
            "ratio_batched_to_per_scenario_calls": round(rate / per_scenario, 2),
            "ratio_to_official_op_quoted": round(rate / 325.0, 2),
            "peak_traced_mb": {
                f"{memory_batches * args.batch}_scenarios": round(peak_full / 2**20, 1),
                f"{memory_batches // 4 * args.batch}_scenarios": round(peak_quarter / 2**20, 1),
            },
            "max_rss_mb_incl_pregenerated_batches": round(rss_after_metrics, 1),
            "vehicle_8s_map": round(result["mean_average_precision"][2], 4),
        },
        "aggregation": {
            "rollouts": 1024,
            "agents": AGENTS,
            "modes": 6,
            "examples_per_second": round(run_aggregation(np.random.default_rng(2), args.aggregation_examples, 8), 2),
        },
        "note": "2 shared cores: numbers are noisy; the official op's ~325 scenarios/s on 2 cores is from the issue",
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
