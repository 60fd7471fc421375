"""``study report``: the scaling package's fits on a study's runs table, written as a
self-contained ``report.html`` (figures embedded), ``fits.json`` and the figures (PNG and SVG).

What is fitted (finished runs only):

- iso-FLOP parabolas per budget in ln N and in ln D, vertices with errors and flags (§4.1);
- ``N_opt(C)`` and ``D_opt(C)`` power laws with exponent errors; ``L_opt(C)`` as ``a C^b`` and
  ``a C^b + L_inf`` (§4.2);
- the same ``L_opt(C)`` for each agent group's validation loss (AV, vehicle, pedestrian, cyclist);
- the iso-FLOP procedure repeated for minADE and wADE where runs have open-loop metrics (§5.1),
  and their optimal sizes against the loss-optimal ones;
- the approach-3 parametric fit ``L = E + A/N^alpha + B/D^beta`` with a bootstrap;
- the training-loss curves of every run against compute (from each run's ``metrics.jsonl``) and
  predicted modes of models of increasing size at the largest budget (from ``evaluate --plots``).
"""

from __future__ import annotations

import html
import json
import math
import warnings
from pathlib import Path

import numpy as np

from motionscale.data.scene import AGENT_GROUPS
from motionscale.io import atomic_write
from motionscale.scaling.table import RunsTable, read_runs
from motionscale.study.sections import ReportSection, collect_sections, figure_html, section_html

REPORT_DIR = "report"
OPEN_LOOP_METRICS = ("min_ade", "wade")


def _finite_rows(table: RunsTable, columns: tuple[str, ...]) -> np.ndarray:
    keep = np.ones(len(table), dtype=bool)
    for name in columns:
        if not table.has(name):
            return np.zeros(len(table), dtype=bool)
        for i, cell in enumerate(table.raw[name]):
            try:
                keep[i] &= math.isfinite(float(cell)) and float(cell) > 0
            except (TypeError, ValueError):
                keep[i] = False
    return keep


def subset(table: RunsTable, rows: np.ndarray) -> RunsTable:
    """The rows ``rows`` (a boolean mask) of ``table``."""
    return RunsTable(table.path, {k: [v for v, keep in zip(values, rows) if keep] for k, values in table.raw.items()})


def finished_runs(table: RunsTable) -> RunsTable:
    """Runs with ``status`` done (every row when the table has no status column)."""
    if not table.has("status"):
        return table
    return subset(table, np.array([str(s) == "done" for s in table.raw["status"]], dtype=bool))


def _isoflop(table: RunsTable, x: str, y: str):
    from motionscale.scaling.isoflop import isoflop_from_table

    rows = _finite_rows(table, ("params", "examples", "compute", y))
    if rows.sum() < 3:
        return None
    return isoflop_from_table(subset(table, rows), x=x, y=y)


def _power(fit) -> dict | None:
    if fit is None:
        return None
    return {"exponent": fit.exponent, "error": fit.exponent_sigma, "prefactor": fit.prefactor,
            "chi2": fit.chi2, "dof": fit.dof, "covariance": fit.covariance}


def _loss_fits(result) -> dict:
    def one(fit):
        if fit is None:
            return None
        return {"form": "a * C^b + L_inf" if fit.with_constant else "a * C^b", "exponent": fit.exponent,
                "error": fit.exponent_sigma, "prefactor": fit.prefactor, "constant": fit.constant,
                "constant_error": fit.constant_sigma, "chi2": fit.chi2, "dof": fit.dof}

    return {"without_constant": one(result.loss_without_constant), "with_constant": one(result.loss_with_constant),
            "comparison": result.comparison}


def _bands(result, budgets: dict[str, float]) -> list[dict]:
    out = []
    for band in result.bands:
        d = band.to_dict()
        out.append({"budget": budgets.get(band.label, band.compute), "label": band.label,
                    "usable": band.label in result.included, "runs": d["n_runs"], "x_opt": d["x_opt"],
                    "x_opt_sigma_ln": d["x_opt_sigma_ln"], "loss_opt": d["loss_opt"],
                    "loss_opt_sigma": d["loss_opt_sigma"], "x_range": d["x_range"], "flags": d["flags"]})
    return out


