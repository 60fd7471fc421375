"""``motionscale fit ...``: scaling-law fits on tables of runs (see docs/scaling.md)."""

from __future__ import annotations

import argparse
import math

from motionscale.cliargs import non_negative_int
from motionscale.io import dumps


def register(subparsers) -> None:
    """Add the ``fit`` command group (isoflop, parametric, isoloss, crossover, collect)."""
    fit = subparsers.add_parser(
        "fit", help="scaling-law fits on a table of runs",
        description="Scaling-law analysis of runs tables (CSV or Parquet, one row per run).",
    )
    sub = fit.add_subparsers(dest="fit_command", required=True, metavar="ANALYSIS")

    iso = sub.add_parser(
        "isoflop", help="iso-FLOP parabolas, optimal size vs compute, optimal loss vs compute",
        description="Fit a parabola in ln x per compute band, then power laws through the vertices.",
    )
    iso.add_argument("runs", help="runs table (.csv or .parquet)")
    iso.add_argument("--x", default="params", choices=("params", "examples"), help="abscissa")
    iso.add_argument("--y", default="loss", help="loss or metric column (default: loss)")
    iso.add_argument("--y-sigma", help="column of per-run 1-sigma errors on y (absolute weights)")
    iso.add_argument("--rtol", type=float, default=0.1,
                     help="relative compute tolerance grouping runs into bands without a band column")
    iso.add_argument("--curvature-sigmas", type=float, default=2.0,
                     help="curvature must exceed this many standard errors (default 2)")
    iso.add_argument("--band-errors", choices=("student", "gaussian"), default="student",
                     help="vertex errors: t-variance corrected (default) or plain least squares")
    iso.add_argument("--covariance", choices=("absolute", "scaled"), default="absolute",
                     help="power-law covariance: vertex errors as absolute sigmas (default) or "
                     "scaled by chi2/dof")
    iso.add_argument("--include-flagged", action="store_true",
                     help="use flagged bands in the power-law fits")
    iso.add_argument("--curves", help="table of loss curves (columns run, compute, y) to plot")
    iso.add_argument("--json", action="store_true", help="print JSON instead of a table")
    iso.add_argument("--plots", metavar="DIR", help="write the figures (PNG) into DIR")
    iso.set_defaults(func=_isoflop)

    par = sub.add_parser(
        "parametric", help="fit L(N, D) = E + A/N^alpha + B/D^beta (Chinchilla approach 3)",
        description="Huber fit of the log-sum-exp form against ln L with L-BFGS-B from a grid.",
    )
    par.add_argument("runs", help="runs table (.csv or .parquet) with params, examples, loss")
    par.add_argument("--y", default="loss", help="loss column (default: loss)")
    par.add_argument("--bootstrap", type=non_negative_int, default=0, metavar="N",
                     help="bootstrap resamples for intervals (default 0: delta method)")
    par.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    par.add_argument("--json", action="store_true", help="print JSON instead of a table")
    par.set_defaults(func=_parametric)

    iso_loss = sub.add_parser(
        "isoloss", help="x each of two sources needs to reach the same loss",
        description="Fit y = a x^b + c per table; compare x at equal loss in the common range.",
    )
    iso_loss.add_argument("a", help="runs table of source A")
    iso_loss.add_argument("b", help="runs table of source B")
    iso_loss.add_argument("--x", required=True, help="shared abscissa column (e.g. miles, examples)")
    iso_loss.add_argument("--y", default="loss", help="loss column (default: loss)")
    iso_loss.add_argument("--y-sigma", help="column of per-run 1-sigma errors on y")
    iso_loss.add_argument("--levels", type=float, nargs="+", help="loss levels (default: 5 in range)")
    iso_loss.add_argument("--json", action="store_true", help="print JSON instead of a table")
    iso_loss.add_argument("--plots", metavar="DIR", help="write the figure (PNG) into DIR")
    iso_loss.set_defaults(func=_isoloss)

    cross = sub.add_parser(
        "crossover", help="where metric-vs-inference-compute curves of models cross",
        description="Fit metric = a x^b + c per model; report crossings with errors.",
    )
    cross.add_argument("table", help="table with columns model, inference_flops and the metric")
    cross.add_argument("--metric", required=True, help="metric column (e.g. min_ade, map)")
    cross.add_argument("--x", default="inference_flops", help="abscissa column")
    cross.add_argument("--model", default="model", help="model label column")
    cross.add_argument("--y-sigma", help="column of per-row 1-sigma errors on the metric")
    cross.add_argument("--higher-is-better", action="store_true", help="e.g. for mAP")
    cross.add_argument("--json", action="store_true", help="print JSON instead of a table")
    cross.add_argument("--plots", metavar="DIR", help="write the figure (PNG) into DIR")
    cross.set_defaults(func=_crossover)

    collect = sub.add_parser(
        "collect", help="runs table from finished run directories",
        description="One row per run directory (its summary.json): params, examples seen, compute (the Appendix A "
                    "count of the run), band (budget), validation losses per agent group, unique training "
                    "examples, epochs, sizes. Written as CSV for the other fits.")
    collect.add_argument("runs", nargs="+", metavar="RUN", help="run directories (motionscale train --out)")
    collect.add_argument("--out", required=True, metavar="FILE.csv", help="CSV file to write (atomically)")
    collect.set_defaults(func=_collect)


