"""Examples built per second on one core (``womd`` preset, the real WOMD samples in tests/data).

Prints one JSON object: the build rate per CPU second (one process pinned to one core) and per
wall second, its ratio to the 500 examples/s goal, the CPU time per example of each stage
(featurisers, tokenized targets), and the rate at which the same scenes are parsed from their
TFRecords in this run, for scale. On a shared machine the numbers are noisy.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from motionscale.data.sources import read_scenes  # noqa: E402
from motionscale.examples import MODALITIES, Example, build_example, preset  # noqa: E402

GOAL_PER_S = 500.0
SAMPLES = [ROOT / "tests/data/womd/motion_data_one_scenario.tfrecord",
           ROOT / "tests/data/womd/womd_scenario_input.tfrecord",
           ROOT / "tests/data/womd/motion_data_one_example.tfrecord"]


def rate(fn, min_seconds: float) -> tuple[float, float]:
    """Calls of ``fn`` per wall second and per CPU second of this process, over at least
    ``min_seconds`` (best of three rounds; CPU time is less disturbed by other users)."""
    best_wall = best_cpu = 0.0
    for _ in range(3):
        calls, wall0, cpu0 = 0, time.perf_counter(), time.process_time()
        while (elapsed := time.perf_counter() - wall0) < min_seconds / 3:
            fn()
            calls += 1
        best_wall = max(best_wall, calls / elapsed)
        best_cpu = max(best_cpu, calls / max(time.process_time() - cpu0, 1e-9))
    return best_wall, best_cpu


def main() -> None:
    """Run the benchmark and print its JSON."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    config = preset("womd")
    scenes = list(read_scenes(SAMPLES))

    def build_all() -> None:
        for scene in scenes:
            result = build_example(scene, scene.current_index, config)
            assert isinstance(result, Example), result

    wall_rate, cpu_rate = rate(build_all, 6.0)
    examples_wall, examples_cpu = wall_rate * len(scenes), cpu_rate * len(scenes)
    parse_per_cpu_s = rate(lambda: sum(1 for _ in read_scenes(SAMPLES)), 3.0)[1] * len(scenes)

    # Stage breakdown: each featuriser on a prepared context with a fresh per-scene cache (as
    # in a one-window build), and the tokenized targets.
    from motionscale.examples import FrameContext
    from motionscale.examples.builder import _modeled_targets
    from motionscale.tokens import VerletTokenizer

    tokenizer = VerletTokenizer(config.tokens)
    stage_ms: dict[str, list[float]] = {}
    for scene in scenes:
        c = scene.current_index
        av = scene.tracks.state[scene.sdc_index, c]
        ctx = FrameContext(scene, config, c, np.arange(c - config.history_steps + 1, c + 1), av[0:3], float(av[6]),
                           np.arange(min(scene.num_tracks, config.max_agents)))

        def fresh(fn, ctx=ctx):
            def call():
                ctx.cache = {}
                fn(ctx)
            return call

        for name in config.modalities:
            stage_ms.setdefault(name, []).append(1e3 / rate(fresh(MODALITIES[name].featuriser), 0.6)[1])
        modeled = np.flatnonzero(scene.tracks.valid[:, c])[: config.num_modeled_agents]
        targets = functools.partial(_modeled_targets, modeled=modeled, tokenizer=tokenizer)
        stage_ms.setdefault("targets", []).append(1e3 / rate(fresh(targets), 0.6)[1])
    print(json.dumps({
        "benchmark": "build_examples",
        "preset": config.name,
        "scenes": [s.scenario_id for s in scenes],
        "examples_per_s_per_core": round(examples_cpu, 1),
        "examples_per_s_wall": round(examples_wall, 1),
        "goal_per_s": GOAL_PER_S,
        "ratio_to_goal": round(examples_cpu / GOAL_PER_S, 3),
        "ms_per_example": round(1e3 / examples_cpu, 3),
        "stage_ms": {k: round(float(np.mean(v)), 3) for k, v in stage_ms.items()},
        "scene_parse_per_s_per_core": round(parse_per_cpu_s, 1),
        "build_to_parse_ratio": round(examples_cpu / parse_per_cpu_s, 3),
        "note": "one process pinned to one core of a shared 2-core machine; per-core rates use CPU time; noisy",
    }))


if __name__ == "__main__":
    main()
