"""``motionscale model ...``: sizes, parameters and FLOPs of a model configuration."""

from __future__ import annotations

import argparse

from motionscale.io import dumps


def _config_from_args(args: argparse.Namespace):
    from motionscale.errors import ConfigError
    from motionscale.model.config import ModalitySpec, ModelConfig

    from motionscale.examples.config import preset
    from motionscale.model.inputs import modalities_for

    if args.agents < 1:
        raise ConfigError(f"--agents must be a positive integer, got {args.agents}")
    overrides = {"modalities": modalities_for(preset(args.preset))}
    if args.scene_tokens is not None:
        if args.scene_tokens < args.agents + 1:
            raise ConfigError(f"--scene-tokens must be at least --agents + 1 = {args.agents + 1} "
                              "(one token per modeled agent and the global token)")
        overrides["modalities"] = {"agents": ModalitySpec(feature_dim=16, num_elements=args.scene_tokens - 1)}
    if args.decoder_tokens is not None:
        if args.decoder_tokens < 1 or args.decoder_tokens % args.agents:
            raise ConfigError(f"--decoder-tokens {args.decoder_tokens} must be a positive multiple of --agents {args.agents}")
        overrides["num_steps"] = args.decoder_tokens // args.agents
    elif args.preset == "paper" and args.decoder_tokens is None:
        overrides["num_steps"] = preset("paper").future_steps
    return ModelConfig(layers=args.layers, width=args.width, heads=args.heads, num_agents=args.agents,
                       latent_queries=args.latent_queries, scene_encoding=args.scene_encoding.replace("-", "_"),
                       **overrides)


def cmd_info(args: argparse.Namespace) -> int:
    """Print parameters (formula and counted) and FLOPs (formula and measured) of a size."""
    from motionscale.model.accounting import model_info

    info = model_info(_config_from_args(args), measure=not args.no_measure)
    if args.json:
        print(dumps(info))
        return 0
    rows = [
        ("layers per stack (n = m)", info["layers"]), ("width d", info["width"]), ("heads", info["heads"]),
        ("scene encoding", info["scene_encoding"]),
        ("scene tokens E", f"{info['scene_tokens']}  ("
         + " + ".join(f"{n} {k}" for k, n in info["scene_tokens_by_input"].items()) + ")"),
        ("decoder tokens D = M x T", info["decoder_tokens"]),
        ("non-embedding params, (12n+16m) d^2", f"{info['params_formula']:,}"),
        ("non-embedding params, counted", f"{info['params_counted_non_embedding']:,}"),
        ("LayerNorm params", f"{info['params_norms']:,}"),
        ("embeddings, input projections, head", f"{info['params_embeddings_projections_head']:,}"),
        ("total params", f"{info['params_total']:,}"),
        ("forward FLOPs / example, formula", f"{info['forward_flops_formula']:.4e}"),
        ("  share in attention products", f"{info['attention_flops_share']:.1%}"),
    ]
    if "forward_flops_measured" in info:
        rows += [("forward FLOPs / example, measured", f"{info['forward_flops_measured']:.4e}"
                  f"  ({info['forward_flops_relative_difference']:+.2%})"),
                 ("  incl. projections and head", f"{info['forward_flops_measured_total']:.4e}")]
    rows += [("training FLOPs / example (3 x forward)", f"{info['train_flops_per_example']:.4e}"),
             ("sampling FLOPs / rollout (KV cache)", f"{info['sample_flops_per_rollout']:.4e}")]
    width = max(len(k) for k, _ in rows)
    print("\n".join(f"{k:<{width}}  {v}" for k, v in rows))
    return 0


def register(subparsers) -> None:
    """Add the ``model`` command group."""
    from motionscale.model.config import MAX_LAYERS, MAX_TOKENS, MAX_WIDTH

    model = subparsers.add_parser("model", help="model sizes, parameters and FLOPs",
                                  description="Inspect model configurations.")
    group = model.add_subparsers(dest="model_command", required=True, metavar="SUBCOMMAND")
    info = group.add_parser(
        "info", help="parameters and FLOPs of one size",
        description="Non-embedding parameters by the report's formula (12n+16m)d^2 and counted module by "
                    "module from the configuration, forward FLOPs per example by the Appendix A formula and "
                    "measured with torch.utils.flop_counter on torch's meta device (attention products "
                    "analytic), training FLOPs per example (3 x forward) and sampling FLOPs per KV-cached "
                    "rollout. Nothing is allocated for the weights, so any accepted size is counted (up to "
                    f"{MAX_LAYERS} layers, width {MAX_WIDTH}, {MAX_TOKENS} scene or decoder tokens).")
    info.add_argument("--layers", type=int, required=True, metavar="L", help="layers per stack (n = m = L)")
    info.add_argument("--width", type=int, required=True, metavar="D", help="hidden width d")
    info.add_argument("--heads", type=int, default=0, help="attention heads (default: heads of size 64, see ModelConfig)")
    info.add_argument("--agents", type=int, default=8, metavar="M", help="modeled agents (default 8)")
    info.add_argument("--preset", choices=("womd", "paper"), default="womd",
                      help="scene inputs and horizon of this example preset (default womd: E = 593; paper: E = 673, "
                           "D = 8 x 22)")
    info.add_argument("--scene-encoding", choices=("per-element", "per-step"), default="per-element",
                      help="one scene token per agent / segment / light (default), or per element and history step")
    info.add_argument("--scene-tokens", type=int, metavar="E",
                      help="override E (agent tokens E - 1 plus the global token) instead of the preset's inputs")
    info.add_argument("--decoder-tokens", type=int, metavar="D", help="decoder tokens M x T (default 8 x the preset's steps)")
    info.add_argument("--latent-queries", type=int, default=0, metavar="Q", help="compress the scene to Q latent queries")
    info.add_argument("--no-measure", action="store_true", help="skip the measured FLOP count (faster for deep models)")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=cmd_info)
