"""``motionscale data synth`` and ``motionscale data stats``: the SUMO data engine on the command line."""

from __future__ import annotations

import argparse
import json


def cmd_synth(args: argparse.Namespace) -> int:
    """Generate (or complete) a sharded SUMO dataset of WOMD Scenario TFRecords."""
    from motionscale.synth.engine import MANIFEST_NAME, SynthConfig, generate_dataset

    config = SynthConfig(scenarios=args.scenarios, seed=args.seed, preset=args.preset,
                         segment_seconds=args.segment_seconds, shard_size=args.shard_size)
    manifest = generate_dataset(config, args.out, workers=args.workers, show_progress=not args.quiet)
    totals = manifest["totals"]
    print(f"wrote {totals['scenarios']} scenarios ({totals['agents']} tracks) in {config.num_shards} shard(s) "
          f"to {args.out}; {totals['failed_runs']} failed run(s) and {totals['rejected_scenes']} rejected "
          f"scene(s) replaced; manifest: {args.out}/{MANIFEST_NAME}")
    return 0


def cmd_stats(args: argparse.Namespace) -> int:
    """Print agent-type mix, speed percentiles and future-behaviour buckets of a dataset."""
    from motionscale.data.sources import read_scenes
    from motionscale.synth.stats import dataset_stats, format_stats

    future = None if args.future_steps <= 0 else args.future_steps
    stats = dataset_stats(read_scenes(args.paths, skip_corrupt=args.skip_corrupt), future_steps=future)
    print(json.dumps(stats, indent=2) if args.json else format_stats(stats))
    return 0


def register_data_commands(data_subparsers) -> None:
    """Add ``synth`` and ``stats`` to the ``motionscale data`` group (its ``add_subparsers()`` object)."""
    from motionscale.synth.presets import PRESETS

    synth = data_subparsers.add_parser(
        "synth", help="generate driving scenarios with the SUMO traffic simulator",
        description="Simulate traffic with SUMO (random road networks, cars, trucks, buses, bicycles and "
                    "pedestrians) and write N scenarios as sharded WOMD Scenario TFRecords "
                    "(OUT/synth.tfrecord-00000-of-000NN) plus OUT/manifest.json. The output depends only "
                    "on the settings and --seed; a re-run with the same settings completes missing shards.")
    synth.add_argument("--out", required=True, help="output folder")
    synth.add_argument("--scenarios", type=int, required=True, metavar="N", help="number of scenarios")
    synth.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    synth.add_argument("--workers", type=int, default=1, help="parallel simulation processes (default 1)")
    synth.add_argument("--segment-seconds", type=float, default=30.0,
                       help="scenario length in seconds at 10 Hz (default 30; 9.1 gives WOMD's 91 steps)")
    synth.add_argument("--preset", choices=PRESETS, default="city", help="network and traffic mix (default city)")
    synth.add_argument("--shard-size", type=int, default=32, help="scenarios per shard (default 32)")
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(func=cmd_synth)

    stats = data_subparsers.add_parser(
        "stats", help="agent-type mix, speeds and future-behaviour buckets of scenario files",
        description="Statistics of any scenario files: agent-type mix, speed percentiles per type, and the "
                    "share of tracks_to_predict in each WOMD mAP trajectory bucket.")
    stats.add_argument("paths", nargs="+", metavar="PATH",
                       help="scenario files, folders, globs or sharded names (any format read_scenes accepts)")
    stats.add_argument("--json", action="store_true", help="print JSON instead of tables")
    stats.add_argument("--future-steps", type=int, default=80,
                       help="steps after the current one that the behaviour buckets look at (default 80 = "
                            "WOMD's 8 s; 0 = to the end of each scenario)")
    stats.add_argument("--skip-corrupt", action="store_true", help="skip damaged records instead of failing")
    stats.set_defaults(func=cmd_stats)