def _num(value, fmt: str = ".4g") -> str:
    return "-" if value is None or (isinstance(value, float) and not math.isfinite(value)) else format(value, fmt)


def _check_plots(args: argparse.Namespace) -> None:
    """Refuse an unwritable ``--plots`` folder before the fit (one line, exit 2)."""
    if getattr(args, "plots", None):
        from motionscale.errors import check_output_dir

        check_output_dir(args.plots, "--plots")


def _collect(args: argparse.Namespace) -> int:
    from motionscale.errors import check_output_file
    from motionscale.scaling.table import collect_runs, write_runs_csv

    check_output_file(args.out, "--out")
    columns = collect_runs(args.runs)
    write_runs_csv(args.out, columns)
    print(f"{len(columns['run'])} runs -> {args.out}")
    return 0


def _warn_compute_rule(table) -> None:
    """One line on stderr when the table's compute is an approximation, naming the rule."""
    import sys

    from motionscale.scaling.table import APPROXIMATE_COMPUTE_RULES, training_compute

    _, rule = training_compute(table)
    if rule in APPROXIMATE_COMPUTE_RULES:
        print(f"warning: {table.path}: compute from {rule}", file=sys.stderr)


def _isoflop(args: argparse.Namespace) -> int:
    from motionscale.scaling.isoflop import isoflop_from_table
    from motionscale.scaling.table import read_runs, training_compute

    _check_plots(args)
    table = read_runs(args.runs)
    _warn_compute_rule(table)
    result = isoflop_from_table(
        table, x=args.x, y=args.y, y_sigma=args.y_sigma, rtol=args.rtol,
        curvature_sigmas=args.curvature_sigmas, band_errors=args.band_errors,
        covariance=args.covariance, include_flagged=args.include_flagged,
    )
    payload = result.to_dict()
    if args.plots:
        from motionscale.scaling.plots import plot_isoflop

        if args.curves:
            curves = read_runs(args.curves)
            compute, _ = training_compute(curves)
            runs, loss = curves.labels("run"), curves.numeric(args.y)
        else:
            compute, _ = training_compute(table)
            runs, loss = [str(i) for i in range(len(table))], table.numeric(args.y)
        payload["plots"] = [str(p) for p in plot_isoflop(result, args.plots, compute=compute,
                                                          loss=loss, runs=runs)]
    if args.json:
        print(dumps(payload))
        return 0
    print(f"compute: {payload['compute_convention']}")
    print(f"{'band':>10} {'compute':>10} {'runs':>4} {args.x + '_opt':>12} {'σ(ln)':>7} "
          f"{args.y + '_opt':>10} {'σ':>8}  flags")
    for band in payload["bands"]:
        print(f"{band['label']:>10} {band['compute']:>10.3e} {band['n_runs']:>4} "
              f"{_num(band['x_opt'], '.4e'):>12} {_num(band['x_opt_sigma_ln'], '.3f'):>7} "
              f"{_num(band['loss_opt'], '.5g'):>10} {_num(band['loss_opt_sigma'], '.2g'):>8}  "
              f"{','.join(band['flags']) or '-'}")
    pl = payload["power_law"]
    if pl is not None:
        print(f"{args.x}_opt = {pl['prefactor']:.4g} * C^({pl['exponent']:.4f} ± "
              f"{pl['exponent_sigma']:.4f})   chi2/dof = {pl['chi2']:.3g}/{pl['dof']} "
              f"[{pl['covariance']} covariance]")
    loss = payload["loss_vs_compute"]
    for key in ("without_constant", "with_constant"):
        fit = loss[key]
        if fit is not None:
            const = f" + {fit['constant']:.5g} ± {fit['constant_sigma']:.2g}" if key == "with_constant" else ""
            print(f"{args.y}_opt = {fit['prefactor']:.4g} * C^({fit['exponent']:.4f} ± "
                  f"{fit['exponent_sigma']:.4f}){const}   chi2/dof = {fit['chi2']:.3g}/{fit['dof']}")
    if loss["comparison"] is not None:
        cmp = loss["comparison"]
        print(f"preferred (AIC): {cmp['preferred']}  AIC {cmp['aic_without_constant']:.3g} vs "
              f"{cmp['aic_with_constant']:.3g}; F-test p = {_num(cmp['f_test_p'], '.3g')}")
    for note in payload["notes"]:
        print(f"note: {note}")
    for path in payload.get("plots", []):
        print(f"wrote {path}")
    return 0


