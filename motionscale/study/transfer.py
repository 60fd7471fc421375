"""Cross-agent transfer (the report's §8, SPEC §8): how many observed miles are worth one
demonstrated mile.

``study transfer DIR`` (or ``study run`` when the spec has ``[transfer] enabled = true``), on a
study whose runs are done:

1. prepares the study's scenarios again with the AV excluded from the targets (``include_av =
   False``: the AV stays in the context, as an input) into ``DIR/transfer/data/shards`` — the same
   sources, example settings, validation fraction and so the same validation scenarios;
2. trains every run of every band again on those examples (the *without-AV* variant: the same
   shapes, budgets, recipe and warm-up, ids of their own) through the study's executors, in
   ``DIR/transfer/runs/<id>``;
3. evaluates every run of both variants zero-shot on the validation split of the study's own,
   AV-included shards (:func:`motionscale.evaluate.loss.evaluate_loss`; the AV group loss);
4. takes per variant and budget the compute-optimal run (lowest AV loss) and fits its AV loss
   against the training miles it saw — demonstrated + observed miles with the AV, observed miles
   without it (its demonstrated miles are zero) — and compares the two curves at equal loss
   (:func:`motionscale.scaling.isoloss.isoloss`): the ratio ``observed miles / miles with the AV``
   at each loss level is the number of observed miles one demonstrated mile is worth.

Outputs in ``DIR/transfer/``: ``transfer.csv`` (one row per run of both variants) and
``runs.json`` (the same rows), ``fits.json`` (the iso-loss result, the AV loss against compute
of each variant, the headline ratio, or why there is none), ``plan.json`` (the without-AV runs),
``zero_shot/<id>.json`` (each run's losses on the AV-included validation split). The study
report's transfer section (:func:`report_section`) reads them.
"""

from __future__ import annotations

import dataclasses
import html
import math
import os
from pathlib import Path

import numpy as np

from motionscale.errors import ConfigError, DataError, SchemaError
from motionscale.io import read_json, write_json
from motionscale.study.plan import RUNS_DIR, PlannedRun, example_config, plan_band
from motionscale.study.spec import StudySpec

NO_AV = "no-av"
"""The data variant of the runs trained without the AV in the targets."""
WITH_AV, WITHOUT_AV = "with_av", "without_av"
"""The variant labels of the transfer table."""
TRANSFER_DIR = "transfer"
DATA_SHARDS = "data/shards"
ZERO_SHOT_DIR = "zero_shot"
TABLE_CSV = "transfer.csv"
ROWS_JSON = "runs.json"
FITS_JSON = "fits.json"
PLAN_JSON = "plan.json"
X_NAME = "training miles"
Y_NAME = "AV loss (zero-shot, AV-included validation)"


def transfer_dir(study_dir: Path) -> Path:
    """The folder the analysis writes: ``DIR/transfer``."""
    return Path(study_dir) / TRANSFER_DIR


def prepare_without_av(shards: Path, out: Path, *, workers: int, quiet: bool) -> Path:
    """Prepare the scenarios of ``shards`` again into ``out`` with the same example settings but
    the AV excluded from the targets (resumes; a finished folder is returned as is)."""
    from motionscale.shards.prepare import prepare_again

    prepare_again(shards, out, lambda config: dataclasses.replace(config, include_av=False), workers=workers,
                  progress=not quiet)
    return out


def plan_transfer(spec: StudySpec, study_dir: Path) -> tuple[list[PlannedRun], list[PlannedRun]]:
    """``(runs with the AV, runs without it)``: the study's current plan, and the same shapes of
    every band (widenings included, the band's warm-up reference kept) planned on the without-AV
    data variant, without open-loop evaluation (only the AV loss is used)."""
    from motionscale.study.folder import StudyFolder

    with_av = StudyFolder(study_dir).current_plan(spec)
    examples = example_config(spec)
    without_av = []
    for budget in sorted({r.budget_flops for r in with_av}):
        band = [r for r in with_av if r.budget_flops == budget]
        shapes = list(dict.fromkeys((r.layers, r.width, r.widening) for r in band))
        without_av += [dataclasses.replace(r, open_loop=False) for r in
                       plan_band(spec, budget, shapes, examples, band[0].warmup_reference_steps, variant=NO_AV)]
    return with_av, without_av


