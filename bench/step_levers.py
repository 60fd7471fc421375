"""Where a CPU study run's step time goes, lever by lever, at the study's own shapes. Prints one JSON object.

    python bench/step_levers.py [--widths 6,16,28] [--batch 16] [--rounds 3] [--shards DIR] [--compile]

Every lever is timed against its baseline in the same process, alternately (A B A B ...), and
each figure is the minimum over ``--rounds`` rounds, so a ratio holds while a shared machine's
speed drifts. The shapes are the cpu-mini preset's (one layer, widths 6-28, E = 169 scene tokens,
batch 16, one thread per run); the model's inputs are synthetic (``dummy_batch``), the shard
gather reads a real prepared folder when ``--shards`` is given (else a fresh tiny SUMO one).

Levers (``levers`` in the JSON, each with ``baseline_ms``, ``lever_ms`` and ``speedup``):

- ``optimizer``: AdamW fused into one kernel (``train.step.adamw``) vs torch's per-tensor loop;
- ``clip_foreach``: gradient clipping with one multi-tensor norm vs a norm per tensor;
- ``shard_gather``: a batch gathered from plain ndarray views of the mapped shards vs np.memmap views;
- ``process_start``: a study run's process start-up (interpreter, torch, the optimiser's lazy
  import of torch._dynamo) that a served worker pays once per slot instead of once per run;
- ``batch_stacking``: per-example cost of one batch 4x as large (the best a run-stacking trainer
  could do) vs the study's batch: how much of the step is per-call overhead;
- ``math_attention``: ``scaled_dot_product_attention``'s math kernel vs the flash kernel;
- ``two_threads``: the step on 2 threads vs 1 (``speedup`` per core is ``speedup / 2``);
- ``fewer_scene_tokens``: the step with gpu-quick's scene inputs (E = 85) vs cpu-mini's (E = 169),
  with its FLOP/s: not a trainer lever but the spec's choice of inputs;
- ``compile`` (with ``--compile``): ``torch.compile`` of the model, with its compile seconds.
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from motionscale.model import MotionLM, token_loss
from motionscale.model.accounting import dummy_batch, forward_flops_formula
from motionscale.model.config import ModelConfig
from motionscale.train.step import adamw

STUDY_SCENE = {"max_agents": 32, "max_roadgraph_segments": 128, "max_traffic_lights": 8}
"""The cpu-mini preset's scene inputs (E = 169 tokens)."""


def study_model(width: int, preset: str = "cpu-mini") -> ModelConfig:
    """A one-layer model of ``width`` with the scene inputs of the study preset ``preset``."""
    from motionscale.study.plan import model_config, study_example_config
    from motionscale.study.spec import preset_spec

    return model_config(study_example_config(preset_spec(preset)), 1, width, 0)


def alternate(fns: dict[str, callable], rounds: int, reps: int) -> dict[str, float]:
    """Milliseconds per call of each of ``fns``, the minimum over ``rounds`` rounds of ``reps`` calls,
    the functions taking turns within each round."""
    best = {name: float("inf") for name in fns}
    for fn in fns.values():
        fn()  # warm-up
    for _ in range(rounds):
        for name, fn in fns.items():
            start = time.perf_counter()
            for _ in range(reps):
                fn()
            best[name] = min(best[name], (time.perf_counter() - start) / reps * 1e3)
    return best


def _lever(baseline: float, lever: float, **extra) -> dict:
    return {"baseline_ms": baseline, "lever_ms": lever, "speedup": baseline / lever, **extra}


def training_step(cfg: ModelConfig, batch: int, *, fused: bool = True, clip_foreach: bool = True,
                  compiled: bool = False):
    """One optimiser step as the trainer takes it (loss, backward, clipping, AdamW), as a function."""
    torch.manual_seed(0)
    model = MotionLM(cfg)
    net = torch.compile(model) if compiled else model
    optimizer = adamw(model, lr=1e-4, weight_decay=0.01) if fused else torch.optim.AdamW(
        model.parameter_groups(0.01), lr=1e-4, betas=(0.9, 0.95))
    scene, agents, tokens = dummy_batch(cfg, batch)
    valid = torch.ones_like(tokens, dtype=torch.bool)

    def step():
        optimizer.zero_grad(set_to_none=True)
        token_loss(net(scene, agents, tokens), tokens, valid).backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0, foreach=clip_foreach)
        optimizer.step()

    return step


