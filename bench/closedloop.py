"""Closed-loop speed: simulated seconds per wall second of a model planner at R = 128 rollouts,
replanning every 0.1 s, with the breakdown per replan. Prints one JSON object.

    python bench/closedloop.py [--planner RUN] [--data SCENES] [--scenario ID] [--seconds 3]
                               [--rollouts 128] [--replan-every 1] [--agents log|sumo] [--threads 1]

Without ``--planner`` the planner is an untrained L2 d64 model for one agent (M = 1) on the demo's
scene inputs (32 agents, 128 roadgraph segments, 8 signals: E = 169 scene tokens); the speed does
not depend on the weights. The scene is ``--scenario`` of ``--data``, default its first. Parts, in
milliseconds per replan: ``featurise`` (example builder on the simulated scene), ``encode`` (the
scene encoder, once per replan), ``sample`` (the KV-cached decode of the R rollouts, the encode
excluded), ``decode`` (tokens -> world), ``select`` (consensus selection) and, per simulated step,
``agents`` (the other agents' step: log playback or SUMO) and ``check`` (the collision test).
``cpu_seconds`` is the process's CPU time over the timed run: on a shared machine the wall time
also counts the waits for a core, the CPU time much less so.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch


def untrained_planner(width: int, layers: int):
    """``(model, example config)`` of an untrained one-agent planner at the demo's input sizes."""
    from motionscale.examples import preset
    from motionscale.model.config import ModelConfig
    from motionscale.model.inputs import modalities_for
    from motionscale.model.motionlm import MotionLM
    from motionscale.tokens.tokenizer import VerletTokenizer

    config = preset("womd", num_modeled_agents=1, max_agents=32, max_roadgraph_segments=128, max_traffic_lights=8)
    model_cfg = ModelConfig(vocab_size=VerletTokenizer(config.tokens).vocab_size, num_agents=1,
                            num_steps=config.future_steps, modalities=modalities_for(config), layers=layers, width=width)
    torch.manual_seed(0)
    return MotionLM(model_cfg).eval(), config


def main() -> None:
    """Run the benchmark and print its JSON."""
    from motionscale.closedloop.settings import SimSettings
    from motionscale.closedloop.simulator import LogAgents, ModelPlanner, Timer, run_scenario
    from motionscale.data.sources import read_scenes

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--planner", help="a run directory (default: an untrained L2 d64 M = 1 planner)")
    parser.add_argument("--data", default="/work/shared/data/womd/motion_data_one_scenario.tfrecord",
                        help="scenes; the first one is simulated unless --scenario names another")
    parser.add_argument("--scenario", help="the scenario id to simulate (default: the first scene of --data)")
    parser.add_argument("--agents", default="log", choices=("log", "sumo"),
                        help="the other agents: log playback or SUMO (default: log)")
    parser.add_argument("--seconds", type=float, default=3.0, help="simulated seconds timed (default: 3)")
    parser.add_argument("--rollouts", type=int, default=128, help="rollouts per replan (default: 128)")
    parser.add_argument("--replan-every", type=int, default=1, help="simulated steps per replan (default: 1)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.planner:
        from motionscale.train.checkpoint import load_run

        run = load_run(args.planner)
        model, config = run.model, run.examples
    else:
        model, config = untrained_planner(64, 2)
    timer = Timer()
    encode = model.encode

    def timed_encode(scene):
        with timer.part("encode"):
            return encode(scene)

    model.encode = timed_encode  # the sampler calls model.encode once per replan; time it apart
    planner = ModelPlanner(model, config, rollouts=args.rollouts, alpha=0.0, replan_every=args.replan_every,
                           timer=timer)
    if args.agents == "sumo":
        from motionscale.closedloop.sumo import SumoAgents, SynthIndex

        agents = SumoAgents(SynthIndex(args.data))
    else:
        agents = LogAgents()
    scene = next((s for s in read_scenes([args.data]) if args.scenario in (None, s.scenario_id)), None)
    if scene is None:
        parser.error(f"{args.data}: no scenario {args.scenario}")
    settings = SimSettings(agents=args.agents, seconds=args.seconds, rollouts=args.rollouts,
                           replan_every=args.replan_every)
    # Warm-up (first-call costs of torch and the featurisers), then the timed run.
    try:
        run_scenario(scene, planner, agents, SimSettings(seconds=0.3, rollouts=args.rollouts),
                     pad=config.future_span + 1)
        timer.seconds.clear()
        started, cpu_started = time.perf_counter(), time.process_time()
        outcome, world = run_scenario(scene, planner, agents, settings, pad=config.future_span + 1, timer=timer)
        wall, cpu = time.perf_counter() - started, time.process_time() - cpu_started
    finally:
        planner.close()
        agents.close()
    steps = outcome.steps
    replans = len(range(0, steps, args.replan_every))
    parts = dict(timer.seconds)
    parts["sample"] = parts.get("sample", 0.0) - parts.get("encode", 0.0)
    per_replan = {k: round(1000 * parts.get(k, 0.0) / max(replans, 1), 2)
                  for k in ("featurise", "encode", "sample", "decode", "select")}
    per_step = {k: round(1000 * parts.get(k, 0.0) / max(steps, 1), 2) for k in ("agents", "check")}
    print(json.dumps({
        "scenario": scene.scenario_id, "agents": args.agents, "simulated_seconds": round(steps / 10, 2),
        "end": outcome.end, "wall_seconds": round(wall, 3), "sim_seconds_per_wall_second": round(steps / 10 / wall, 3),
        "cpu_seconds": round(cpu, 3), "sim_seconds_per_cpu_second": round(steps / 10 / cpu, 3),
        "rollouts": args.rollouts, "replan_every": args.replan_every, "replans": replans,
        "model": {"layers": model.cfg.layers, "width": model.cfg.width, "agents": model.cfg.num_agents,
                  "scene_tokens": model.cfg.scene_tokens, "trained": bool(args.planner)},
        "threads": torch.get_num_threads(), "ms_per_replan": per_replan, "ms_per_step": per_step,
        "load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
    }, indent=2))


if __name__ == "__main__":
    main()