def analyse(table: RunsTable, *, bootstrap: int = 200, seed: int = 0) -> tuple[dict, dict]:
    """Every fit on a runs table: ``(fits, results)`` — ``fits`` JSON-ready (as ``fits.json``),
    ``results`` the fit objects the figures are drawn from."""
    from motionscale.errors import MotionscaleError
    from motionscale.scaling.parametric import fit_parametric

    done = finished_runs(table)
    notes: list[str] = []
    results: dict = {"loss_params": _isoflop(done, "params", "loss"), "loss_examples": _isoflop(done, "examples", "loss")}
    if results["loss_params"] is None:
        raise MotionscaleError(f"{table.path}: fewer than 3 finished runs with a loss: nothing to fit")
    budgets = {}
    if done.has("band"):
        for label in done.labels("band"):
            try:
                budgets[str(label)] = float(label)
            except ValueError:
                pass
    iso_n, iso_d = results["loss_params"], results["loss_examples"]
    fits: dict = {
        "runs_total": len(table), "runs_finished": len(done), "compute_convention": iso_n.compute_convention,
        "n_opt": _power(iso_n.power_law), "d_opt": _power(iso_d.power_law),
        "loss_vs_compute": _loss_fits(iso_n),
        "bands": [], "groups": {}, "open_loop": {}, "optimal_sizes": [], "parametric": None,
        "isoflop_params": iso_n.to_dict(), "isoflop_examples": iso_d.to_dict(),
    }
    by_label_d = {b.label: b for b in iso_d.bands}
    for band, row in zip(iso_n.bands, _bands(iso_n, budgets)):
        bd = by_label_d.get(band.label)
        fits["bands"].append({**{k: row[k] for k in ("budget", "usable", "runs", "flags")},
                              "n_opt": row["x_opt"], "n_opt_sigma_ln": row["x_opt_sigma_ln"],
                              "d_opt": None if bd is None else bd.x_opt,
                              "d_opt_sigma_ln": None if bd is None else bd.x_opt_sigma_ln,
                              "d_flags": [] if bd is None else list(bd.flags),
                              "loss_opt": row["loss_opt"], "loss_opt_sigma": row["loss_opt_sigma"],
                              "params_range": row["x_range"]})
        if band.flags:
            notes.append(f"band C = {band.compute:.3g} in N: " + ", ".join(band.flags) + " (left out of the N_opt "
                            "and L_opt fits)")
        if bd is not None and bd.flags:
            notes.append(f"band C = {bd.compute:.3g} in D: " + ", ".join(bd.flags) + " (left out of the D_opt fit)")
    notes += iso_n.notes + [f"D: {note}" for note in iso_d.notes]
    families = [("groups", group, f"loss_{group}", "loss_vs_compute",
                 f"agent group {group}: no validation loss in enough runs (absent from the data?)")
                for group in AGENT_GROUPS]
    families += [("open_loop", metric, metric, "metric_vs_compute",
                  f"{metric}: fewer than 3 runs with open-loop metrics (evaluation.open_loop)")
                 for metric in OPEN_LOOP_METRICS]
    for section, name, column, key, missing in families:
        result = _isoflop(done, "params", column)
        results[column] = result
        if result is None:
            notes.append(missing)
            continue
        fits[section][name] = {key: _loss_fits(result), "n_opt": _power(result.power_law),
                               "bands": _bands(result, budgets)}
        notes += [f"{column}: {note}" for note in result.notes]
    for band in iso_n.bands:
        entry = {"budget": budgets.get(band.label, band.compute), "loss": band.x_opt, "loss_sigma_ln": band.x_opt_sigma_ln}
        for metric in OPEN_LOOP_METRICS:
            match = [b for b in (results[metric].bands if results[metric] else []) if b.label == band.label]
            entry[metric] = match[0].x_opt if match else None
            entry[f"{metric}_sigma_ln"] = match[0].x_opt_sigma_ln if match else None
            entry[f"{metric}_flags"] = list(match[0].flags) if match else []
        fits["optimal_sizes"].append(entry)
    rows = _finite_rows(done, ("params", "examples", "loss"))
    try:
        sub = subset(done, rows)
        fit = fit_parametric(sub.numeric("params"), sub.numeric("examples"), sub.numeric("loss"),
                             bootstrap=bootstrap, seed=seed)
        fits["parametric"] = fit.to_dict()
        if not fit.identified:
            notes.append(f"parametric fit: condition number {fit.condition_number:.3g}: parameters poorly identified")
        if not fit.converged:
            notes.append("parametric fit: the optimiser did not converge")
    except (MotionscaleError, ValueError) as exc:
        fits["parametric"] = {"error": str(exc)}
        notes.append(f"parametric fit not made: {exc}")
    fits["warnings"] = notes
    return _clean(fits), results


