"""The study report's HTML page, and the building blocks every report section uses: what a
section is (:class:`ReportSection`), numbers and table cells formatted one way, tables, figures
embedded as data URIs (the page stays one self-contained file)."""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass, field
from pathlib import Path

from motionscale.errors import ConfigError
from motionscale.scaling.table import COMPUTE_FROM_COLUMN, RunsTable
from motionscale.study.fits import finite_rows, subset


@dataclass(frozen=True)
class ReportSection:
    """One follow-up analysis' part of the report (:mod:`motionscale.study.analyses`): a heading,
    its HTML body (tables, text), the figures to embed after the body, and the numbers that go
    into ``fits.json`` under ``sections.<key>``."""

    key: str
    title: str
    body_html: str
    figures: tuple[Path, ...] = ()
    captions: dict[str, str] = field(default_factory=dict)
    """Figure file stem -> caption."""
    fits: dict = field(default_factory=dict)


FIGURE_FORMATS = ("png", "svg", "pdf")
"""The formats the report's figures may be written in."""


def check_formats(formats: tuple[str, ...]) -> None:
    """Refuse figure ``formats`` without png (the page embeds the PNGs) or with a format other
    than :data:`FIGURE_FORMATS`."""
    if "png" not in formats or any(f not in FIGURE_FORMATS for f in formats):
        raise ConfigError(f"--formats must include png (embedded in the page) and only png, svg, pdf; "
                          f"got {','.join(formats)}")


def number(value, fmt: str = ".4g") -> str:
    """A number as ``fmt`` (a dash for a missing or non-finite one), any other value as escaped text."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return format(value, fmt) if isinstance(value, (int, float)) else html.escape(str(value))


def cell(value, missing: str = "–") -> str:
    """A table cell from a raw value (a CSV cell, say): a number written by :func:`number`, other
    text escaped, ``missing`` for an empty one."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        return html.escape(str(value or missing))
    return number(value)


