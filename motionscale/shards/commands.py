"""``motionscale data prepare``: scenario files -> a prepared shard directory of training examples."""

from __future__ import annotations

import argparse
import json
import sys


def cmd_prepare(args: argparse.Namespace) -> int:
    """Build the examples of every scene in the sources into shards, then print the counts."""
    from motionscale.examples import preset
    from motionscale.shards.prepare import prepare_shards

    overrides = {name: getattr(args, name) for name in ("window_stride_s", "max_agents", "max_roadgraph_segments",
                                                        "max_traffic_lights") if getattr(args, name) is not None}
    config = preset(args.preset, **overrides)
    manifest = prepare_shards(args.sources, config.planner() if args.planner else config, args.out, workers=args.workers,
                              val_fraction=args.val_fraction, examples_per_shard=args.examples_per_shard,
                              skip_corrupt=args.skip_corrupt, progress=not args.no_progress)
    counts = manifest["counts"]
    summary = {"out": args.out, "config_hash": manifest["config_hash"], "examples": counts["examples"],
               "train": counts["train"], "validation": counts["validation"], "scenes_read": counts["scenes_read"],
               "shards": len(manifest["shards"]), "miles": counts["miles"], "skipped": manifest["skipped"]}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        skipped = ", ".join(f"{k} {v}" for k, v in manifest["skipped"].items()) or "none"
        print(f"wrote {counts['examples']} examples ({counts['train']} train, {counts['validation']} validation) "
              f"from {counts['scenes_read']} scenes in {len(manifest['shards'])} shards to {args.out} "
              f"(config {manifest['config_hash']}); skipped: {skipped}")
        train_miles = counts["miles"]["train"]
        print(f"miles of the modeled targets in train: {train_miles['demonstrated']:.4g} demonstrated (AV) + "
              f"{train_miles['observed']:.4g} observed = {train_miles['total']:.4g}")
    if manifest["skipped"].get("corrupt_record"):
        print(f"motionscale: skipped {manifest['skipped']['corrupt_record']} corrupt record(s); "
              f"details in {args.out}/manifest.json", file=sys.stderr)
    return 0


def register_data_commands(data_subparsers) -> None:
    """Add ``prepare`` to the ``motionscale data`` group (``data_subparsers``: its add_subparsers object)."""
    prepare = data_subparsers.add_parser(
        "prepare", help="build training examples into memory-mapped shards",
        description="Build training examples (scene context + target motion tokens) from scenario files of "
                    "any source into a sharded, memory-mappable directory with an index and a manifest. "
                    "Re-running with the same arguments completes an interrupted run.")
    prepare.add_argument("sources", nargs="+", metavar="SRC",
                         help="scenario files: WOMD Scenario or tf.Example TFRecords (globs, folders, sharded "
                              "names), Argoverse 2 scenario parquet files or folders")
    prepare.add_argument("--preset", required=True, metavar="NAME",
                         help="example config preset: womd (1.1 s history, 8 s future) or paper (5 s, 11 s, sliding windows)")
    prepare.add_argument("--out", required=True, metavar="DIR", help="output directory (created; resumed if present)")
    prepare.add_argument("--window-stride", dest="window_stride_s", type=float, metavar="S",
                         help="slide the current step over each scene every S seconds (default: the preset's; "
                              "womd takes one example at each scene's current step)")
    prepare.add_argument("--max-agents", type=int, metavar="N", help="context agents S_a (default: the preset's, 64)")
    prepare.add_argument("--max-roadgraph-segments", type=int, metavar="N",
                         help="roadgraph segments S_r nearest the AV (default: the preset's, 512)")
    prepare.add_argument("--max-traffic-lights", type=int, metavar="N",
                         help="signal-controlled lanes S_tls (default: the preset's, 16)")
    prepare.add_argument("--planner", action="store_true",
                         help="examples of the route-conditioned planner (train --init): the route input added, the "
                              "AV the only modeled agent (docs/examples.md#route)")
    prepare.add_argument("--workers", type=int, default=1, metavar="W",
                         help="worker processes, each taking whole source files (default 1; output does not depend on it)")
    prepare.add_argument("--val-fraction", type=float, default=0.1, metavar="F",
                         help="share of scenarios (by hash of scenario id) put in the validation split (default 0.1)")
    prepare.add_argument("--examples-per-shard", type=int, default=1000, metavar="N",
                         help="largest number of examples per shard file (default 1000)")
    prepare.add_argument("--skip-corrupt", action="store_true",
                         help="skip damaged or unparsable records and count them instead of stopping")
    prepare.add_argument("--json", action="store_true", help="print the summary as JSON")
    prepare.add_argument("--no-progress", action="store_true", help="no progress bar")
    prepare.set_defaults(func=cmd_prepare)