def _clean(value):
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


# ---------------------------------------------------------------------------------------------
# Figures


def loss_curves(table: RunsTable) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(compute, train loss, run id)`` of every logged step of the finished runs, from each
    run's ``metrics.jsonl`` (None when the run directories are not there)."""
    done = finished_runs(table)
    if not done.has("run_dir"):
        return None
    c, y, ids = [], [], []
    for run_id, run_dir in zip(done.raw.get("id", done.raw["run_dir"]), done.raw["run_dir"]):
        path = Path(str(run_dir)) / "metrics.jsonl"
        if not path.exists():
            continue
        for line in path.read_text().splitlines():
            record = json.loads(line)
            if "train_loss" in record and math.isfinite(record["train_loss"]):
                c.append(record["flops"])
                y.append(record["train_loss"])
                ids.append(str(run_id))
    if not c:
        return None
    return np.array(c, dtype=float), np.array(y, dtype=float), np.array(ids, dtype=object)


def _qualitative(table: RunsTable, path: Path) -> Path | None:
    """Predicted modes of the same example by models of increasing size at the largest budget."""
    from motionscale.scaling.plots import _pyplot, _save

    done = finished_runs(table)
    if not done.has("run_dir") or not len(done):
        return None
    budget = max(float(b) for b in done.raw["budget_flops"])
    picks = []
    for params, run_dir, b in zip(done.raw["params"], done.raw["run_dir"], done.raw["budget_flops"]):
        plots = sorted((Path(str(run_dir)) / "plots").glob("*.png"))
        if float(b) == budget and plots:
            picks.append((int(float(params)), plots[0]))
    picks.sort()
    if len(picks) > 3:
        picks = [picks[0], picks[len(picks) // 2], picks[-1]]
    if not picks:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(picks), figsize=(4.5 * len(picks), 4.8), squeeze=False)
    for ax, (params, image) in zip(axes[0], picks):
        ax.imshow(plt.imread(image))
        ax.set_title(f"N = {params:,} (C = {budget:.2g})", fontsize=10)
        ax.axis("off")
    fig.suptitle("Predicted modes of models of increasing size, same example (ground truth and modes as drawn "
                 "by motionscale evaluate --plots)", fontsize=9)
    return _save(fig, path)


FIGURE_CAPTIONS = {
    "loss_curves": "Training loss of every run against training compute (no smoothing) — report Fig. 'loss'.",
    "bands_params": "Final validation loss against N per iso-FLOP band, parabolas ±3σ, vertices (stars).",
    "bands_examples": "Final validation loss against D per iso-FLOP band, parabolas ±3σ.",
    "optimal_params": "Compute-optimal N per band (±3σ) with the power law N_opt ∝ C^a.",
    "optimal_examples": "Compute-optimal D per band (±3σ) with the power law D_opt ∝ C^b.",
    "optimal_loss": "Compute-optimal loss: power law (left) and power law + L∞ (right), ±3σ bands.",
    **{f"optimal_loss_{g}": f"Compute-optimal {g} validation loss (iso-FLOP per group), with and without L∞."
       for g in AGENT_GROUPS},
    "bands_min_ade": "minADE against N per iso-FLOP band (the iso-FLOP procedure repeated for the metric).",
    "optimal_min_ade": "minADE of compute-optimal models against compute, with and without a constant (§5.1).",
    "bands_wade": "wADE against N per iso-FLOP band.",
    "optimal_wade": "wADE of compute-optimal models against compute, with and without a constant (§5.1).",
    "optimal_params_by_metric": "Loss-optimal against minADE- and wADE-optimal model sizes per budget (±3σ).",
    "qualitative_sizes": "Predicted modes of models of increasing size (largest budget), one validation example.",
}


def write_figures(results: dict, table: RunsTable, directory: Path, formats=("png", "svg")) -> list[Path]:
    """Every figure of the report in each format; returns the paths (first format first)."""
    from motionscale.scaling import plots

    directory.mkdir(parents=True, exist_ok=True)
    curves = loss_curves(table)
    jobs: list[tuple[str, object]] = []
    if curves is not None:
        jobs.append(("loss_curves", lambda p: plots.plot_loss_curves(*curves, p, y_name="train loss")))
    iso_n, iso_d = results["loss_params"], results["loss_examples"]
    jobs += [("bands_params", lambda p: plots.plot_bands(iso_n, p)),
             ("optimal_params", lambda p: plots.plot_optimal_x(iso_n, p)),
             ("optimal_loss", lambda p: plots.plot_optimal_loss(iso_n, p))]
    if iso_d is not None:
        jobs += [("bands_examples", lambda p: plots.plot_bands(iso_d, p)),
                 ("optimal_examples", lambda p: plots.plot_optimal_x(iso_d, p))]
    for group in AGENT_GROUPS:
        result = results.get(f"loss_{group}")
        if result is not None:
            jobs.append((f"optimal_loss_{group}", lambda p, r=result: plots.plot_optimal_loss(r, p)))
    by_metric = {"loss": iso_n}
    for metric in OPEN_LOOP_METRICS:
        result = results.get(metric)
        if result is not None:
            by_metric[metric] = result
            jobs += [(f"bands_{metric}", lambda p, r=result: plots.plot_bands(r, p)),
                     (f"optimal_{metric}", lambda p, r=result: plots.plot_optimal_loss(r, p))]
    if len(by_metric) > 1:
        jobs.append(("optimal_params_by_metric", lambda p: plots.plot_optimal_x_by_metric(by_metric, p)))
    paths = []
    with warnings.catch_warnings():
        # An empty panel (no fit for a metric) has no legend entries: not worth a warning per figure.
        warnings.filterwarnings("ignore", message="No artists with labels found")
        warnings.filterwarnings("ignore", message="Creating legend with loc=\"best\"")
        for name, draw in jobs:
            for fmt in formats:
                paths.append(draw(directory / f"{name}.{fmt}"))
    for fmt in formats:
        made = _qualitative(table, directory / f"qualitative_sizes.{fmt}")
        if made is not None:
            paths.append(made)
    return paths


# ---------------------------------------------------------------------------------------------
# HTML


def _num(value, fmt: str = ".4g") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return format(value, fmt) if isinstance(value, (int, float)) else html.escape(str(value))


def _table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c if isinstance(c, str) else _num(c)}</td>" for c in row) + "</tr>"
                   for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _exp(fit: dict | None) -> str:
    return "not fitted" if not fit else f"{fit['exponent']:.3f} ± {fit['error']:.3f}"


