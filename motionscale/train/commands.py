"""``motionscale train``: one compute-budgeted training run (also under torchrun)."""

from __future__ import annotations

import argparse

from motionscale.cliargs import add_settings_arguments
from motionscale.io import dumps
from motionscale.train.config import SECTIONS, TrainConfig

def cmd_train(args: argparse.Namespace) -> int:
    """Plan the run from the budget, train, evaluate, checkpoint, and print the summary."""
    from motionscale.errors import ConfigError
    from motionscale.settings import overrides as settings_overrides
    from motionscale.train.config import from_dict, load_config_file
    from motionscale.train.checkpoint import load_run_config
    from motionscale.train.runtime import is_main_process
    from motionscale.train.trainer import train

    overrides = settings_overrides(TrainConfig, vars(args))
    if args.resume:
        if overrides or args.config:
            raise ConfigError("--resume continues a run with its saved config; give no other settings")
        config = load_run_config(args.resume).replace(out=args.resume)
    else:
        values = {**(load_config_file(args.config) if args.config else {}), **overrides}
        if values.get("init"):
            from motionscale.train.finetune import finetune_settings

            values = finetune_settings(values["init"], values)
        config = from_dict(values, source=args.config or "command line")
        if not config.data:
            raise ConfigError("train.data is required (--data SHARDS or data = ... in the config file)")
    summary = train(config, resume=bool(args.resume), progress=not args.quiet)
    if is_main_process():
        print(dumps(summary))
    return 0


def register(subparsers) -> None:
    """Add the ``train`` command."""
    parser = subparsers.add_parser(
        "train", help="train a model under a compute budget",
        description="Train one model under a FLOP budget: steps = budget / (3 x forward FLOPs per example) / "
                    "batch. Settings come from --config FILE (TOML or JSON), overridden by flags; the resolved "
                    "config, metrics (JSONL + TensorBoard), checkpoints and summary.json go to --out. Run under "
                    "`torchrun --nproc_per_node K` for data-parallel training. --init RUN fine-tunes RUN's weights "
                    "into a route-conditioned planner on shards from `data prepare --planner` (model sizes and batch "
                    "from RUN, budget 1e12 FLOPs unless given).")
    parser.add_argument("--config", metavar="FILE", help="TOML or JSON file of settings")
    parser.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_settings_arguments(parser, TrainConfig, sections=SECTIONS)
    parser.set_defaults(func=cmd_train)
