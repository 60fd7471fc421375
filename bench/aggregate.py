"""Rollout aggregation speed: examples/s of marginal and joint NMS + k-means at R = 64 and 1024,
with the incremental NMS (used above ``BATCHED_NMS_ENTRIES``) against the batched one in the same
run. Prints one JSON object.

    python bench/aggregate.py [--batch 8] [--agents 8] [--modes 6] [--seconds 3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import motionscale.predict.aggregate as agg


def rate(fn, examples: int, seconds: float) -> float:
    """Examples per second of ``fn`` (at least two calls)."""
    fn()
    start, calls = time.perf_counter(), 0
    while time.perf_counter() - start < seconds or calls < 2:
        fn()
        calls += 1
    return examples * calls / (time.perf_counter() - start)


def main() -> None:
    """Time both NMS paths through the whole aggregation; check they agree."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--agents", type=int, default=8)
    parser.add_argument("--modes", type=int, default=6)
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    for rollouts in (64, 1024):
        walks = rng.normal(0, 1.5, (args.batch, rollouts, args.agents, 16, 2)).cumsum(axis=3)
        for kind in ("marginal", "joint"):
            aggregation = agg.AggregationConfig(kind=kind)
            row = {"rollouts": rollouts, "aggregation": kind}
            picks = {}
            for name, limit in (("batched", 2**62), ("incremental", 0)):
                agg.BATCHED_NMS_ENTRIES = limit
                picks[name] = agg.aggregate(walks, None, args.modes, aggregation=aggregation)
                row[f"{name}_examples_per_s"] = rate(
                    lambda: agg.aggregate(walks, None, args.modes, aggregation=aggregation), args.batch, args.seconds)
            assert np.array_equal(picks["batched"].trajectories, picks["incremental"].trajectories)
            row["incremental_speedup"] = row["incremental_examples_per_s"] / row["batched_examples_per_s"]
            rows.append(row)
    print(json.dumps({"benchmark": "aggregate", "batch": args.batch, "agents": args.agents, "modes": args.modes,
                      "default_switch_entries": 2**21, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
