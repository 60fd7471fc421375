"""``study transfer``: cross-agent transfer (the report's §8, SPEC §8): how many observed miles
are worth one demonstrated mile.

``study transfer DIR`` (or ``study run`` when the spec has ``[transfer] enabled = true``), on a
study whose runs are done:

1. prepares the study's scenarios again with the AV excluded from the targets (``include_av =
   False``: the AV stays in the context, as an input) into ``transfer/data/shards`` — the same
   sources, example settings, validation fraction and so the same validation scenarios;
2. takes per budget the main study's compute-optimal shape
   (:func:`~motionscale.study.analyses.selection.compute_optimal` on its validation loss, the
   choice ``study inference`` and ``closedloop`` make) and trains it again, once per seed, on
   those examples (the *without-AV* variant: the same budget, recipe and warm-up reference, ids of
   their own) through the study's executors, in ``transfer/runs/<id>``: ``transfer/`` is a
   :class:`~motionscale.study.folder.StudyFolder` of its own (its ``plan.json``, ``data/``,
   ``runs/``);
3. evaluates the chosen runs of both variants zero-shot on the validation split of the study's
   own, AV-included shards (:func:`motionscale.evaluate.loss.evaluate_loss`; the AV group loss);
4. averages each (variant, budget) point over its seeds and fits the AV loss against training
   miles in two readings (:data:`WITH_AV_X`) — ``demonstrated``: the with-AV points at the AV's
   own miles they saw; ``all_miles``: at every mile they saw; the without-AV points always at
   their observed miles — and compares the two curves at equal loss
   (:func:`motionscale.scaling.isoloss.isoloss`): the ratio of observed miles to the with-AV
   curve's miles at each loss level. With seeds the points carry the seeds' standard error
   (:func:`seed_error`) and the fits' covariances are widened by ``max(1, chi2/dof)``.

Outputs in ``transfer/``: ``transfer.csv`` (one row per run of both variants: every main-study run,
the chosen ones marked and evaluated, the others with their losses left empty) and ``runs.json``
(the same rows), ``fits.json`` (both readings, the headline of ``transfer.abscissa``'s, the points
and their error model, the AV loss against compute of each variant), ``plan.json`` (the without-AV
runs), ``zero_shot/<id>.json`` (each chosen run's losses on the AV-included validation split). The
study report's transfer section (:func:`report_section`) reads them.
"""

from __future__ import annotations

import dataclasses
import html
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionscale.errors import ConfigError, DataError, SchemaError
from motionscale.io import read_json, write_json
from motionscale.settings import setting
from motionscale.study.analyses.rows import write_rows
from motionscale.study.analyses.selection import AT_VERTEX, compute_optimal
from motionscale.study.folder import StudyFolder
from motionscale.study.page import ReportSection, number, table_html
from motionscale.study.plan import PlannedRun, plan_band, study_example_config
from motionscale.study.spec import TRANSFER_READINGS, StudySpec

NO_AV = "no-av"
"""The data variant of the runs trained without the AV in the targets."""
WITH_AV, WITHOUT_AV = "with_av", "without_av"
"""The variant labels of the transfer table."""
ZERO_SHOT_DIR = "zero_shot"
TABLE_CSV = "transfer.csv"
ROWS_JSON = "runs.json"
FITS_JSON = "fits.json"
Y_NAME = "AV loss (zero-shot, AV-included validation)"
WITH_AV_X = {"demonstrated": "miles_demonstrated", "all_miles": "miles"}
"""Per reading, the transfer-table column the with-AV points stand at; the without-AV points stand
at ``miles_observed`` in both (all they saw: their demonstrated miles are zero)."""
WITH_AV_MILES = {"demonstrated": "demonstrated mile", "all_miles": "mile seen with the AV"}
"""Per reading, what one unit of the with-AV curve's abscissa is."""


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


@dataclass(frozen=True)
class OptimalShape:
    """The main study's compute-optimal shape of one budget, and why it was chosen."""

    budget_flops: float
    layers: int
    width: int
    widening: int
    reason: str

    @property
    def bracketed(self) -> bool:
        """Whether the shape sits at its band's bracketed iso-FLOP vertex: a compute-optimal model
        the study found, not the lowest-loss edge of a band whose optimum lies outside its sizes."""
        return self.reason.startswith(AT_VERTEX)


