"""``motionscale train``: one compute-budgeted training run (also under torchrun)."""

from __future__ import annotations

import argparse
import dataclasses
import json

from motionscale.train.config import TrainConfig

HELP = {
    "data": "prepared shard directory (motionscale data prepare)",
    "out": "run directory to create",
    "layers": "layers per stack L (n = m = L)",
    "width": "hidden width d",
    "heads": "attention heads (0: heads of size 64, see ModelConfig)",
    "latent_queries": "compress the scene to this many latent queries (0: off)",
    "budget_flops": "training compute budget C in FLOPs (C = 3 x forward FLOPs x examples)",
    "batch": "global batch size (split across ranks)",
    "seed": "random seed (model init, shuffling)",
    "peak_lr": "peak learning rate after warm-up",
    "min_lr": "learning rate at the last planned step",
    "warmup_steps": "warm-up steps before the cap (the report's 3000)",
    "warmup_cap": "cap the warm-up at this fraction of the reference steps (0: no cap)",
    "warmup_reference_steps": "steps the cap refers to: the shortest run of the study band (0: this run's own)",
    "weight_decay": "AdamW weight decay on matrices",
    "beta1": "AdamW beta1", "beta2": "AdamW beta2",
    "grad_clip": "clip the global gradient norm to this (0: off)",
    "eval_every": "steps between validation passes (0: 5 per run)",
    "eval_batches": "validation batches per pass (0: the whole split)",
    "checkpoint_every": "steps between checkpoints (0: 10 per run)",
    "checkpoint_every_s": "also checkpoint when this many seconds passed since the last one (0: off)",
    "log_every": "steps between metric lines",
    "num_workers": "DataLoader worker processes",
    "device": "auto, cpu or cuda",
    "precision": "auto (bf16 autocast on GPU, fp32 on CPU), fp32 or bf16",
    "compile": "torch.compile the model",
    "threads": "torch CPU threads (0: torch's default)",
    "max_steps": "stop after this many steps even if the budget allows more (0: no cap)",
}


def cmd_train(args: argparse.Namespace) -> int:
    """Plan the run from the budget, train, evaluate, checkpoint, and print the summary."""
    from motionscale.errors import ConfigError
    from motionscale.train.config import from_dict, load_config_file
    from motionscale.train.checkpoint import load_run_config
    from motionscale.train.trainer import train

    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
                 if getattr(args, f.name) is not None}
    if args.resume:
        if overrides or args.config:
            raise ConfigError("--resume continues a run with its saved config; give no other settings")
        config = load_run_config(args.resume).replace(out=args.resume)
    else:
        values = load_config_file(args.config) if args.config else {}
        config = from_dict({**values, **overrides}, source=args.config or "command line")
        if not config.data:
            raise ConfigError("train.data is required (--data SHARDS or data = ... in the config file)")
    summary = train(config, resume=bool(args.resume), progress=not args.quiet)
    if int(__import__("os").environ.get("RANK", "0")) == 0:
        print(json.dumps(summary, indent=2))
    return 0


def register(subparsers) -> None:
    """Add the ``train`` command."""
    parser = subparsers.add_parser(
        "train", help="train a model under a compute budget",
        description="Train one model under a FLOP budget: steps = budget / (3 x forward FLOPs per example) / "
                    "batch. Settings come from --config FILE (TOML or JSON), overridden by flags; the resolved "
                    "config, metrics (JSONL + TensorBoard), checkpoints and summary.json go to --out. Run under "
                    "`torchrun --nproc_per_node K` for data-parallel training.")
    parser.add_argument("--config", metavar="FILE", help="TOML or JSON file of settings")
    parser.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.type == "bool":
            parser.add_argument(flag, dest=f.name, action="store_const", const=True, default=None, help=HELP[f.name])
        else:
            kind = {"int": int, "float": float, "str": str}[f.type]
            parser.add_argument(flag, dest=f.name, type=kind, default=None, help=f"{HELP[f.name]} (default {f.default})")
    parser.set_defaults(func=cmd_train)
