"""``motionscale data show``: a scenario's bird's-eye view drawn to an image file."""

from __future__ import annotations

import argparse

from motionscale.cliargs import add_read_options, positive_float, report_skipped


def cmd_show(args: argparse.Namespace) -> int:
    """Draw one scenario's bird's-eye view to an image file."""
    from motionscale.data.sources import MAX_ABS_VALUE, ReadStats, read_scenes
    from motionscale.errors import ConfigError, DataError
    from motionscale.errors import check_output_file
    from motionscale.viz.scene_plot import save_scene_plot

    # Coordinates beyond MAX_ABS_VALUE are read as NaN, so no wider view can show anything.
    if args.radius is not None and args.radius > MAX_ABS_VALUE:
        raise ConfigError(f"--radius {args.radius:g} is above the widest view, {MAX_ABS_VALUE:g} m")
    check_output_file(args.out, "--out")
    stats = ReadStats()
    chosen = None
    seen = []
    for scene in read_scenes(args.paths, skip_corrupt=args.skip_corrupt, stats=stats):
        if args.scenario is None or scene.scenario_id == args.scenario:
            chosen = scene
            break
        seen.append(scene.scenario_id)
    if chosen is None and args.scenario is None:
        raise DataError("the files hold no scenario (no records)", path=" ".join(args.paths))
    if chosen is None:
        listed = ", ".join(seen[:10]) + (" ..." if len(seen) > 10 else "")
        raise DataError(f"scenario {args.scenario!r} not found; the files hold: {listed or 'no scenarios'}",
                        path=" ".join(args.paths))
    if args.current_index is not None:
        if not 0 <= args.current_index < chosen.num_steps:
            raise DataError(f"--current-index {args.current_index} is outside 0..{chosen.num_steps - 1}",
                            path=chosen.scenario_id)
        import dataclasses
        chosen = dataclasses.replace(chosen, current_index=args.current_index)
    save_scene_plot(chosen, args.out, radius=args.radius)
    print(f"wrote {args.out} (scenario {chosen.scenario_id}, step {chosen.current_index})")
    report_skipped(stats)
    return 0


def register_data_commands(data_subparsers) -> None:
    """Add ``show`` to the ``motionscale data`` group (``data_subparsers``: its add_subparsers object)."""
    from motionscale.data.sources import MAX_ABS_VALUE

    show = data_subparsers.add_parser("show", help="draw a scenario's bird's-eye view",
                            description="Draw the map, agent boxes at the current step and their past "
                                        "(solid) and future (dashed) tracks coloured by type.")
    add_read_options(show)
    show.add_argument("--scenario", metavar="ID", help="scenario id to draw (default: the first)")
    show.add_argument("--out", required=True, metavar="FILE", help="image file to write (.png, .pdf, .svg)")
    show.add_argument("--radius", type=positive_float, metavar="M",
                      help=f"half-width of the view in metres, > 0 and at most {MAX_ABS_VALUE:g} (default: fit)")
    show.add_argument("--current-index", type=int, metavar="T", help="draw at this step instead of the scene's current step")
    show.set_defaults(func=cmd_show)
