"""``motionscale data synth`` and ``motionscale data stats``: the SUMO data engine on the command line."""

from __future__ import annotations

import argparse
import json

from motionscale.io import dumps


def cmd_synth(args: argparse.Namespace) -> int:
    """Generate (or complete) a sharded SUMO dataset of WOMD Scenario TFRecords."""
    from motionscale.settings import overrides
    from motionscale.synth.engine import SynthConfig, generate_dataset
    from motionscale.synth.presets import parse_av_drivers, parse_lever

    levers = tuple(sorted(parse_lever(text) for text in args.set or ()))
    driver = parse_av_drivers(args.av_driver or ())
    given = {k: v for k, v in vars(args).items() if k != "av_driver"}  # parsed above, as NAME=VALUE pairs
    config = SynthConfig(**overrides(SynthConfig, given), levers=levers, av_driver=driver)
    print(generate_dataset(config, args.out, workers=args.workers, show_progress=not args.quiet).describe())
    return 0


def _load_stats(path: str, args: argparse.Namespace) -> dict:
    """Statistics of one dataset: computed from its scenario files, or read from a ``stats --json`` file."""
    from motionscale.data.sources import read_scenes
    from motionscale.errors import DataError
    from motionscale.synth.stats import dataset_stats

    if path.endswith(".json"):
        try:
            stats = json.loads(open(path).read())
        except (OSError, ValueError) as exc:
            raise DataError(f"cannot read statistics ({exc})", path=path) from None
        for field in ("scenarios", "agent_types", "speed_mps", "tracks_to_predict"):
            if not isinstance(stats, dict) or field not in stats:
                raise DataError(f"not a 'motionscale data stats --json' file: field {field!r} missing", path=path)
        return stats
    future = None if args.future_steps <= 0 else args.future_steps
    return dataset_stats(read_scenes([path], skip_corrupt=args.skip_corrupt), future_steps=future)


def cmd_stats(args: argparse.Namespace) -> int:
    """Print agent-type mix, speed percentiles and future-behaviour buckets of a dataset, or compare two."""
    from motionscale.data.sources import read_scenes
    from motionscale.errors import ConfigError
    from motionscale.synth.stats import compare_stats, dataset_stats, format_comparison, format_stats

    if args.compare:
        if len(args.paths) != 2:
            raise ConfigError(f"--compare takes exactly two datasets A B, got {len(args.paths)} path(s)")
        a, b = (_load_stats(path, args) for path in args.paths)
        if args.json:
            print(dumps({"a": a, "b": b, "distances": compare_stats(a, b)}))
        else:
            print(format_comparison(a, b, (args.paths[0], args.paths[1])))
        return 0
    future = None if args.future_steps <= 0 else args.future_steps
    stats = dataset_stats(read_scenes(args.paths, skip_corrupt=args.skip_corrupt), future_steps=future)
    print(dumps(stats) if args.json else format_stats(stats))
    return 0


def register_data_commands(data_subparsers) -> None:
    """Add ``synth`` and ``stats`` to the ``motionscale data`` group (its ``add_subparsers()`` object)."""
    import dataclasses

    from motionscale.cliargs import add_settings_arguments
    from motionscale.settings import help_of
    from motionscale.synth.engine import SynthConfig
    from motionscale.synth.presets import AV_DRIVER_LIMITS, lever_names

    fields = {f.name: f for f in dataclasses.fields(SynthConfig)}

    synth = data_subparsers.add_parser(
        "synth", help="generate driving scenarios with the SUMO traffic simulator",
        description="Simulate traffic with SUMO (random road networks, cars, trucks, buses, bicycles and "
                    "pedestrians) and write N scenarios as sharded WOMD Scenario TFRecords "
                    "(OUT/synth.tfrecord-00000-of-000NN) plus OUT/manifest.json. The output depends only "
                    "on the settings and --seed; a re-run with the same settings completes missing shards.")
    synth.add_argument("--out", required=True, help="output folder")
    synth.add_argument("--scenarios", type=int, required=True, metavar="N", help=help_of(fields["scenarios"]))
    synth.add_argument("--workers", type=int, default=1, help="parallel simulation processes (default 1)")
    synth.add_argument("--set", action="append", metavar="LEVER=VALUE",
                       help="override one lever of the urban preset (repeatable; ranges as LOW,HIGH), e.g. "
                            "--set curvature=0.1 --set parking_occupancy=0.2,0.5. Levers: " + ", ".join(lever_names()))
    synth.add_argument("--av-driver", action="append", metavar="NAME=VALUE",
                       help="a driver setting of the AV fleet (repeatable; needs --av-fleet-share > 0), e.g. "
                            "--av-driver speed_factor=0.8 --av-driver tau=2: the AV then drives unlike the agents "
                            "it observes. Settings: " + ", ".join(AV_DRIVER_LIMITS))
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    add_settings_arguments(synth, SynthConfig, skip=("scenarios", "levers", "av_driver"))
    synth.set_defaults(func=cmd_synth)

    stats = data_subparsers.add_parser(
        "stats", help="agent-type mix, speeds and future-behaviour buckets of scenario files",
        description="Statistics of any scenario files: agent-type mix, speed percentiles per type, and the "
                    "share of tracks_to_predict in each WOMD mAP trajectory bucket. With --compare A B: the two "
                    "datasets side by side and their distances (agent-type mix in points, total-variation "
                    "distance of the 8 buckets, relative difference of vehicle speed quantiles; B is the "
                    "reference). A or B may also be a file saved from 'data stats --json'.")
    stats.add_argument("paths", nargs="+", metavar="PATH",
                       help="scenario files, folders, globs or sharded names (any format read_scenes accepts)")
    stats.add_argument("--json", action="store_true", help="print JSON instead of tables")
    stats.add_argument("--future-steps", type=int, default=80,
                       help="steps after the current one that the behaviour buckets look at (default 80 = "
                            "WOMD's 8 s; 0 = to the end of each scenario)")
    stats.add_argument("--skip-corrupt", action="store_true", help="skip damaged records instead of failing")
    stats.add_argument("--compare", action="store_true",
                       help="treat the two PATHs as datasets A and B and print them side by side with distances")
    stats.set_defaults(func=cmd_stats)
