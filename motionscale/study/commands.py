"""``motionscale study plan|run|collect|report`` and the follow-up analyses
(``inference|ablations|transfer|closedloop``, :mod:`motionscale.study.analyses`): each parses its
flags into settings, calls the function that does the work and prints what it did."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from motionscale.cliargs import non_negative_int
from motionscale.errors import ConfigError


def _spec(args: argparse.Namespace):
    from motionscale.study.spec import load_spec, preset_spec

    if bool(args.spec) == bool(args.preset):
        raise ConfigError("give a study spec file or --preset NAME (exactly one)")
    return load_spec(args.spec) if args.spec else preset_spec(args.preset)


def _plan(args: argparse.Namespace) -> int:
    from motionscale.study.data import data_ready, shards_path, split_sizes
    from motionscale.study.folder import StudyFolder
    from motionscale.study.plan import (calibrate, choose_precision, estimate_seconds, estimated_unique_examples,
                                        job_target, over_max_epochs, plan_study)

    spec = _spec(args)
    folder = StudyFolder(args.out) if args.out else None
    runs = folder.current_plan(spec) if folder else plan_study(spec)
    sizes, source = None, "none"
    if (folder or spec.data.shards) and data_ready(spec, folder):
        sizes, source = split_sizes(shards_path(spec, folder)), "measured"
    else:
        sizes = estimated_unique_examples(spec)
        source = "estimated from the synth recipe" if sizes else "unknown until the data is prepared"
    warnings = over_max_epochs(spec, runs, sizes[0] if sizes else 0)
    threads = spec.execution.threads_per_run or (os.cpu_count() or 1)
    target = job_target(spec)
    timings = {} if args.no_calibration else calibrate(
        spec, runs, threads=threads, cache=folder.calibration_file if folder and folder.root.is_dir() else None,
        target=target)
    slots = max(1, (os.cpu_count() or 1) // threads)
    validation = sizes[1] if sizes else 0
    factor = folder.measured_factor(runs, timings, validation, spec.recipe.batch) if folder else None
    rows = []
    for r in runs:
        precision = choose_precision(spec, r, timings, target)
        est = estimate_seconds(r, timings, precision, validation, spec.recipe.batch)
        if est is not None and factor:
            est *= factor[0]
        epochs = r.examples / sizes[0] if sizes and sizes[0] else None
        rows.append({**{k: v for k, v in r.to_dict().items() if k != "train"}, "epochs": epochs,
                     "precision": precision, "estimate_s": est})
    total = [row["estimate_s"] for row in rows if row["estimate_s"] is not None]
    wall = sum(total) / slots if len(total) == len(rows) and rows else None
    payload = {"spec": spec.to_dict(), "unique_train_examples": sizes[0] if sizes else None,
               "validation_examples": sizes[1] if sizes else None, "unique_examples_source": source,
               "threads_per_run": threads, "parallel_runs": slots, "estimated_wall_s": wall,
               "measured_factor": None if not factor else {"ratio": factor[0], "finished_runs": factor[1]},
               "estimate_covers": "training + one validation pass per run (open-loop evaluation and data not included)",
               "warnings": warnings, "runs": rows}
    if args.json:
        print(json.dumps(payload, indent=1))
        return 0
    print(f"study {spec.name}: {len(rows)} runs over {len(spec.budgets.flops)} budgets; unique train examples "
          f"{payload['unique_train_examples']} ({source})")
    print(f"{'id':<13}{'budget':>9}{'L':>3}{'d':>5}{'params':>10}{'FLOPs/ex':>11}{'steps':>7}{'examples':>10}"
          f"{'epochs':>7}{'warmup':>7}{'prec':>6}{'est s':>8}")
    for row in rows:
        ep = f"{row['epochs']:.1f}" if row["epochs"] is not None else "-"
        est = f"{row['estimate_s']:.0f}" if row["estimate_s"] is not None else "-"
        print(f"{row['id']:<13}{row['budget_flops']:>9.2g}{row['layers']:>3}{row['width']:>5}{row['params']:>10}"
              f"{row['train_flops_per_example']:>11.3g}{row['steps']:>7}{row['examples']:>10}{ep:>7}"
              f"{row['warmup_steps']:>7}{row['precision']:>6}{est:>8}")
    if wall is not None:
        print(f"estimated training wall time: {wall / 60:.1f} min ({slots} runs at a time, {threads} thread(s) each; "
              f"{payload['estimate_covers']})")
        if factor:
            print(f"(the calibrated step times scaled by {factor[0]:.2f}, measured over {factor[1]} finished runs "
                  f"of this study)")
        else:
            print("(bare model steps: a run's loop costs more; `plan --out DIR` after some runs measures how much)")
    for warning in warnings:
        print(f"warning: {warning}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from motionscale.errors import check_output_dir
    from motionscale.study.folder import StudyFolder
    from motionscale.study.runner import run_study

    out = check_output_dir(args.out, "--out")
    folder = StudyFolder(out)
    # Without a spec, the folder's own: resuming a study without repeating it.
    spec = _spec(args) if args.spec or args.preset else folder.spec()
    result = run_study(spec, folder, executor_name=args.executor, retry_failed=args.retry_failed, quiet=args.quiet,
                       cluster=args.cluster)
    print(f"study {spec.name}: {result['done']}/{result['runs']} runs done, {result['failed']} failed; "
          f"runs table {result['csv']}")
    for note in result["notes"]:
        print(f"note: {note}")
    failed = result["failed"]
    if spec.transfer.enabled and not failed:
        from motionscale.study.analyses import transfer

        transferred = transfer.run(folder, transfer.TransferSettings(executor=args.executor, cluster=args.cluster,
                                                                     retry_failed=args.retry_failed),
                                   progress=not args.quiet)
        _print_transfer(transferred)
        failed += transferred.failed
    if spec.closedloop.enabled and not failed:
        from motionscale.study.analyses import closedloop

        _print_closedloop(closedloop.run(folder, closedloop.ClosedLoopSettings.from_spec(spec.closedloop),
                                         progress=not args.quiet))
    if args.report:
        from motionscale.study.report import write_report

        _print_report(write_report(folder))
    return 1 if failed else 0


def _print_transfer(result) -> None:
    """The transfer analysis' counts, outputs and headline ratio (a ``TransferResult``)."""
    from motionscale.study.analyses.transfer import headline_text

    print(f"transfer: {result.done}/{result.runs} runs done, {result.failed} failed; table {result.table}; "
          f"fits {result.fits_json}")
    print(f"transfer: {headline_text(result.fits)}")