def render_html(fits: dict, figures: list[Path], table: RunsTable, spec_text: str, title: str,
                sections: list[ReportSection] = ()) -> str:
    """The self-contained page: headline exponents, warnings, band tables, figures (PNG embedded
    as data URIs), group and open-loop fits, optimal sizes, parametric fit, the follow-up analyses'
    sections (``study.sections``), runs table, spec."""
    parts = [f"<h1>{html.escape(title)}</h1>",
             f"<p>{fits['runs_finished']} of {fits['runs_total']} runs finished. Compute C: "
             f"{html.escape(_convention(fits['compute_convention']))}. Errors are 1σ; figure bands are ±3σ "
             f"(Appendix B).</p>"]
    loss = fits["loss_vs_compute"]
    parts.append("<h2>Headline</h2>" + _table(["quantity", "exponent ± 1σ", "notes"], [
        ["N_opt ∝ C^a", _exp(fits["n_opt"]), "iso-FLOP vertices in ln N, power law in log space"],
        ["D_opt ∝ C^b", _exp(fits["d_opt"]), "iso-FLOP vertices in ln D (b is not assumed to be 1 - a)"],
        ["L_opt = a C^b", _exp(loss["without_constant"]), ""],
        ["L_opt = a C^b + L∞", _exp(loss["with_constant"]),
         "" if not loss["with_constant"] else f"L∞ = {_num(loss['with_constant']['constant'])} ± "
                                              f"{_num(loss['with_constant']['constant_error'], '.2g')}"],
    ]))
    flagged = fits["warnings"]
    parts.append("<h2>Flags and warnings</h2>" + ("<ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in flagged)
                                                  + "</ul>" if flagged else "<p>none</p>"))
    parts.append("<h2>Iso-FLOP bands</h2>" + _table(
        ["budget C", "runs", "usable", "N_opt", "σ ln N", "D_opt", "σ ln D", "L_opt", "σ L", "N sampled", "flags"],
        [[b["budget"], b["runs"], "yes" if b["usable"] else "no", b["n_opt"], b["n_opt_sigma_ln"], b["d_opt"],
          b["d_opt_sigma_ln"], b["loss_opt"], b["loss_opt_sigma"],
          f"{_num(b['params_range'][0], '.3g')} – {_num(b['params_range'][1], '.3g')}",
          html.escape(", ".join(b["flags"] + [f"D: {f}" for f in b["d_flags"]]) or "–")] for b in fits["bands"]]))
    rows = []
    for group, g in fits["groups"].items():
        rows.append([group, _exp(g["loss_vs_compute"]["without_constant"]), _exp(g["loss_vs_compute"]["with_constant"]),
                     _exp(g["n_opt"])])
    parts.append("<h2>Per agent group (validation loss)</h2>" + (_table(
        ["group", "L_opt = a C^b: b", "with L∞: b", "N_opt exponent"], rows) if rows else "<p>no group fits</p>"))
    rows = [[m, _exp(o["metric_vs_compute"]["without_constant"]), _exp(o["metric_vs_compute"]["with_constant"]),
             _exp(o["n_opt"])] for m, o in fits["open_loop"].items()]
    parts.append("<h2>Open-loop metrics (§5.1)</h2>" + (_table(
        ["metric", "optimum vs C: b", "with constant: b", "metric-optimal N exponent"], rows)
        if rows else "<p>no open-loop metrics in the runs table</p>"))
    parts.append("<h3>Loss-optimal vs metric-optimal sizes</h3>" + _table(
        ["budget C", "N_opt (loss)", "σ ln", "N_opt (minADE)", "σ ln", "N_opt (wADE)", "σ ln"],
        [[o["budget"], o["loss"], o["loss_sigma_ln"], o["min_ade"], o["min_ade_sigma_ln"], o["wade"],
          o["wade_sigma_ln"]] for o in fits["optimal_sizes"]]))
    p = fits["parametric"] or {}
    if "error" in p:
        parts.append(f"<h2>Parametric fit (approach 3)</h2><p>not made: {html.escape(p['error'])}</p>")
    elif p:
        parts.append("<h2>Parametric fit (approach 3)</h2>" + f"<p>L(N, D) = E + A/N^α + B/D^β, Huber δ = "
                     f"{p['huber_delta']:g}, {p['n_runs']} runs, errors: {html.escape(p['errors'])}, condition number "
                     f"{_num(p['condition_number'], '.3g')}, converged: {p['converged']}</p>" + _table(
                         ["parameter", "value", "σ"],
                         [[k, p[k], p.get(f"{k}_sigma")] for k in ("E", "A", "B", "alpha", "beta", "n_opt_exponent",
                                                                   "d_opt_exponent")]))
    parts.append("<h2>Figures</h2>")
    parts += [figure_html(path, FIGURE_CAPTIONS.get(path.stem, path.stem)) for path in figures if path.suffix == ".png"]
    parts += [section_html(section) for section in sections]
    columns = [c for c in ("id", "status", "band", "layers", "width", "seed", "precision", "params", "examples",
                           "unique_examples", "epochs", "compute", "loss", "loss_av", "loss_vehicle",
                           "loss_pedestrian", "loss_cyclist", "min_ade", "wade", "wall_time_s", "error")
               if table.has(c)]
    parts.append("<h2>Runs</h2>" + _table(columns, [[_cell(table.raw[c][i]) for c in columns]
                                                   for i in range(len(table))]))
    parts.append(f"<h2>Study spec</h2><pre>{html.escape(spec_text)}</pre>")
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;font-size:12px;margin:0.5em 0}td,th{border:1px solid #ccc;"
             "padding:2px 6px;text-align:right}th{background:#eee}figure{margin:1em 0}img.figure{max-width:100%}"
             "pre{background:#f6f6f6;padding:1em;font-size:12px}")
    check = ("<script>window.addEventListener('load',function(){var imgs=document.querySelectorAll('img.figure');"
             "var ok=0;imgs.forEach(function(i){if(i.complete&&i.naturalWidth>0)ok++;});"
             "var p=document.createElement('p');p.id='figure-check';p.textContent='figures loaded: '+ok+'/'+imgs.length;"
             "document.body.appendChild(p);});</script>")
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>{''.join(parts)}{check}</body></html>\n")


