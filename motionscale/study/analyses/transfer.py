"""``study transfer``: cross-agent transfer (the report's §8, SPEC §8): how many observed miles
are worth one demonstrated mile.

``study transfer DIR`` (or ``study run`` when the spec has ``[transfer] enabled = true``), on a
study whose runs are done:

1. prepares the study's scenarios again with the AV excluded from the targets (``include_av =
   False``: the AV stays in the context, as an input) into ``transfer/data/shards`` — the same
   sources, example settings, validation fraction and so the same validation scenarios;
2. trains every run of every band again on those examples (the *without-AV* variant: the same
   shapes, budgets, recipe and warm-up, ids of their own) through the study's executors, in
   ``transfer/runs/<id>``: ``transfer/`` is a :class:`~motionscale.study.folder.StudyFolder` of
   its own (its ``plan.json``, ``data/``, ``runs/``);
3. evaluates every run of both variants zero-shot on the validation split of the study's own,
   AV-included shards (:func:`motionscale.evaluate.loss.evaluate_loss`; the AV group loss);
4. takes per variant and budget the compute-optimal run (lowest AV loss) and fits its AV loss
   against the training miles it saw — demonstrated + observed miles with the AV, observed miles
   without it (its demonstrated miles are zero) — and compares the two curves at equal loss
   (:func:`motionscale.scaling.isoloss.isoloss`): the ratio ``observed miles / miles with the AV``
   at each loss level is the number of observed miles one demonstrated mile is worth.

Outputs in ``transfer/``: ``transfer.csv`` (one row per run of both variants) and ``runs.json``
(the same rows), ``fits.json`` (the iso-loss result, the AV loss against compute of each variant,
the headline ratio, or why there is none), ``plan.json`` (the without-AV runs),
``zero_shot/<id>.json`` (each run's losses on the AV-included validation split). The study
report's transfer section (:func:`report_section`) reads them.
"""

from __future__ import annotations

import dataclasses
import html
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionscale.errors import ConfigError, DataError, SchemaError
from motionscale.io import read_json, write_json
from motionscale.settings import setting
from motionscale.study.analyses.rows import write_rows
from motionscale.study.folder import StudyFolder
from motionscale.study.page import ReportSection, number, table_html
from motionscale.study.plan import PlannedRun, plan_band, study_example_config
from motionscale.study.spec import StudySpec

NO_AV = "no-av"
"""The data variant of the runs trained without the AV in the targets."""
WITH_AV, WITHOUT_AV = "with_av", "without_av"
"""The variant labels of the transfer table."""
ZERO_SHOT_DIR = "zero_shot"
TABLE_CSV = "transfer.csv"
ROWS_JSON = "runs.json"
FITS_JSON = "fits.json"
X_NAME = "training miles"
Y_NAME = "AV loss (zero-shot, AV-included validation)"


@dataclass(frozen=True)
class TransferSettings:
    """How the without-AV runs are executed (the rest comes from the study's spec: its
    ``[transfer]`` section, recipe and execution)."""

    executor: str | None = setting(None, "override execution.executor", choices=("local", "slurm"))
    cluster: str | None = setting(None, "submitit cluster for --executor slurm", choices=("slurm", "local", "debug"))
    retry_failed: bool = setting(False, "run failed transfer runs again")


@dataclass(frozen=True)
class TransferResult:
    """What :func:`run` wrote and found."""

    table: Path
    fits_json: Path
    fits: dict
    runs: int
    done: int
    failed: int


def prepare_without_av(shards: Path, out: Path, *, workers: int, progress: bool = True) -> Path:
    """Prepare the scenarios of ``shards`` again into ``out`` with the same example settings but
    the AV excluded from the targets (resumes; a finished folder is returned as is)."""
    from motionscale.shards.prepare import prepare_again

    prepare_again(shards, out, lambda config: dataclasses.replace(config, include_av=False), workers=workers,
                  progress=progress)
    return out