def _parametric(args: argparse.Namespace) -> int:
    from motionscale.scaling.parametric import MAX_CONDITION, parametric_from_table
    from motionscale.scaling.table import read_runs

    fit = parametric_from_table(read_runs(args.runs), y=args.y, bootstrap=args.bootstrap,
                                seed=args.seed)
    payload = fit.to_dict()
    if args.json:
        print(dumps(payload))
        return 0
    print(f"L(N, D) = E + A/N^alpha + B/D^beta   ({payload['n_runs']} runs, "
          f"Huber delta {payload['huber_delta']:g}; errors: {payload['errors']})")
    for name in ("E", "A", "B", "alpha", "beta", "n_opt_exponent", "d_opt_exponent"):
        print(f"{name:>15} = {payload[name]:.5g} ± {_num(payload[name + '_sigma'], '.2g')}")
    design = payload["design"]
    print(f"converged: {payload['converged']} (gradient norm {payload['gradient_norm']:.2e}, "
          f"objective {payload['objective']:.4g})")
    print(f"design: {design['distinct_points']} distinct (N, D) points, {design['distinct_params']} N values, "
          f"{design['distinct_examples']} D values; Jacobian condition number {payload['condition_number']:.3g}")
    if not payload["identified"]:
        print(f"warning: the fit is ill-conditioned (condition number above {MAX_CONDITION:g}): alpha and beta are "
              "not identified by these runs and their errors are not meaningful")
    return 0


def _isoloss(args: argparse.Namespace) -> int:
    from motionscale.scaling.isoloss import isoloss_from_tables
    from motionscale.scaling.table import read_runs

    _check_plots(args)
    a, b = read_runs(args.a), read_runs(args.b)
    result = isoloss_from_tables(a, b, x=args.x, y=args.y, y_sigma=args.y_sigma, levels=args.levels)
    payload = result.to_dict()
    if args.plots:
        from motionscale.scaling.plots import plot_isoloss

        paths = plot_isoloss(result, args.plots, a_xy=(a.numeric(args.x), a.numeric(args.y)),
                             b_xy=(b.numeric(args.x), b.numeric(args.y)))
        payload["plots"] = [str(p) for p in paths]
    if args.json:
        print(dumps(payload))
        return 0
    lo, hi = payload["common_loss_range"]
    print(f"common {args.y} range: [{lo:.5g}, {hi:.5g}];  ratio = x_B / x_A at equal {args.y}")
    print(f"{args.y:>10} {'x_A':>12} {'σ(ln)':>7} {'x_B':>12} {'σ(ln)':>7} {'ratio':>8} {'σ(ln)':>7}")
    for row in payload["levels"]:
        print(f"{row['loss']:>10.5g} {_num(row['x_a'], '.4e'):>12} {_num(row['x_a_sigma_ln'], '.3f'):>7} "
              f"{_num(row['x_b'], '.4e'):>12} {_num(row['x_b_sigma_ln'], '.3f'):>7} "
              f"{_num(row['ratio'], '.3f'):>8} {_num(row['ratio_sigma_ln'], '.3f'):>7}")
    for path in payload.get("plots", []):
        print(f"wrote {path}")
    return 0


def _crossover(args: argparse.Namespace) -> int:
    from motionscale.scaling.isoloss import crossovers_from_table
    from motionscale.scaling.table import read_runs

    _check_plots(args)
    table = read_runs(args.table)
    result = crossovers_from_table(table, metric=args.metric, x=args.x, model=args.model,
                                   y_sigma=args.y_sigma, higher_is_better=args.higher_is_better)
    payload = result.to_dict()
    if args.plots:
        from motionscale.scaling.plots import plot_crossovers

        paths = plot_crossovers(result, args.plots, models=table.labels(args.model),
                                x=table.numeric(args.x), y=table.numeric(args.metric, positive=False))
        payload["plots"] = [str(p) for p in paths]
    if args.json:
        print(dumps(payload))
        return 0
    for name, model in payload["models"].items():
        fit = model["fit"]
        print(f"{name}: {args.metric} = {fit['prefactor']:.4g} * x^({fit['exponent']:.4f} ± "
              f"{fit['exponent_sigma']:.4f}) + {fit['constant']:.5g}")
    if not payload["crossovers"]:
        print("no crossings inside the common ranges")
    for c in payload["crossovers"]:
        print(f"{c['models'][0]} x {c['models'][1]}: {args.x} = {c['x']:.4e} "
              f"(σ(ln) {_num(c['x_sigma_ln'], '.3f')}), {c['better_after']} better beyond")
    for path in payload.get("plots", []):
        print(f"wrote {path}")
    return 0