def optimal_shapes(rows: list[dict]) -> list[OptimalShape]:
    """Per budget (increasing), the shape of the finished run that
    :func:`~motionscale.study.analyses.selection.compute_optimal` picks from the study's runs-table
    rows (:func:`~motionscale.study.collect.study_rows`): nearest the band's iso-FLOP vertex of the
    validation loss, or the band's lowest-loss run where none is bracketed. Never the AV loss."""
    picks = compute_optimal([row for row in rows if row["status"] == "done"])
    return sorted((OptimalShape(float(row["budget_flops"]), int(row["layers"]), int(row["width"]),
                                int(row["widening"]), reason) for row, reason in picks),
                  key=lambda shape: shape.budget_flops)


def plan_without_av(spec: StudySpec, with_av: list[PlannedRun], shapes: list[OptimalShape]) -> list[PlannedRun]:
    """The without-AV runs: each of ``shapes`` at its budget, once per seed of the spec, planned
    on the without-AV data variant with its band's warm-up reference in ``with_av`` (the study's
    plan), so its steps, recipe and warm-up are those of the with-AV runs of that shape; without
    open-loop evaluation (only the AV loss is used)."""
    example_config = study_example_config(spec)
    runs = []
    for shape in shapes:
        reference = next(r.warmup_reference_steps for r in with_av if r.budget_flops == shape.budget_flops)
        runs += [dataclasses.replace(r, open_loop=False) for r in
                 plan_band(spec, shape.budget_flops, [(shape.layers, shape.width, shape.widening)], example_config,
                           reference, variant=NO_AV)]
    return runs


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


def transfer_row(run: PlannedRun, runs_folder: StudyFolder, shards: Path, cache_dir: Path, batch_size: int,
                 reason: str, bracketed: bool = False) -> dict:
    """One row of the transfer table for ``run``, a run of ``runs_folder`` (the study's, or the
    without-AV runs' ``transfer/``): ``reason`` says why it is a compute-optimal run, evaluated
    zero-shot; a run with none (an unchosen shape of the main study) keeps its losses None;
    ``bracketed``: its shape is at its band's bracketed vertex (:attr:`OptimalShape.bracketed`)."""
    paths = runs_folder.run(run.id)
    variant = WITHOUT_AV if run.variant == NO_AV else WITH_AV
    row = {"variant": variant, "id": run.id, "status": runs_folder.run_state(run), "budget_flops": run.budget_flops,
           "layers": run.layers, "width": run.width, "seed": run.seed, "params": run.params,
           "compute": run.examples * run.train_flops_per_example, "examples": run.examples,
           "miles_demonstrated": None, "miles_observed": None, "miles": None, "loss_av": None, "loss": None,
           "own_val_loss": None, "compute_optimal": int(bool(reason)), "reason": reason,
           "bracketed": int(bracketed), "run_dir": str(paths.root)}
    if not paths.summary.exists():
        return row
    summary = read_json(paths.summary, "a run summary")
    demonstrated, observed = summary["miles_demonstrated_seen"], summary["miles_observed_seen"]
    if variant == WITHOUT_AV and demonstrated > 0:
        raise DataError(f"a run trained without the AV saw {demonstrated:.4g} demonstrated miles; its data "
                        f"holds AV targets", path=paths.summary)
    row.update({"compute": summary["flops_spent"], "examples": summary["examples_seen"],
                "miles_demonstrated": demonstrated, "miles_observed": observed, "miles": demonstrated + observed,
                "own_val_loss": _finite(summary.get("val_loss"))})
    if reason:
        losses = zero_shot_loss(paths.root, shards, cache_dir / f"{run.id}.json", batch_size)
        row.update({"loss_av": _finite(losses.get("val_loss_av")), "loss": _finite(losses.get("val_loss"))})
    return row