def step_levers(width: int, batch: int, rounds: int, compile_too: bool) -> dict:
    """The model-step levers at one width."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    cfg = study_model(width)
    flops = 3 * forward_flops_formula(1, 1, width, cfg.scene_tokens, cfg.decoder_tokens) * batch
    before = training_step(cfg, batch, fused=False, clip_foreach=False)
    after = training_step(cfg, batch)
    times = alternate({"before": before, "after": after}, rounds, 10)
    out = {"width": width, "scene_tokens": cfg.scene_tokens, "batch": batch,
           "step_ms_before": times["before"], "step_ms_after": times["after"],
           "step_gflops_after": flops / times["after"] / 1e6}
    only_fused = training_step(cfg, batch, clip_foreach=False)
    t = alternate({"loop": training_step(cfg, batch, fused=False, clip_foreach=False), "fused": only_fused}, rounds, 10)
    levers = {"optimizer": _lever(t["loop"], t["fused"])}
    t = alternate({"per_tensor": only_fused, "foreach": after}, rounds, 10)
    levers["clip_foreach"] = _lever(t["per_tensor"], t["foreach"])
    big = training_step(cfg, 4 * batch)
    t = alternate({"study": after, "four_times": big}, rounds, 5)
    levers["batch_stacking"] = _lever(t["study"], t["four_times"] / 4, note="per study batch, at 4x the batch")

    def math_step():
        with sdpa_kernel(SDPBackend.MATH):
            after()
    t = alternate({"flash": after, "math": math_step}, rounds, 10)
    levers["math_attention"] = _lever(t["flash"], t["math"])

    def threaded(n):
        def run():
            torch.set_num_threads(n)
            after()
        return run
    t = alternate({"one": threaded(1), "two": threaded(2)}, rounds, 10)
    torch.set_num_threads(1)
    levers["two_threads"] = _lever(t["one"], t["two"], per_core_speedup=t["one"] / t["two"] / 2)
    small = study_model(width, "gpu-quick")
    t = alternate({"study": after, "fewer_tokens": training_step(small, batch)}, rounds, 10)
    small_flops = 3 * forward_flops_formula(1, 1, width, small.scene_tokens, small.decoder_tokens) * batch
    levers["fewer_scene_tokens"] = _lever(t["study"], t["fewer_tokens"], scene_tokens=small.scene_tokens,
                                          gflops=small_flops / t["fewer_tokens"] / 1e6,
                                          note="gpu-quick's scene inputs: the step per example, a spec choice")
    if compile_too:
        started = time.perf_counter()
        compiled = training_step(cfg, batch, compiled=True)
        compiled()
        compile_s = time.perf_counter() - started
        t = alternate({"eager": after, "compiled": compiled}, rounds, 10)
        levers["compile"] = _lever(t["eager"], t["compiled"], compile_s=compile_s)
    out["levers"] = levers
    return out


def gather_lever(shards: Path, batch: int, rounds: int) -> dict:
    """A shuffled batch's gather from the mapped shards: ndarray views (now) vs np.memmap views."""
    from motionscale.shards import open_shards
    from motionscale.shards.store import MAX_OPEN_SHARDS

    views = open_shards(shards)
    mapped = open_shards(shards)
    if len(mapped.shard_files) > MAX_OPEN_SHARDS:  # a shard evicted and reopened would be a view again
        raise SystemExit(f"{shards}: more than {MAX_OPEN_SHARDS} shard files; give a smaller folder")
    for i, path in enumerate(mapped.shard_files):
        mapped._open[i] = np.load(path, mmap_mode="r")  # the store before ndarray views
    rng = np.random.default_rng(0)
    train = views.split("train")
    batches = [np.sort(rng.choice(train, batch, replace=False)) for _ in range(64)]

    def gather(store):
        order = itertools.cycle(batches)
        return lambda: store.gather(next(order))
    t = alternate({"memmap": gather(mapped), "ndarray": gather(views)}, rounds, 50)
    return _lever(t["memmap"], t["ndarray"], shards=str(shards), shard_files=len(views.shard_files))


def process_start_lever(rounds: int) -> dict:
    """Seconds a fresh worker process spends before a run can start: interpreter, torch, the
    trainer's imports and the first AdamW (which imports torch._dynamo)."""
    code = ("import time; t = time.perf_counter(); import torch; from motionscale.train import trainer; "
            "from motionscale.evaluate import run; "
            "torch.optim.AdamW(torch.nn.Linear(2, 2).parameters(), fused=True); print(time.perf_counter() - t)")
    inside, whole = [], []
    for _ in range(rounds):
        started = time.perf_counter()
        result = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
        whole.append(time.perf_counter() - started)
        inside.append(float(result.stdout.strip()))
    return {"fresh_process_s": min(whole), "imports_s": min(inside), "served_worker_s": 0.0,
            "note": "paid once per run by a fresh worker, once per slot by a served one"}


def main() -> None:
    """Measure every lever and print the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", default="6,16,28", help="model widths, comma separated (one layer each)")
    parser.add_argument("--batch", type=int, default=16, help="examples per step (the cpu-mini preset's 16)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds; each figure is their minimum")
    parser.add_argument("--shards", type=Path, help="a prepared shards folder for the gather lever")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile (minutes per width)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    result = {"benchmark": "step_levers", "threads": 1, "torch": torch.__version__,
              "flops_convention": "3 x Appendix A forward FLOPs x batch",
              "steps": [step_levers(w, args.batch, args.rounds, args.compile) for w in map(int, args.widths.split(","))]}
    if args.shards is None:
        with tempfile.TemporaryDirectory() as tmp:
            result["shard_gather"] = gather_lever(_tiny_shards(Path(tmp)), args.batch, args.rounds)
    else:
        result["shard_gather"] = gather_lever(args.shards, args.batch, args.rounds)
    result["process_start"] = process_start_lever(args.rounds)
    print(json.dumps(result, indent=1))


def _tiny_shards(root: Path) -> Path:
    """SUMO scenes prepared with the cpu-mini scene inputs, many small shards (as a study's)."""
    from motionscale.shards import PrepareSettings, prepare
    from motionscale.synth.engine import SynthConfig, generate_dataset

    generate_dataset(SynthConfig(scenarios=24, segment_seconds=20.0, seed=0), root / "sumo", show_progress=False)
    prepare(PrepareSettings(sources=(str(root / "sumo"),), preset="womd", examples_per_shard=64, **STUDY_SCENE),
            root / "shards")
    return root / "shards"


if __name__ == "__main__":
    main()
