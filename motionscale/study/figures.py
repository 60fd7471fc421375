"""The study report's figures, drawn from its fits (:mod:`motionscale.study.fits`) and its runs'
folders: the scaling figures of ``scaling.plots``, each run's training-loss curve (``metrics.jsonl``)
and predicted modes of models of increasing size (the pictures of ``evaluate --plots``).
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np

from motionscale.data.scene import AGENT_GROUPS
from motionscale.scaling.table import RunsTable
from motionscale.study.fits import OPEN_LOOP_METRICS, finished_runs
from motionscale.train.run_paths import RunPaths
from motionscale.viz.figures import image_row


def loss_curves(table: RunsTable) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(compute, train loss, run id)`` of every logged step of the finished runs, from each
    run's ``metrics.jsonl`` (None when the run directories are not there)."""
    done = finished_runs(table)
    if not done.has("run_dir"):
        return None
    c, y, ids = [], [], []
    for run_id, run_dir in zip(done.raw.get("id", done.raw["run_dir"]), done.raw["run_dir"]):
        path = RunPaths(str(run_dir)).metrics
        if not path.exists():
            continue
        for line in path.read_text().splitlines():
            record = json.loads(line)
            if record.get("train_loss") is not None and math.isfinite(record["train_loss"]):
                c.append(record["flops"])
                y.append(record["train_loss"])
                ids.append(str(run_id))
    if not c:
        return None
    return np.array(c, dtype=float), np.array(y, dtype=float), np.array(ids, dtype=object)


def _qualitative(table: RunsTable, path: Path) -> Path | None:
    """Predicted modes of the same example by models of increasing size at the largest budget."""
    done = finished_runs(table)
    if not done.has("run_dir") or not len(done):
        return None
    budget = max(float(b) for b in done.raw["budget_flops"])
    picks = []
    for params, run_dir, b in zip(done.raw["params"], done.raw["run_dir"], done.raw["budget_flops"]):
        plots = sorted(RunPaths(str(run_dir)).plots.glob("*.png"))
        if float(b) == budget and plots:
            picks.append((int(float(params)), plots[0]))
    picks.sort()
    if len(picks) > 3:
        picks = [picks[0], picks[len(picks) // 2], picks[-1]]
    if not picks:
        return None
    return image_row([(f"N = {params:,} (C = {budget:.2g})", image) for params, image in picks],
                     "Predicted modes of models of increasing size, same example (ground truth and modes as drawn "
                     "by motionscale evaluate --plots)", path)


FIGURE_CAPTIONS = {
    "loss_curves": "Training loss of every run against training compute (no smoothing) — report Fig. 'loss'.",
    "bands_params": "Final validation loss against N per iso-FLOP band, parabolas ±3σ, vertices (stars); with "
                    "seeds, each size's mean ±3σ from the seeds' spread (runs faint).",
    "bands_examples": "Final validation loss against D per iso-FLOP band, parabolas ±3σ; with seeds, each size's "
                      "mean ±3σ from the seeds' spread.",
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