POINT_MEANS = ("compute", "miles_demonstrated", "miles_observed", "miles", "loss_av")
"""The columns a point of a transfer curve averages over its seeds."""


def frontier(rows: list[dict], variant: str) -> list[dict]:
    """Per budget (increasing), the point of a variant's compute-optimal runs that have an AV loss:
    its shape, reason, run ids, ``seeds`` (their count), the mean over them of each of
    :data:`POINT_MEANS`, and ``loss_av_sd``, the seeds' sample SD of the AV loss (None with one)."""
    by_budget: dict[float, list[dict]] = {}
    for row in rows:
        if row["variant"] == variant and row["compute_optimal"] and row["loss_av"] is not None:
            by_budget.setdefault(row["budget_flops"], []).append(row)
    points = []
    for budget in sorted(by_budget):
        runs = by_budget[budget]
        losses = [r["loss_av"] for r in runs]
        points.append({"budget_flops": budget, "layers": runs[0]["layers"], "width": runs[0]["width"],
                       "reason": runs[0].get("reason", ""), "bracketed": bool(runs[0].get("bracketed", 0)),
                       "ids": [r["id"] for r in runs], "seeds": len(runs),
                       **{key: float(np.mean([r[key] for r in runs])) for key in POINT_MEANS},
                       "loss_av_sd": float(np.std(losses, ddof=1)) if len(runs) > 1 else None})
    return points


def fitted_points(rows: list[dict], rule: str) -> tuple[dict[str, list[dict]], list[float]]:
    """``(points, left out)``: both variants' :func:`frontier` points the fits use — ``all``
    budgets, or (``bracketed``) the budgets whose shape is at its band's bracketed vertex, the
    compute-optimal models the study found (the with-AV point decides for both variants) — and
    the budgets of the with-AV points not used."""
    points = {variant: frontier(rows, variant) for variant in (WITH_AV, WITHOUT_AV)}
    if rule == "all":
        return points, []
    left_out = [p["budget_flops"] for p in points[WITH_AV] if not p["bracketed"]]
    return {variant: [p for p in curve if p["budget_flops"] not in left_out]
            for variant, curve in points.items()}, left_out


def column(points: list[dict], key: str) -> np.ndarray:
    """One value of each point, as floats."""
    return np.array([point[key] for point in points], np.float64)


def seed_error(points: list[dict]) -> tuple[np.ndarray | None, dict]:
    """``(sigma per point or None, error model)`` of a curve's seed-mean AV losses.

    With any point of two seeds or more: ``sigma_i = s / sqrt(n_i)``, the standard error of point
    i's mean from the within-point SD ``s`` pooled over the points (``sum (n_i - 1) sd_i^2 /
    sum (n_i - 1)``: two seeds give a very noisy SD of their own); the fits then widen their
    covariance by ``max(1, chi2/dof)``, so scatter beyond the seed noise still counts. Otherwise
    (one seed each, or seeds that agree exactly) no sigma: unit weights and the covariance scaled
    by chi2/dof, the noise estimated from the curve."""
    seeds = column(points, "seeds")
    dof = int(np.sum(seeds - 1))
    squares = sum((p["seeds"] - 1) * p["loss_av_sd"] ** 2 for p in points if p["seeds"] > 1)
    pooled = math.sqrt(squares / dof) if dof else 0.0
    if not pooled > 0:
        return None, {"model": "residuals", "text": "unit weights, covariance scaled by chi2/dof (no seed spread)"}
    return pooled / np.sqrt(seeds), {
        "model": "seeds", "pooled_sd": pooled, "dof": dof,
        "text": "sigma_i = pooled within-point SD / sqrt(seeds_i); covariance widened by max(1, chi2/dof) (Birge)"}