def _convention(rule: str) -> str:
    from motionscale.scaling.table import COMPUTE_FROM_COLUMN

    if rule == COMPUTE_FROM_COLUMN:
        return "the runs table's compute column (each run's FLOPs spent, 3 x Appendix A forward FLOPs x examples)"
    return rule


def _cell(value) -> str:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return html.escape(str(value or ""))
    return _num(number)


def write_report(study_dir: str | Path, *, bootstrap: int = 200, formats=("png", "svg")) -> dict:
    """Fit the study's ``runs.csv`` and write ``DIR/report/`` (report.html, fits.json, figures)."""
    from motionscale.errors import ConfigError

    study_dir = Path(study_dir)
    runs_csv = study_dir / "runs.csv"
    if not runs_csv.exists():
        from motionscale.study.collect import collect_study

        if not (study_dir / "plan.json").exists():
            raise ConfigError(f"{study_dir}: no runs.csv and no plan.json (run `motionscale study run` first)")
        collect_study(study_dir)
    if any(f not in ("png", "svg", "pdf") for f in formats) or "png" not in formats:
        raise ConfigError(f"--formats must include png (embedded in the page) and only png, svg, pdf; got {','.join(formats)}")
    table = read_runs(runs_csv)
    fits, results = analyse(table, bootstrap=bootstrap)
    out = study_dir / REPORT_DIR
    figures = write_figures(results, table, out / "figures", formats)
    sections = collect_sections(study_dir, out / "figures", tuple(formats))
    fits["sections"] = {section.key: section.fits for section in sections}
    spec_path = study_dir / "spec.toml"
    spec_text = spec_path.read_text() if spec_path.exists() else "(no spec.toml in the study folder)"
    title = f"Scaling study report: {study_dir.resolve().name}"
    with atomic_write(out / "fits.json", "w") as handle:
        json.dump(fits, handle, indent=1)
    with atomic_write(out / "report.html", "w") as handle:
        handle.write(render_html(fits, figures, table, spec_text, title, sections))
    figures = figures + [p for section in sections for p in section.figures]
    return {"html": str(out / "report.html"), "fits": str(out / "fits.json"), "figures": [str(p) for p in figures],
            "figures_dir": str(out / "figures"), "warnings": fits["warnings"]}