def table_html(header: list[str], rows: list[list]) -> str:
    """An HTML table: ``header`` escaped, each cell a string (HTML as given) or a value written by
    :func:`number`."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c if isinstance(c, str) else number(c)}</td>" for c in row) + "</tr>"
                   for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def figure_html(path: Path, caption: str) -> str:
    """A PNG embedded as a data URI with its caption (the page stays one self-contained file)."""
    data = base64.b64encode(path.read_bytes()).decode()
    return (f'<figure><img class="figure" alt="{html.escape(path.stem)}" src="data:image/png;base64,{data}">'
            f"<figcaption><b>{html.escape(path.stem)}</b>: {html.escape(caption)} "
            f"(files: {html.escape(path.stem)}.png / .svg)</figcaption></figure>")


def section_html(section: ReportSection) -> str:
    """The section as HTML: heading, body, then its PNG figures."""
    figures = "".join(figure_html(p, section.captions.get(p.stem, p.stem)) for p in section.figures
                      if p.suffix == ".png")
    return f"<h2>{html.escape(section.title)}</h2>{section.body_html}{figures}"


def _exp(fit: dict | None) -> str:
    return "not fitted" if not fit else f"{fit['exponent']:.3f} ± {fit['error']:.3f}"


def _check(check: dict | None) -> str:
    if not check:
        return "not fitted"
    off = check["deviation_sigmas"]
    return f"{check['sum']:.3f} ± {check['error']:.3f}" + ("" if off is None else f" ({off:+.1f}σ from 1)")


def _check_note(check: dict | None) -> str:
    if not check:
        return ""
    return (f"γ = {check['flops_per_example_exponent']:.3f} ± {check['flops_per_example_exponent_error']:.3f} "
            f"(FLOPs per example against N over the runs); a + b = {check['a_plus_b']:.3f} ± "
            f"{check['a_plus_b_error']:.3f}, 1 + a (1 − γ) = {check['a_plus_b_implied']:.3f}: a + b = 1 only where "
            "C ∝ N D (docs/scaling.md)")


def render_html(fits: dict, figures: list[Path], captions: dict[str, str], table: RunsTable, spec_text: str,
                title: str, sections: list[ReportSection] = ()) -> str:
    """The self-contained page: headline exponents, warnings, band tables, figures (PNG embedded
    as data URIs, ``captions`` by file stem), group and open-loop fits, optimal sizes, parametric
    fit, the follow-up analyses' sections (``study.analyses``), runs table, spec."""
    parts = [f"<h1>{html.escape(title)}</h1>",
             f"<p>{fits['runs_finished']} of {fits['runs_total']} runs finished. Compute C: "
             f"{html.escape(_convention(fits['compute_convention']))}. Errors are 1σ; figure bands are ±3σ "
             f"(Appendix B).</p>"]
    loss = fits["loss_vs_compute"]
    parts.append("<h2>Headline</h2>" + table_html(["quantity", "exponent ± 1σ", "notes"], [
        ["N_opt ∝ C^a", _exp(fits["n_opt"]), "iso-FLOP vertices in ln N, power law in log space"],
        ["D_opt ∝ C^b", _exp(fits["d_opt"]), "iso-FLOP vertices in ln D (b is not assumed to be 1 - a)"],
        ["γ a + b = 1 (C = f(N) D, f ∝ N^γ)", _check(fits.get("exponent_check")), _check_note(fits.get("exponent_check"))],
        ["L_opt = a C^b", _exp(loss["without_constant"]), ""],
        ["L_opt = a C^b + L∞", _exp(loss["with_constant"]),
         "" if not loss["with_constant"] else f"L∞ = {number(loss['with_constant']['constant'])} ± "
                                              f"{number(loss['with_constant']['constant_error'], '.2g')}"],
    ]))
    flagged = fits["warnings"]
    parts.append("<h2>Flags and warnings</h2>" + ("<ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in flagged)
                                                  + "</ul>" if flagged else "<p>none</p>"))
    parts.append("<h2>Iso-FLOP bands</h2>" + table_html(
        ["budget C", "runs", "seeds", "seed σ L", "errors", "usable", "N_opt", "σ ln N", "D_opt", "σ ln D", "L_opt",
         "σ L", "N sampled", "flags"],
        [[b["budget"], b["runs"], b["seeds"], b["seed_sd"], number(b["error_model"]), "yes" if b["usable"] else "no",
          b["n_opt"], b["n_opt_sigma_ln"], b["d_opt"], b["d_opt_sigma_ln"], b["loss_opt"], b["loss_opt_sigma"],
          f"{number(b['params_range'][0], '.3g')} – {number(b['params_range'][1], '.3g')}",
          html.escape(", ".join(b["flags"] + [f"D: {f}" for f in b["d_flags"]]) or "–")] for b in fits["bands"]])
        + "<p>seeds: the most runs of one size; seed σ L: the pooled sd of the loss between a size's seeds; "
          "errors: the vertex errors' model (docs/scaling.md).</p>")
    rows = []
    for group, g in fits["groups"].items():
        rows.append([group, _exp(g["loss_vs_compute"]["without_constant"]), _exp(g["loss_vs_compute"]["with_constant"]),
                     _exp(g["n_opt"])])
    parts.append("<h2>Per agent group (validation loss)</h2>" + (table_html(
        ["group", "L_opt = a C^b: b", "with L∞: b", "N_opt exponent"], rows) if rows else "<p>no group fits</p>"))
    rows = [[m, _exp(o["metric_vs_compute"]["without_constant"]), _exp(o["metric_vs_compute"]["with_constant"]),
             _exp(o["n_opt"])] for m, o in fits["open_loop"].items()]
    parts.append("<h2>Open-loop metrics (§5.1)</h2>" + (table_html(
        ["metric", "optimum vs C: b", "with constant: b", "metric-optimal N exponent"], rows)
        if rows else "<p>no open-loop metrics in the runs table</p>") + _mode_scores(table))
    parts.append("<h3>Loss-optimal vs metric-optimal sizes</h3>" + table_html(
        ["budget C", "N_opt (loss)", "σ ln", "N_opt (minADE)", "σ ln", "N_opt (wADE)", "σ ln"],
        [[o["budget"], o["loss"], o["loss_sigma_ln"], o["min_ade"], o["min_ade_sigma_ln"], o["wade"],
          o["wade_sigma_ln"]] for o in fits["optimal_sizes"]]))
    p = fits["parametric"] or {}
    if "error" in p:
        parts.append(f"<h2>Parametric fit (approach 3)</h2><p>not made: {html.escape(p['error'])}</p>")
    elif p:
        parts.append("<h2>Parametric fit (approach 3)</h2>" + f"<p>L(N, D) = E + A/N^α + B/D^β, Huber δ = "
                     f"{p['huber_delta']:g}, {p['n_runs']} runs, errors: {html.escape(p['errors'])}, condition number "
                     f"{number(p['condition_number'], '.3g')}, converged: {p['converged']}</p>" + table_html(
                         ["parameter", "value", "σ"],
                         [[k, p[k], p.get(f"{k}_sigma")] for k in ("E", "A", "B", "alpha", "beta", "n_opt_exponent",
                                                                   "d_opt_exponent")]))
    parts.append("<h2>Figures</h2>")
    parts += [figure_html(path, captions.get(path.stem, path.stem)) for path in figures if path.suffix == ".png"]
    parts += [section_html(section) for section in sections]
    columns = [c for c in ("id", "status", "band", "layers", "width", "seed", "precision", "params", "examples",
                           "unique_examples", "epochs", "compute", "loss", "loss_av", "loss_vehicle",
                           "loss_pedestrian", "loss_cyclist", "min_ade", "wade", "wall_time_s", "error")
               if table.has(c)]
    parts.append("<h2>Runs</h2>" + table_html(columns, [[cell(table.raw[c][i], missing="") for c in columns]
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


def _mode_scores(table: RunsTable) -> str:
    """How the evaluated runs' mode probabilities were scored: plain shares (score temperature 1,
    the report's), or sharpened at the temperature the spec set."""
    if not table.has("score_temperature"):
        return ""
    # A run without open-loop metrics has an empty cell.
    rows = finite_rows(table, ("score_temperature",))
    temperatures = sorted(set(subset(table, rows).numeric("score_temperature").tolist()))
    if not temperatures:
        return ""
    if temperatures == [1.0]:
        return "<p>Mode probabilities: plain shares of the rollouts (score temperature 1, as the report).</p>"
    return ("<p>Mode probabilities: sharpened, score temperature " + ", ".join(f"{t:g}" for t in temperatures)
            + " (evaluation.score_temperature); the report uses plain shares.</p>")


def _convention(rule: str) -> str:
    if rule == COMPUTE_FROM_COLUMN:
        return "the runs table's compute column (each run's FLOPs spent, 3 x Appendix A forward FLOPs x examples)"
    return rule