def equal_compute_excess(rows: list[dict]) -> list[dict]:
    """Per budget both variants reached with the same shape, the without-AV runs' AV loss minus
    the with-AV runs', paired by seed (the same shape, steps, initialisation and data order; only
    the AV's trajectories left out of the targets): what they cost at equal compute, no fit
    involved. ``excess`` is the mean of the paired differences, ``sigma`` its standard error
    (``seeds - 1`` degrees of freedom; None with one seed)."""
    losses: dict[tuple, dict[str, dict[int, float]]] = {}
    for row in rows:
        if row["compute_optimal"] and row["loss_av"] is not None:
            key = (row["budget_flops"], row["layers"], row["width"])
            losses.setdefault(key, {}).setdefault(row["variant"], {})[row["seed"]] = row["loss_av"]
    out = []
    for (budget, layers, width), variants in sorted(losses.items()):
        with_av, without_av = variants.get(WITH_AV, {}), variants.get(WITHOUT_AV, {})
        seeds = sorted(set(with_av) & set(without_av))
        if not seeds:
            continue
        diffs = np.array([without_av[seed] - with_av[seed] for seed in seeds])
        out.append({"budget_flops": budget, "layers": layers, "width": width, "seeds": len(seeds),
                    "loss_av_with": float(np.mean([with_av[seed] for seed in seeds])),
                    "loss_av_without": float(np.mean([without_av[seed] for seed in seeds])),
                    "excess": float(diffs.mean()),
                    "sigma": float(diffs.std(ddof=1) / math.sqrt(len(seeds))) if len(seeds) > 1 else None})
    return out