def zero_shot_loss(run_dir: Path, shards: Path, cache: Path, batch_size: int) -> dict[str, float]:
    """The run's validation losses (overall and per agent group) on ``shards``, cached in ``cache``
    (recomputed when the shards' example config is another than the cached one's). The AV flag
    follows ``evaluate_loss``'s ``auto`` rule: hidden from the runs trained without the AV."""
    from motionscale.shards import open_shards
    from motionscale.evaluate.loss import evaluate_loss

    config_hash = open_shards(shards).config_hash
    if cache.exists():
        cached = read_json(cache, "a zero-shot loss record")
        if cached.get("shards_config_hash") == config_hash and cached.get("av_flag_rule") == "auto":
            return cached["loss"]
    result = evaluate_loss(run_dir, shards, split="validation", batch_size=batch_size, av_flag="auto")
    write_json(cache, {"run_dir": str(run_dir), "shards": str(shards), "shards_config_hash": config_hash,
                       "av_flag_rule": "auto", "av_flag": result["av_flag"], "examples": result["examples"],
                       "loss": result["loss"]})
    return result["loss"]


def _finite(value) -> float | None:
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def transfer_row(run: PlannedRun, root: Path, shards: Path, cache_dir: Path, batch_size: int) -> dict:
    """One row of the transfer table for ``run`` (directory ``root/runs/<id>``)."""
    from motionscale.study.folder import StudyFolder

    run_dir = root / RUNS_DIR / run.id
    variant = WITHOUT_AV if run.variant == NO_AV else WITH_AV
    row = {"variant": variant, "id": run.id, "status": StudyFolder(root).run_state(run),
           "budget_flops": run.budget_flops,
           "layers": run.layers, "width": run.width, "seed": run.seed, "params": run.params,
           "compute": run.examples * run.train_flops_per_example, "examples": run.examples,
           "miles_demonstrated": None, "miles_observed": None, "miles": None, "loss_av": None, "loss": None,
           "own_val_loss": None, "compute_optimal": 0, "run_dir": str(run_dir)}
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        return row
    summary = read_json(summary_path, "a run summary")
    demonstrated, observed = summary["miles_demonstrated_seen"], summary["miles_observed_seen"]
    if variant == WITHOUT_AV and demonstrated > 0:
        raise DataError(f"a run trained without the AV saw {demonstrated:.4g} demonstrated miles; its data "
                        f"holds AV targets", path=summary_path)
    losses = zero_shot_loss(run_dir, shards, cache_dir / f"{run.id}.json", batch_size)
    row.update({
        "compute": summary["flops_spent"], "examples": summary["examples_seen"],
        "miles_demonstrated": demonstrated, "miles_observed": observed,
        # The report's abscissas: every mile trained on with the AV, the observed miles without.
        "miles": demonstrated + observed if variant == WITH_AV else observed,
        "loss_av": _finite(losses.get("val_loss_av")), "loss": _finite(losses.get("val_loss")),
        "own_val_loss": _finite(summary.get("val_loss")),
    })
    return row


def mark_compute_optimal(rows: list[dict]) -> list[dict]:
    """Flag per variant and budget the shape with the lowest AV loss (mean over its seeds) as
    ``compute_optimal``; rows without an AV loss are never picked."""
    groups: dict[tuple, dict[tuple, list[dict]]] = {}
    for row in rows:
        if row["loss_av"] is not None and row["miles"]:
            groups.setdefault((row["variant"], row["budget_flops"]), {}).setdefault(
                (row["layers"], row["width"]), []).append(row)
    for shapes in groups.values():
        best = min(shapes.values(), key=lambda rs: float(np.mean([r["loss_av"] for r in rs])))
        for row in best:
            row["compute_optimal"] = 1
    return rows