def plan_transfer(spec: StudySpec, folder: StudyFolder) -> tuple[list[PlannedRun], list[PlannedRun]]:
    """``(runs with the AV, runs without it)``: the study's current plan in ``folder``, and the
    same shapes of every band (widenings included, the band's warm-up reference kept) planned on
    the without-AV data variant, without open-loop evaluation (only the AV loss is used)."""
    with_av = folder.current_plan(spec)
    example_config = study_example_config(spec)
    without_av = []
    for budget in sorted({r.budget_flops for r in with_av}):
        band = [r for r in with_av if r.budget_flops == budget]
        shapes = list(dict.fromkeys((r.layers, r.width, r.widening) for r in band))
        without_av += [dataclasses.replace(r, open_loop=False) for r in
                       plan_band(spec, budget, shapes, example_config, band[0].warmup_reference_steps, variant=NO_AV)]
    return with_av, without_av


def zero_shot_loss(run_dir: Path, shards: Path, cache: Path, batch_size: int) -> dict[str, float]:
    """The run's validation losses (overall and per agent group) on ``shards``, cached in ``cache``
    (recomputed when the shards' example config is another than the cached one's). The AV flag
    follows ``evaluate_loss``'s ``auto`` rule: hidden from the runs trained without the AV."""
    from motionscale.evaluate.loss import evaluate_loss
    from motionscale.shards import open_shards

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


def transfer_row(run: PlannedRun, runs_folder: StudyFolder, shards: Path, cache_dir: Path, batch_size: int) -> dict:
    """One row of the transfer table for ``run``, a run of ``runs_folder`` (the study's, or the
    without-AV runs' ``transfer/``)."""
    paths = runs_folder.run(run.id)
    variant = WITHOUT_AV if run.variant == NO_AV else WITH_AV
    row = {"variant": variant, "id": run.id, "status": runs_folder.run_state(run), "budget_flops": run.budget_flops,
           "layers": run.layers, "width": run.width, "seed": run.seed, "params": run.params,
           "compute": run.examples * run.train_flops_per_example, "examples": run.examples,
           "miles_demonstrated": None, "miles_observed": None, "miles": None, "loss_av": None, "loss": None,
           "own_val_loss": None, "compute_optimal": 0, "run_dir": str(paths.root)}
    if not paths.summary.exists():
        return row
    summary = read_json(paths.summary, "a run summary")
    demonstrated, observed = summary["miles_demonstrated_seen"], summary["miles_observed_seen"]
    if variant == WITHOUT_AV and demonstrated > 0:
        raise DataError(f"a run trained without the AV saw {demonstrated:.4g} demonstrated miles; its data "
                        f"holds AV targets", path=paths.summary)
    losses = zero_shot_loss(paths.root, shards, cache_dir / f"{run.id}.json", batch_size)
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


def run(folder: StudyFolder, settings: TransferSettings = TransferSettings(), *,
        progress: bool = True) -> TransferResult:
    """Run the transfer analysis of the study in ``folder`` (module docstring), with its spec."""
    import torch
    from tqdm import tqdm

    from motionscale.study.data import data_ready, shards_path, split_sizes
    from motionscale.study.executors import make_executor
    from motionscale.study.runner import execute_runs

    spec = folder.spec()
    runs_folder = StudyFolder(folder.transfer)
    executor_name = settings.executor or spec.execution.executor
    quiet = not progress
    say = (lambda text: print(text, flush=True)) if progress else (lambda text: None)
    with folder.lock():
        if not data_ready(spec, folder):
            raise ConfigError(f"{folder.root}: the study's data is not prepared; run `motionscale study run --out "
                              f"{folder.root}` first")
        shards = shards_path(spec, folder)
        with_av, without_av = plan_transfer(spec, folder)
        unfinished = [r.id for r in with_av if folder.run_state(r) in ("pending", "partial")]
        if unfinished:
            raise ConfigError(f"{folder.root}: {len(unfinished)} of the study's {len(with_av)} runs are not done "
                              f"(e.g. {unfinished[0]}); finish them with `motionscale study run --out {folder.root}`")
        say("== transfer: examples without the AV in the targets ==")
        workers = spec.data.workers or os.cpu_count() or 1
        no_av = prepare_without_av(shards, runs_folder.shards, workers=workers, progress=progress)
        unique, validation = split_sizes(no_av)
        runs_folder.write_plan(without_av, unique, validation)
        threads = spec.execution.threads_per_run or (os.cpu_count() or 1)
        states = runs_folder.run_states(without_av)
        say(f"== transfer runs: {len(without_av)} without the AV, {sum(s == 'done' for s in states.values())} done ==")
        execute_runs(spec, runs_folder, without_av, states, no_av,
                     make_executor(executor_name, spec, runs_folder, threads=threads, cluster=settings.cluster),
                     threads=threads, validation=validation, calibration=folder.calibration_file,
                     retry_failed=settings.retry_failed, quiet=quiet)
        say("== transfer: zero-shot evaluation on the AV-included validation split ==")
        if threads:
            torch.set_num_threads(threads)
        rows = []
        for planned, owner in tqdm([(r, folder) for r in with_av] + [(r, runs_folder) for r in without_av], unit="run",
                                   desc="zero-shot", disable=quiet):
            rows.append(transfer_row(planned, owner, shards, runs_folder.root / ZERO_SHOT_DIR,
                                     max(spec.recipe.batch, 64)))
        rows = mark_compute_optimal(rows)
        write_rows(runs_folder.root / TABLE_CSV, rows)
        write_json(runs_folder.root / ROWS_JSON, rows)
        _, fits = transfer_fits(rows, spec.transfer.levels)
        fits["shards"] = {"with_av": str(shards), "without_av": str(no_av)}
        write_json(runs_folder.root / FITS_JSON, fits)
    return TransferResult(table=runs_folder.root / TABLE_CSV, fits_json=runs_folder.root / FITS_JSON, fits=fits,
                          runs=len(rows), done=sum(r["status"] == "done" for r in rows),
                          failed=sum(r["status"] == "failed" for r in rows))