def _reading(points: dict[str, list[dict]], sigmas: dict, reading: str, levels: int):
    """``(IsolossResult or None, the reading's fits)``: with-AV points at :data:`WITH_AV_X`
    ``[reading]``, without-AV points at their observed miles; the headline at the middle level."""
    from motionscale.scaling.isoloss import isoloss

    unit = WITH_AV_MILES[reading]
    out: dict = {"x_a": WITH_AV_X[reading], "x_b": "miles_observed",
                 "ratio": f"observed miles (trained without the AV) per {unit} (trained with it), at equal AV loss"}
    try:
        result = isoloss(column(points[WITH_AV], WITH_AV_X[reading]), column(points[WITH_AV], "loss_av"),
                         column(points[WITHOUT_AV], "miles_observed"), column(points[WITHOUT_AV], "loss_av"),
                         n_levels=levels, sigma_a=sigmas[WITH_AV], sigma_b=sigmas[WITHOUT_AV], birge=True,
                         x_name=f"training miles (with AV: {WITH_AV_X[reading]}; without: miles_observed)",
                         y_name=Y_NAME, paths=(f"with AV ({WITH_AV_X[reading]})", "without AV (miles_observed)"))
    except (DataError, SchemaError, ValueError) as exc:  # ValueError: fit_power_law's refusals of the points
        out["error"] = str(exc)
        return None, out
    out["isoloss"] = result.to_dict()
    middle = result.levels[len(result.levels) // 2]
    if middle["ratio"] is None:
        out["error"] = (f"the iso-loss ratio at AV loss {middle['loss']:.4g} is undefined (a level beyond a "
                        "fitted asymptote)")
        return result, out
    sigma = middle["ratio_sigma_ln"]
    out["headline"] = {
        "reading": reading, "loss_av": middle["loss"], "ratio": middle["ratio"], "ratio_sigma_ln": sigma,
        "ratio_1sigma": [middle["ratio"] * math.exp(-sigma), middle["ratio"] * math.exp(sigma)],
        "per_10_observed": 10.0 / middle["ratio"],
        "ratio_over_levels": [r["ratio"] for r in result.levels if r["ratio"] is not None],
    }
    return result, out


def transfer_fits(rows: list[dict], levels: int, abscissa: str = "demonstrated", points_rule: str = "bracketed"):
    """``({reading: IsolossResult or None}, fits dict)`` from the table's compute-optimal rows.

    A = with the AV, B = without it; each reading of :data:`WITH_AV_X` its own iso-loss result
    (``readings``), the ratio ``x_B / x_A`` per loss level. The dict also holds the points
    (``compute_optimal_runs``), their ``error_model`` (:func:`seed_error`), the AV-loss excess
    without the AV at equal compute (``equal_compute``, :func:`equal_compute_excess`), the with-AV points'
    ``demonstrated_share`` (demonstrated / all miles: with no driver gap the demonstrated ratio
    is about the all-miles ratio over it), the AV loss against compute of both variants (``a
    C^b``), and the ``headline`` of reading ``abscissa`` — or ``error`` saying why there is none."""
    from motionscale.scaling.powerlaw import fit_power_law

    points, left_out = fitted_points(rows, points_rule)
    fits: dict = {"y": Y_NAME, "a": WITH_AV, "b": WITHOUT_AV, "abscissa": abscissa, "points": points_rule,
                  "left_out": left_out, "compute_optimal_runs": points, "error_model": {}, "av_loss_vs_compute": {}, "readings": {}}
    sigmas = {}
    for variant, curve in points.items():
        sigmas[variant], fits["error_model"][variant] = seed_error(curve)
        compute = column(curve, "compute")
        if len(compute) >= 3 and np.ptp(np.log(compute)) > 0:
            fits["av_loss_vs_compute"][variant] = fit_power_law(compute, column(curve, "loss_av"),
                                                                with_constant=False).to_dict()
    fits["equal_compute"] = equal_compute_excess(rows)
    demonstrated, miles = column(points[WITH_AV], "miles_demonstrated"), column(points[WITH_AV], "miles")
    fits["demonstrated_share"] = {"per_point": (demonstrated / miles).tolist(),
                                  "overall": float(demonstrated.sum() / miles.sum()) if len(miles) else None}
    results = {}
    for reading in TRANSFER_READINGS:
        results[reading], fits["readings"][reading] = _reading(points, sigmas, reading, levels)
    chosen = fits["readings"][abscissa]
    if "headline" in chosen:
        fits["headline"] = chosen["headline"]
    else:
        fits["error"] = f"{abscissa} reading: {chosen['error']}"
    return results, fits


def run(folder: StudyFolder, settings: TransferSettings = TransferSettings(), *,
        progress: bool = True) -> TransferResult:
    """Run the transfer analysis of the study in ``folder`` (module docstring), with its spec."""
    import torch
    from tqdm import tqdm

    from motionscale.study.collect import study_rows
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
        with_av = folder.current_plan(spec)
        unfinished = [r.id for r in with_av if folder.run_state(r) in ("pending", "partial")]
        if unfinished:
            raise ConfigError(f"{folder.root}: {len(unfinished)} of the study's {len(with_av)} runs are not done "
                              f"(e.g. {unfinished[0]}); finish them with `motionscale study run --out {folder.root}`")
        shapes = optimal_shapes(study_rows(folder))
        without_av = plan_without_av(spec, with_av, shapes)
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
        chosen = {(s.budget_flops, s.layers, s.width): s for s in shapes}
        jobs = []
        for r in with_av:
            shape = chosen.get((r.budget_flops, r.layers, r.width))
            jobs.append((r, folder, shape.reason if shape else "", bool(shape and shape.bracketed)))
        jobs += [(r, runs_folder, "the with-AV compute-optimal shape of its budget",
                  chosen[(r.budget_flops, r.layers, r.width)].bracketed) for r in without_av]
        rows = [transfer_row(planned, owner, shards, runs_folder.root / ZERO_SHOT_DIR, max(spec.recipe.batch, 64),
                             reason, bracketed)
                for planned, owner, reason, bracketed in tqdm(jobs, unit="run", desc="zero-shot", disable=quiet)]
        write_rows(runs_folder.root / TABLE_CSV, rows)
        write_json(runs_folder.root / ROWS_JSON, rows)
        _, fits = transfer_fits(rows, spec.transfer.levels, spec.transfer.abscissa, spec.transfer.points)
        fits["shards"] = {"with_av": str(shards), "without_av": str(no_av)}
        write_json(runs_folder.root / FITS_JSON, fits)
    return TransferResult(table=runs_folder.root / TABLE_CSV, fits_json=runs_folder.root / FITS_JSON, fits=fits,
                          runs=len(rows), done=sum(r["status"] == "done" for r in rows),
                          failed=sum(r["status"] == "failed" for r in rows))


READING_NAMES = {"demonstrated": "demonstrated reading (with-AV curve against its demonstrated miles)",
                 "all_miles": "all-miles reading (with-AV curve against every mile it saw)"}
"""How the report names each reading."""


def _reading_text(reading: str, fits: dict) -> str:
    """One reading's headline ratio with its 1-sigma range, or why it has none."""
    out = fits.get("readings", {}).get(reading, {})
    head = out.get("headline")
    if not head:
        return f"{READING_NAMES[reading]}: no iso-loss ratio ({out.get('error', 'no result')})"
    unit = WITH_AV_MILES[reading]
    return (f"{READING_NAMES[reading]}: at AV loss {head['loss_av']:.4f}, {head['ratio']:.3g} observed miles per "
            f"{unit} (1-sigma {_one_sigma(head['ratio'], head['ratio_sigma_ln'])}), 10 observed ~ "
            f"{head['per_10_observed']:.3g} {unit.replace('mile', 'miles', 1)}")


def headline_text(fits: dict) -> str:
    """The result in one line: each reading's ratio with its 1-sigma range (or why there is none),
    the headline reading (``abscissa``) first, and the with-AV points' demonstrated share."""
    abscissa = fits.get("abscissa", TRANSFER_READINGS[0])
    texts = [f"headline: {_reading_text(abscissa, fits)}"]
    texts += [_reading_text(r, fits) for r in TRANSFER_READINGS if r != abscissa]
    share = fits.get("demonstrated_share", {}).get("overall")
    if share is not None:
        texts.append(f"the with-AV points' miles are {share:.3g} demonstrated")
    return "; ".join(texts)


def _plot_loss_vs_compute(rows: list[dict], fits: dict, path: Path) -> Path:
    """The AV loss of the compute-optimal runs of both variants against training compute (every
    seed, and the seeds' means), with the ``a C^b`` fits."""
    from motionscale.viz.figures import pyplot, save_plot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for variant, color, label in ((WITH_AV, "tab:blue", "trained with the AV"),
                                  (WITHOUT_AV, "tab:orange", "trained without the AV (zero-shot)")):
        done = [r for r in rows if r["variant"] == variant and r["loss_av"] is not None]
        ax.scatter([r["compute"] for r in done], [r["loss_av"] for r in done], color=color, s=12, alpha=0.35)
        points = frontier(rows, variant)
        compute = column(points, "compute")
        ax.plot(compute, column(points, "loss_av"), "o", color=color, label=f"{label}, compute-optimal (seed mean)")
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


def _one_sigma(ratio: float | None, sigma_ln: float | None) -> str:
    """A ratio's 1-sigma range as text (a dash where it is undefined)."""
    if ratio is None or sigma_ln is None:
        return "–"
    return f"{ratio * math.exp(-sigma_ln):.3g}–{ratio * math.exp(sigma_ln):.3g}"


def _levels_table(reading: str, out: dict) -> str:
    """One reading's iso-loss levels: the miles of both curves and the ratio with its 1-sigma range."""
    body = [[number(lv["loss"], ".4f"), lv["x_a"], lv["x_b"], lv["ratio"],
             _one_sigma(lv["ratio"], lv["ratio_sigma_ln"])] for lv in out["isoloss"]["levels"]]
    return (f"<p>{html.escape(READING_NAMES[reading])}:</p>"
            + table_html(["AV loss", f"with-AV miles ({out['x_a']})", "observed miles",
                          f"observed per {WITH_AV_MILES[reading]}", "1σ range"], body))


def _equal_compute_table(excess: list[dict]) -> str:
    """The AV-loss excess of the runs without the AV at each budget (empty without any)."""
    if not excess:
        return ""
    body = [[number(e["budget_flops"], ".3g"), f"L{e['layers']} d{e['width']}", str(e["seeds"]),
             number(e["loss_av_with"], ".4f"),
             number(e["loss_av_without"], ".4f"), f"{e['excess']:+.4f}" + (f" ± {e['sigma']:.4f}" if e["sigma"] else "")]
            for e in excess]
    return ("<p>At equal compute (same shape, steps and seeds): the AV loss without the AV's trajectories in the "
            "targets minus with them, paired by seed (± the standard error of the paired differences).</p>"
            + table_html(["budget", "shape", "seeds", "AV loss with AV", "without AV", "excess"], body))


def _runs_table(rows: list[dict]) -> str:
    """Every run of both variants, the compute-optimal ones (evaluated zero-shot) in bold."""
    body = []
    for r in sorted(rows, key=lambda r: (r["variant"], r["budget_flops"], r["params"], r["seed"])):
        cells = [html.escape(r["variant"]), number(r["budget_flops"], ".3g"), str(r["layers"]), str(r["width"]),
                 str(r["params"]), str(r["seed"]), number(r["miles_demonstrated"]), number(r["miles_observed"]),
                 number(r["loss_av"], ".4f"), number(r["loss"], ".4f"), html.escape(r["status"])]
        body.append([f"<b>{c}</b>" for c in cells] if r["compute_optimal"] else cells)
    return (table_html(["variant", "budget", "L", "d", "params", "seed", "demonstrated miles", "observed miles",
                        "AV loss", "loss", "status"], body)
            + "<p>Bold: the compute-optimal shape of its budget (the main study's, by its validation loss; the "
              "others are not evaluated zero-shot).</p>")


def report_section(folder: StudyFolder, figures_dir: Path, formats: tuple[str, ...]) -> ReportSection | None:
    """The transfer section of the study report from the folder's ``transfer/`` (None when
    ``study transfer`` has not been run): the headline, each reading's iso-loss levels and figure,
    the runs and the loss-against-compute figure."""
    from motionscale.scaling.plots import plot_isoloss

    root = folder.transfer
    if not (root / FITS_JSON).exists() or not (root / ROWS_JSON).exists():
        return None
    fits = read_json(root / FITS_JSON, "the transfer fits")
    rows = read_json(root / ROWS_JSON, "the transfer runs")
    figures_dir = Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    figures = [_plot_loss_vs_compute(rows, fits, figures_dir / f"transfer_loss_vs_compute.{fmt}") for fmt in formats]
    captions = {"transfer_loss_vs_compute": "AV loss (zero-shot on the AV-included validation split) of the "
                                            "compute-optimal runs against training compute, with and without the AV "
                                            "in the training targets"}
    readings = {reading: out for reading, out in fits.get("readings", {}).items() if out.get("isoloss")}
    if readings:
        # The fit objects the iso-loss figures draw, from the same rows by the same function as fits.json.
        levels = len(next(iter(readings.values()))["isoloss"]["levels"])
        rule = fits.get("points", "all")  # fits written before the rule existed used every budget
        results = transfer_fits(rows, levels, fits["abscissa"], rule)[0]
        points = fitted_points(rows, rule)[0]
        b_xy = (column(points[WITHOUT_AV], "miles_observed"), column(points[WITHOUT_AV], "loss_av"))
        for reading, out in readings.items():
            a_xy = (column(points[WITH_AV], out["x_a"]), column(points[WITH_AV], "loss_av"))
            stem = f"transfer_isoloss_{reading}"
            with tempfile.TemporaryDirectory(dir=figures_dir) as scratch:  # plot_isoloss names its file isoloss.png
                figures += [path.replace(figures_dir / f"{stem}{path.suffix}") for path in
                            plot_isoloss(results[reading], scratch, a_xy=a_xy, b_xy=b_xy)]
            captions[stem] = (f"{READING_NAMES[reading]}. Left: AV loss of the compute-optimal points (seed means) "
                              f"against training miles (with the AV: {out['x_a']}; without: observed) with "
                              "a m^b + c fits (±3σ); right: the observed miles that reach the AV loss of the with-AV "
                              "curve's miles (±3σ)")
    body = f"<p>{html.escape(headline_text(fits))}.</p>"
    body += "".join(_levels_table(reading, out) for reading, out in readings.items())
    body += _equal_compute_table(fits.get("equal_compute", []))
    body += _runs_table(rows)
    return ReportSection(key="transfer", title="Cross-agent transfer (observed vs demonstrated miles)",
                         body_html=body, figures=tuple(figures), captions=captions, fits=fits)