def _study_folder(args: argparse.Namespace):
    """The existing study folder ``DIR`` that collect, report or a follow-up analysis works on."""
    from motionscale.study.folder import StudyFolder

    if not Path(args.dir).is_dir():
        raise ConfigError(f"{args.dir}: no such study folder")
    return StudyFolder(args.dir)


def _selects_runs(cls: type) -> bool:
    """Whether the analysis settings ``cls`` choose the runs they work on (a ``selection`` field)."""
    import dataclasses

    return any(f.name == "selection" for f in dataclasses.fields(cls))


def _settings(cls: type, args: argparse.Namespace, make=None, **nested):
    """The settings ``cls`` of an analysis from its flags, its run selection (when it has one) from
    ``--runs`` / ``--sizes``, and its other nested settings given in ``nested``; built by ``make``
    (default ``cls``) from them."""
    from motionscale.settings import overrides
    from motionscale.study.analyses.selection import RunSelection

    if _selects_runs(cls):
        nested["selection"] = RunSelection(**overrides(RunSelection, vars(args)))
    return (make or cls)(**{**overrides(cls, vars(args)), **nested})


def _transfer(args: argparse.Namespace) -> int:
    from motionscale.study.analyses import transfer

    result = transfer.run(_study_folder(args), _settings(transfer.TransferSettings, args), progress=not args.quiet)
    _print_transfer(result)
    return 1 if result.failed else 0