def frontier(rows: list[dict], variant: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(compute, miles, AV loss)`` of a variant's compute-optimal shapes, seeds averaged, by budget."""
    by_budget: dict[float, list[dict]] = {}
    for row in rows:
        if row["variant"] == variant and row["compute_optimal"]:
            by_budget.setdefault(row["budget_flops"], []).append(row)
    budgets = sorted(by_budget)

    def mean(key: str) -> np.ndarray:
        return np.array([np.mean([r[key] for r in by_budget[b]]) for b in budgets], np.float64)

    return mean("compute"), mean("miles"), mean("loss_av")


def transfer_fits(rows: list[dict], levels: int):
    """``(IsolossResult or None, fits dict)`` from the table's compute-optimal rows: A = with the AV
    (all training miles), B = without it (observed miles); the ratio ``x_B / x_A`` per loss level.
    The dict holds the AV loss against compute of both variants (``a C^b``), the iso-loss result,
    and the ``headline`` (the ratio at the middle level) — or ``error`` saying why there is none."""
    from motionscale.scaling.isoloss import isoloss
    from motionscale.scaling.powerlaw import fit_power_law

    fits: dict = {"x": X_NAME, "y": Y_NAME, "a": WITH_AV, "b": WITHOUT_AV,
                  "ratio": "observed miles (trained without the AV) per mile trained with the AV, at equal AV loss",
                  "compute_optimal_runs": {}, "av_loss_vs_compute": {}}
    points = {}
    for variant in (WITH_AV, WITHOUT_AV):
        compute, miles, loss = frontier(rows, variant)
        points[variant] = (miles, loss)
        fits["compute_optimal_runs"][variant] = [
            {"compute": float(c), "miles": float(m), "loss_av": float(y)} for c, m, y in zip(compute, miles, loss)]
        if len(compute) >= 3 and np.ptp(np.log(compute)) > 0:
            fits["av_loss_vs_compute"][variant] = fit_power_law(compute, loss, with_constant=False).to_dict()
    try:
        result = isoloss(*points[WITH_AV], *points[WITHOUT_AV], n_levels=levels, x_name=X_NAME, y_name=Y_NAME,
                         paths=("with AV (demonstrated + observed miles)", "without AV (observed miles)"))
    except (DataError, SchemaError) as exc:
        fits["error"] = str(exc)
        return None, fits
    fits["isoloss"] = result.to_dict()
    middle = result.levels[len(result.levels) // 2]
    if middle["ratio"] is None:
        fits["error"] = (f"the iso-loss ratio at AV loss {middle['loss']:.4g} is undefined (a level beyond a "
                         "fitted asymptote)")
        return result, fits
    sigma = middle["ratio_sigma_ln"]
    fits["headline"] = {
        "loss_av": middle["loss"], "ratio": middle["ratio"], "ratio_sigma_ln": sigma,
        "ratio_1sigma": [middle["ratio"] * math.exp(-sigma), middle["ratio"] * math.exp(sigma)],
        "demonstrated_per_10_observed": 10.0 / middle["ratio"],
        "ratio_over_levels": [r["ratio"] for r in result.levels if r["ratio"] is not None],
    }
    return result, fits


def run_transfer(spec: StudySpec, study_dir: Path, *, executor: str | None = None, cluster: str | None = None,
                 retry_failed: bool = False, quiet: bool = False) -> dict:
    """Run the transfer analysis of the study in ``study_dir`` (module docstring); returns the
    output paths, the runs' counts and the fits."""
    import torch
    from tqdm import tqdm

    from motionscale.scaling.table import write_runs_csv
    from motionscale.study.data import data_ready, shards_path, split_sizes
    from motionscale.study.executors import make_executor
    from motionscale.study.folder import StudyFolder
    from motionscale.study.runner import execute_runs

    study_dir = Path(study_dir)
    root = transfer_dir(study_dir)
    executor = executor or spec.execution.executor
    say = (lambda text: None) if quiet else (lambda text: print(text, flush=True))
    with StudyFolder(study_dir).lock():
        if not data_ready(spec, study_dir):
            raise ConfigError(f"{study_dir}: the study's data is not prepared; run `motionscale study run --out "
                              f"{study_dir}` first")
        shards = shards_path(spec, study_dir)
        with_av, without_av = plan_transfer(spec, study_dir)
        unfinished = [r.id for r in with_av if StudyFolder(study_dir).run_state(r) in ("pending", "partial")]
        if unfinished:
            raise ConfigError(f"{study_dir}: {len(unfinished)} of the study's {len(with_av)} runs are not done "
                              f"(e.g. {unfinished[0]}); finish them with `motionscale study run --out {study_dir}`")
        say("== transfer: examples without the AV in the targets ==")
        workers = spec.data.workers or os.cpu_count() or 1
        no_av = prepare_without_av(shards, root / DATA_SHARDS, workers=workers, quiet=quiet)
        unique, validation = split_sizes(no_av)
        write_json(root / PLAN_JSON, {"runs": [r.to_dict() for r in without_av], "unique_train_examples": unique,
                                      "validation_examples": validation})
        threads = spec.execution.threads_per_run or (os.cpu_count() or 1)
        device = "cuda" if executor == "local" and torch.cuda.is_available() else "cpu"
        states = StudyFolder(root).run_states(without_av)
        say(f"== transfer runs: {len(without_av)} without the AV, {sum(s == 'done' for s in states.values())} done ==")
        runs_folder = StudyFolder(root)
        execute_runs(spec, runs_folder, without_av, states, no_av,
                     make_executor(executor, spec, runs_folder, threads=threads, cluster=cluster),
                     threads=threads, device=device, validation=validation,
                     calibration=StudyFolder(study_dir).calibration_file, retry_failed=retry_failed, quiet=quiet)
        say("== transfer: zero-shot evaluation on the AV-included validation split ==")
        if threads:
            torch.set_num_threads(threads)
        rows = []
        for run, parent in tqdm([(r, study_dir) for r in with_av] + [(r, root) for r in without_av], unit="run",
                                desc="zero-shot", disable=quiet):
            rows.append(transfer_row(run, parent, shards, root / ZERO_SHOT_DIR, max(spec.recipe.batch, 64)))
        rows = mark_compute_optimal(rows)
        write_runs_csv(root / TABLE_CSV, {k: ["" if r[k] is None else r[k] for r in rows] for k in rows[0]})
        write_json(root / ROWS_JSON, rows)
        _, fits = transfer_fits(rows, spec.transfer.levels)
        fits["shards"] = {"with_av": str(shards), "without_av": str(no_av)}
        write_json(root / FITS_JSON, fits)
    return {"table": str(root / TABLE_CSV), "fits_path": str(root / FITS_JSON), "fits": fits,
            "runs": len(rows), "done": sum(r["status"] == "done" for r in rows),
            "failed": sum(r["status"] == "failed" for r in rows)}


def headline_text(fits: dict) -> str:
    """The result in one sentence: the ratio with its 1-sigma range, or why there is none."""
    head = fits.get("headline")
    if not head:
        return f"no iso-loss ratio: {fits.get('error', 'no result')}"
    low, high = head["ratio_1sigma"]
    return (f"at AV loss {head['loss_av']:.4f}, {head['ratio']:.3g} observed miles (1-sigma {low:.3g}–{high:.3g}) "
            f"reach the AV loss of one mile trained with the AV: 10 observed ~ "
            f"{head['demonstrated_per_10_observed']:.3g} demonstrated")


# ---------------------------------------------------------------------------------------------
# The report section (study.sections)


def _plot_loss_vs_compute(rows: list[dict], fits: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from motionscale.viz.figures import save_figure

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for variant, color, label in ((WITH_AV, "tab:blue", "trained with the AV"),
                                  (WITHOUT_AV, "tab:orange", "trained without the AV (zero-shot)")):
        done = [r for r in rows if r["variant"] == variant and r["loss_av"] is not None]
        ax.scatter([r["compute"] for r in done], [r["loss_av"] for r in done], color=color, s=12, alpha=0.35)
        compute, _, loss = frontier(rows, variant)
        ax.plot(compute, loss, "o", color=color, label=f"{label}, compute-optimal")
        fit = fits["av_loss_vs_compute"].get(variant)
        if fit:
            grid = np.geomspace(compute.min(), compute.max(), 100)
            ax.plot(grid, fit["prefactor"] * grid ** fit["exponent"], color=color, lw=1,
                    label=f"a C^b, b = {fit['exponent']:.3f} ± {fit['exponent_sigma']:.3f}")
    ax.set_xscale("log")
    ax.set_xlabel("training compute C [FLOPs]")
    ax.set_ylabel(Y_NAME)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path, dpi=130, bbox_inches="tight")


def _table_html(rows: list[dict]) -> str:
    head = ("variant", "budget", "L", "d", "params", "miles", "AV loss", "loss", "status")
    body = []
    for r in sorted(rows, key=lambda r: (r["variant"], r["budget_flops"], r["params"])):
        cells = (r["variant"], f"{r['budget_flops']:.3g}", r["layers"], r["width"], r["params"],
                 "–" if r["miles"] is None else f"{r['miles']:.4g}",
                 "–" if r["loss_av"] is None else f"{r['loss_av']:.4f}",
                 "–" if r["loss"] is None else f"{r['loss']:.4f}", r["status"])
        style = ' style="font-weight:bold"' if r["compute_optimal"] else ""
        body.append(f"<tr{style}>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in cells) + "</tr>")
    return ("<table><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>" + "".join(body) + "</table>"
            "<p>Bold: the compute-optimal run of its variant and budget (lowest AV loss).</p>")


def report_section(study_dir: Path, figures_dir: Path, formats: tuple[str, ...]):
    """The transfer section of the study report (``study.sections``), or None when ``study
    transfer`` has not been run in ``study_dir``."""
    from motionscale.scaling.plots import plot_isoloss
    from motionscale.study.sections import ReportSection

    root = transfer_dir(study_dir)
    if not (root / FITS_JSON).exists() or not (root / ROWS_JSON).exists():
        return None
    fits = read_json(root / FITS_JSON, "the transfer fits")
    rows = read_json(root / ROWS_JSON, "the transfer runs")
    figures_dir = Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    figures = [_plot_loss_vs_compute(rows, fits, figures_dir / f"transfer_loss_vs_compute.{fmt}") for fmt in formats]
    captions = {"transfer_loss_vs_compute": "AV loss (zero-shot on the AV-included validation split) against "
                                            "training compute, with and without the AV in the training targets"}
    # The fit objects the iso-loss figure draws, from the same rows by the same function as fits.json.
    result = transfer_fits(rows, len(fits["isoloss"]["levels"]))[0] if fits.get("isoloss") else None
    if result is not None:
        (figures_dir / "transfer").mkdir(exist_ok=True)
        figures += plot_isoloss(result, figures_dir / "transfer", a_xy=frontier(rows, WITH_AV)[1:],
                                b_xy=frontier(rows, WITHOUT_AV)[1:])
        captions["isoloss"] = ("left: AV loss of the compute-optimal runs against training miles (with the AV: "
                               "demonstrated + observed; without: observed) with a C^b + L fits (±3σ); right: the "
                               "observed miles that reach the AV loss of the miles trained with the AV (±3σ)")
    body = f"<p>{html.escape(headline_text(fits))}.</p>"
    if fits.get("isoloss"):
        body += ("<table><tr><th>AV loss</th><th>miles with AV</th><th>observed miles</th><th>ratio</th>"
                 "<th>σ(ln ratio)</th></tr>" + "".join(
                     f"<tr><td>{lv['loss']:.4f}</td><td>{_fmt(lv['x_a'])}</td><td>{_fmt(lv['x_b'])}</td>"
                     f"<td>{_fmt(lv['ratio'])}</td><td>{_fmt(lv['ratio_sigma_ln'])}</td></tr>"
                     for lv in fits["isoloss"]["levels"]) + "</table>")
    body += _table_html(rows)
    return ReportSection(key="transfer", title="Cross-agent transfer (observed vs demonstrated miles)",
                         body_html=body, figures=tuple(figures), captions=captions, fits=fits)


def _fmt(value) -> str:
    return "–" if value is None else f"{value:.4g}"