def headline_text(fits: dict) -> str:
    """The result in one sentence: the ratio with its 1-sigma range, or why there is none."""
    head = fits.get("headline")
    if not head:
        return f"no iso-loss ratio: {fits.get('error', 'no result')}"
    low, high = head["ratio_1sigma"]
    return (f"at AV loss {head['loss_av']:.4f}, {head['ratio']:.3g} observed miles (1-sigma {low:.3g}–{high:.3g}) "
            f"reach the AV loss of one mile trained with the AV: 10 observed ~ "
            f"{head['demonstrated_per_10_observed']:.3g} demonstrated")


def _plot_loss_vs_compute(rows: list[dict], fits: dict, path: Path) -> Path:
    """The AV loss of every run of both variants against training compute, the compute-optimal
    ones marked, with the ``a C^b`` fits."""
    from motionscale.viz.figures import pyplot, save_plot

    plt = pyplot()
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
    return save_plot(fig, path)


def _runs_table(rows: list[dict]) -> str:
    """Every run of both variants, the compute-optimal ones in bold."""
    body = []
    for r in sorted(rows, key=lambda r: (r["variant"], r["budget_flops"], r["params"])):
        cells = [html.escape(r["variant"]), number(r["budget_flops"], ".3g"), str(r["layers"]), str(r["width"]),
                 str(r["params"]), number(r["miles"]), number(r["loss_av"], ".4f"), number(r["loss"], ".4f"),
                 html.escape(r["status"])]
        body.append([f"<b>{c}</b>" for c in cells] if r["compute_optimal"] else cells)
    return (table_html(["variant", "budget", "L", "d", "params", "miles", "AV loss", "loss", "status"], body)
            + "<p>Bold: the compute-optimal run of its variant and budget (lowest AV loss).</p>")


def report_section(folder: StudyFolder, figures_dir: Path, formats: tuple[str, ...]) -> ReportSection | None:
    """The transfer section of the study report from the folder's ``transfer/`` (None when
    ``study transfer`` has not been run): the headline, the iso-loss levels, the runs and the
    figures."""
    from motionscale.scaling.plots import plot_isoloss

    root = folder.transfer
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
        body += table_html(["AV loss", "miles with AV", "observed miles", "ratio", "σ(ln ratio)"],
                           [[number(lv["loss"], ".4f"), lv["x_a"], lv["x_b"], lv["ratio"], lv["ratio_sigma_ln"]]
                            for lv in fits["isoloss"]["levels"]])
    body += _runs_table(rows)
    return ReportSection(key="transfer", title="Cross-agent transfer (observed vs demonstrated miles)",
                         body_html=body, figures=tuple(figures), captions=captions, fits=fits)