def _print_report(paths: dict) -> None:
    """The headline fits (compute-optimal exponents with 1-sigma errors, usable bands), where the
    report went, and its warnings."""
    from motionscale.io import read_json

    fits = read_json(paths["fits"], "the study's fits")
    usable = sum(1 for band in fits.get("bands", []) if band.get("usable"))
    for name, label in (("n_opt", "N_opt ~ C^a"), ("d_opt", "D_opt ~ C^b")):
        fit = fits.get(name)
        if fit and fit.get("exponent") is not None:
            error = fit.get("error")
            print(f"{label}: {fit['exponent']:.2f}" + (f" +- {error:.2f}" if error is not None else ""))
    print(f"usable iso-FLOP bands: {usable} of {len(fits.get('bands', []))}")
    print(f"report: {paths['html']}\nfits: {paths['fits']}\nfigures: {len(paths['figures'])} in {paths['figures_dir']}")
    for warning in paths["warnings"]:
        print(f"warning: {warning}")


def _collect(args: argparse.Namespace) -> int:
    from motionscale.study.collect import collect_study

    result = collect_study(_study_folder(args))
    print(f"{result['rows']} runs: {result['csv']}, {result['parquet']}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from motionscale.study.report import write_report

    _print_report(write_report(_study_folder(args), bootstrap=args.bootstrap,
                               formats=tuple(args.formats.split(","))))
    return 0


def _inference(args: argparse.Namespace) -> int:
    from motionscale.study.analyses import inference

    result = inference.run(_study_folder(args), _settings(inference.InferenceSettings, args), progress=not args.quiet)
    print(f"{len(result.evaluated)} run(s) evaluated, {len(result.skipped)} already done; {result.rows} rows: "
          f"{result.table} ({result.wall_s:.1f} s)")
    for metric, found in result.crossovers.items():
        if "error" in found:
            print(f"{metric}: not fitted ({found['error']})")
        elif not found["consecutive"]:
            print(f"{metric}: no crossing of consecutive sizes")
        for c in found.get("consecutive", []):
            print(f"{metric}: {c['models'][0]} x {c['models'][1]} cross at {c['x']:.3e} inference FLOPs, "
                  f"{c['better_after']} better beyond")
    print(f"crossovers: {result.crossovers_json}\nfigures: {len(result.figures)}")
    return 0


def _ablations(args: argparse.Namespace) -> int:
    from motionscale.study.analyses import ablations

    result = ablations.run(_study_folder(args), _settings(ablations.AblationSettings, args), progress=not args.quiet)
    print(f"{result.evaluated} run(s) evaluated, {result.runs - result.evaluated} already done; "
          f"table {result.table}")
    return 0


def _closedloop(args: argparse.Namespace) -> int:
    import functools

    from motionscale.closedloop.settings import SimSettings
    from motionscale.settings import overrides
    from motionscale.study.analyses import closedloop

    folder = _study_folder(args)
    # The study's [closedloop] section gives the defaults, the flags override them.
    from_spec = functools.partial(closedloop.ClosedLoopSettings.from_spec, folder.spec().closedloop)
    given = {**overrides(SimSettings, vars(args)), **({"scenes": tuple(args.scenes)} if args.scenes else {})}
    _print_closedloop(closedloop.run(folder, _settings(closedloop.ClosedLoopSettings, args, make=from_spec, **given),
                                     progress=not args.quiet))
    return 0


def _print_closedloop(result) -> None:
    """Each model's alpha (with the more / less ratio its calibration reached there) and eta, the
    fit's headline and the outputs (a ``ClosedLoopResult``)."""
    from motionscale.study.analyses.closedloop import headline

    for row in result.rows:
        reached = (f" (calibration more / less {row['calibration_more']} / {row['calibration_less']}, ratio "
                   f"{float(row['calibration_ratio']):.2f})" if row.get("calibration_ratio") is not None else "")
        print(f"{row['label']} (C = {float(row['compute']):.3g}): alpha {row['alpha']:g}{reached}, {row['failed']} "
              f"of {row['scenarios']} failed, eta {row['eta']:.3f} [{row['eta_low']:.3f}, {row['eta_high']:.3f}]")
    print(headline(result.fits))
    print(f"table {result.table}; fits {result.fits_json}")


def add_analysis_arguments(parser: argparse.ArgumentParser, cls: type, sections: dict[str, str] | None = None) -> None:
    """The flags of ``study <analysis>``: ``DIR``, one flag per field of its settings ``cls`` and,
    when it has a run selection, ``--runs`` / ``--sizes``
    (:class:`~motionscale.study.analyses.selection.RunSelection`); ``--quiet``."""
    from motionscale.cliargs import add_settings_arguments
    from motionscale.study.analyses.selection import RunSelection

    parser.add_argument("dir", metavar="DIR", help="study folder")
    if _selects_runs(cls):
        add_settings_arguments(parser, RunSelection)
    add_settings_arguments(parser, cls, sections=sections)
    parser.add_argument("--quiet", action="store_true", help="no progress")


def add_closedloop_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``study closedloop``: those of its settings and of the simulation's
    (:class:`~motionscale.study.analyses.closedloop.ClosedLoopSettings`,
    :class:`~motionscale.closedloop.settings.SimSettings`), and ``--scenes PATH...``."""
    import dataclasses

    from motionscale.cliargs import add_settings_arguments
    from motionscale.closedloop import settings as sim
    from motionscale.settings import help_of
    from motionscale.study.analyses.closedloop import SECTIONS, ClosedLoopSettings

    add_analysis_arguments(parser, ClosedLoopSettings, SECTIONS)
    scenes = next(f for f in dataclasses.fields(ClosedLoopSettings) if f.name == "scenes")
    parser.add_argument("--scenes", nargs="+", metavar="PATH", help=help_of(scenes))
    add_settings_arguments(parser, sim.SimSettings, sections=sim.SECTIONS)


def register(subparsers) -> None:
    """Add the ``study`` command group."""
    from motionscale.study import analyses

    study = subparsers.add_parser(
        "study", help="plan, run, collect and report an iso-FLOP scaling study",
        description="An iso-FLOP scaling study from one spec (TOML, or a preset: cpu-mini, paper): plan the runs, "
                    "run them (resumable; local process pool or slurm via submitit), collect the runs table, "
                    "report the fits and figures. See docs/study.md.")
    sub = study.add_subparsers(dest="study_command", required=True, metavar="SUBCOMMAND")

    def spec_arguments(parser) -> None:
        parser.add_argument("spec", nargs="?", metavar="SPEC", help="study spec TOML file")
        # No choices list: the presets are study.spec.PRESETS (refused by name there), which --help
        # does not import.
        parser.add_argument("--preset", metavar="NAME",
                            help="a built-in spec instead of a file (docs/study.md, \"Presets\")")

    plan = sub.add_parser("plan", help="the runs of a study, their sizes, steps, epochs and estimated time",
                          description="Print the planned runs: id (hash of the resolved run config), layers, width, "
                                      "params N, FLOPs per example, steps, examples D, epochs over the unique data, "
                                      "warm-up, precision and an estimated wall time from a short calibration.")
    spec_arguments(plan)
    plan.add_argument("--out", metavar="DIR", help="a study folder: use its data sizes, widenings and calibration")
    plan.add_argument("--json", action="store_true", help="print {runs: [...], ...} as JSON")
    plan.add_argument("--no-calibration", action="store_true", help="skip the timing calibration (no estimates)")
    plan.set_defaults(func=_plan)

    run = sub.add_parser("run", help="execute a study (idempotent, resumable)",
                         description="Make the data once, then train (and evaluate) every planned run; finished runs "
                                     "are never redone, killed ones resume from their checkpoint, failed ones are "
                                     "recorded and the study goes on. Without SPEC/--preset, continues the study in --out.")
    spec_arguments(run)
    run.add_argument("--out", required=True, metavar="DIR", help="study folder (created; resumed if present)")
    run.add_argument("--executor", choices=("local", "slurm"), help="override execution.executor")
    run.add_argument("--cluster", choices=("slurm", "local", "debug"), default=None,
                     help="submitit cluster for --executor slurm (default: slurm when available; local: "
                          "submitit's local executor)")
    run.add_argument("--retry-failed", action="store_true", help="run failed runs again")
    run.add_argument("--report", action="store_true", help="write the report when the runs are done")
    run.add_argument("--quiet", action="store_true", help="no progress lines")
    run.set_defaults(func=_run)

    collect = sub.add_parser("collect", help="the runs table (CSV + Parquet) of a study folder",
                             description="Write DIR/runs.csv and DIR/runs.parquet: one row per planned run with its "
                                         "config, N, D, unique examples, epochs, C, losses, open-loop metrics, wall "
                                         "time and status.")
    collect.add_argument("dir", metavar="DIR", help="study folder")
    collect.set_defaults(func=_collect)

    report = sub.add_parser("report", help="fits, figures and report.html of a study folder",
                            description="Fit the runs table (iso-FLOP bands, N_opt/D_opt power laws, L(C) with and "
                                        "without L_inf, per agent group, open-loop metrics, approach-3 parametric "
                                        "fit with bootstrap) and write DIR/report/report.html, fits.json and figures.")
    report.add_argument("dir", metavar="DIR", help="study folder (with runs.csv from study collect / run)")
    report.add_argument("--bootstrap", type=non_negative_int, default=200, help="bootstrap resamples of the parametric fit (200)")
    report.add_argument("--formats", default="png,svg", help="figure formats, comma separated (png,svg)")
    report.set_defaults(func=_report)

    # The follow-up analyses: name, help, description, flags, command function.
    commands = (
        ("transfer", "cross-agent transfer: observed miles per demonstrated mile (report §8)",
         "On a study whose runs are done: prepare its scenarios again with the AV excluded from the "
         "targets (it stays in the context), train each budget's compute-optimal shape (by the study's "
         "validation loss) again on them once per seed, evaluate those runs of both variants zero-shot "
         "on the AV-included validation split, fit each variant's seed-mean AV loss against training "
         "miles (with the AV: demonstrated miles, and all miles) and compare them at equal loss. Writes "
         "DIR/transfer/ (transfer.csv, fits.json); resumable. `study run` does it too when the spec has "
         "[transfer] enabled = true. See docs/study.md.",
         lambda parser: add_analysis_arguments(parser, analyses.transfer.TransferSettings), _transfer),
        ("inference", "metrics against inference compute (rollouts R) of chosen runs, and crossovers",
         "Evaluate chosen finished runs of a study at every rollout count R on the same validation "
         "examples (motionscale evaluate --rollouts R1,R2,...: one sample of the largest R, nested "
         "prefixes) and write DIR/inference/: table.csv (one row per run and R: N, training compute, "
         "inference FLOPs per example, minADE/minFDE/wADE and the WOMD metrics at 8 s), crossovers.json "
         "(crossings of consecutive sizes' curves, as motionscale fit crossover), figures and the "
         "report section. Runs: the compute-optimal one of each budget (nearest its iso-FLOP vertex) "
         "unless --runs or --sizes. Resumable: a run already evaluated with the same settings is not "
         "redone. See docs/study.md.",
         lambda parser: add_analysis_arguments(parser, analyses.inference.InferenceSettings), _inference),
        ("ablations", "validation loss of chosen runs with parts of the scene hidden (scene reliance)",
         "Evaluate chosen finished runs of a study with the full scene and with each scene input hidden "
         "by its validity (motionscale evaluate --loss --ablate: scene, other_agents, roadgraph, "
         "traffic_lights, ...) and write DIR/ablations/table.csv (one row per run and ablation: N, "
         "training compute, loss overall and per agent group, increase over the full scene) for the "
         "report section. Runs: the compute-optimal one of each budget (nearest its iso-FLOP vertex) "
         "unless --runs or --sizes; a run already evaluated is not redone. See docs/diagnostics.md.",
         lambda parser: add_analysis_arguments(parser, analyses.ablations.AblationSettings), _ablations),
        ("closedloop", "closed-loop planning of chosen runs: fine-tune, calibrate alpha, eta vs pretraining compute",
         "Fine-tune chosen finished runs of a study into route-conditioned planners on one FLOP budget "
         "(train --init on the study's scenarios prepared with --planner), calibrate each one's alpha on "
         "closed-loop scenes mined for interest (sim calibrate), simulate others (sim run) and fit eta "
         "against pretraining compute with a power law plus a constant. Writes DIR/closedloop/ "
         "(table.csv, fits.json) for the report section; resumable. Runs: the compute-optimal one of each "
         "budget unless --runs or --sizes. Defaults: the study spec's [closedloop] section where it has one "
         "(`study run` does it too when the section has enabled = true). See docs/closedloop.md.",
         add_closedloop_arguments, _closedloop),
    )
    for name, help_text, description, add_arguments, func in commands:
        parser = sub.add_parser(name, help=help_text, description=description)
        add_arguments(parser)
        parser.set_defaults(func=func)
