"""The study report's fits: the scaling package's analyses of a study's runs table, as the JSON
of ``fits.json`` and the fit objects the figures are drawn from.

What is fitted (finished runs only):

- iso-FLOP parabolas per budget in ln N and in ln D, vertices with errors and flags (§4.1); where
  a size was trained with several seeds, each band's seed count, the pooled seed sd of the loss
  and the error model its vertex errors come from (:mod:`motionscale.scaling.isoflop`, Seeds);
- ``N_opt(C)`` and ``D_opt(C)`` power laws with exponent errors; ``L_opt(C)`` as ``a C^b`` and
  ``a C^b + L_inf`` (§4.2);
- the same ``L_opt(C)`` for each agent group's validation loss (AV, vehicle, pedestrian, cyclist);
- the iso-FLOP procedure repeated for minADE and wADE where runs have open-loop metrics (§5.1),
  and their optimal sizes against the loss-optimal ones;
- the approach-3 parametric fit ``L = E + A/N^alpha + B/D^beta`` with a bootstrap;
- what the FLOPs per example say of the exponents: ``C = f(N) D`` with ``f`` the training FLOPs
  per example, so with ``f ∝ N^gamma`` over the runs ``N_opt ∝ C^a`` and ``D_opt ∝ C^b`` obey
  ``gamma a + b = 1``, and ``a + b = 1 + a (1 - gamma)`` is 1 only where ``C ∝ N D`` (the
  report's ``6 N D``: gamma = 1). With ``f`` an exact power law of N and both fits on the same
  bands this holds identically; a departure says the N and D fits used different bands, or that
  ``f`` is not a power law of N over the sizes (it depends on depth and width apart).

A band's budget is the ``budget_flops`` of its runs (the planned budget, a float from the plan
through the runs table); a table without that column (one not made by ``study collect``) gives
each band the geometric mean compute of its runs.
"""

from __future__ import annotations

import math

import numpy as np

from motionscale.data.scene import AGENT_GROUPS
from motionscale.io import json_safe
from motionscale.scaling.table import RunsTable

OPEN_LOOP_METRICS = ("min_ade", "wade")


def finite_rows(table: RunsTable, columns: tuple[str, ...]) -> np.ndarray:
    """The rows (a boolean mask) whose ``columns`` all hold finite numbers > 0 (none when a column
    is missing)."""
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

    rows = finite_rows(table, ("params", "examples", "compute", y))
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


def band_budgets(table: RunsTable) -> dict[str, float]:
    """The planned budget of each iso-FLOP band by its label: the ``budget_flops`` of its runs
    (empty when the table has no ``band`` and ``budget_flops`` columns)."""
    if not (len(table) and table.has("band") and table.has("budget_flops")):
        return {}
    return dict(zip(table.labels("band"), table.numeric("budget_flops").tolist()))


def _bands(result, budgets: dict[str, float]) -> list[dict]:
    out = []
    for band in result.bands:
        d = band.to_dict()
        out.append({"budget": budgets.get(band.label, band.compute), "label": band.label,
                    "usable": band.label in result.included, "runs": d["n_runs"], "sizes": d["sizes"],
                    "seeds": d["seeds"], "seed_sd": d["seed_sd"], "error_model": d["error_model"],
                    "x_opt": d["x_opt"], "x_opt_sigma_ln": d["x_opt_sigma_ln"], "loss_opt": d["loss_opt"],
                    "loss_opt_sigma": d["loss_opt_sigma"], "x_range": d["x_range"], "flags": d["flags"]})
    return out


def exponent_check(table: RunsTable, n_opt: dict | None, d_opt: dict | None) -> dict | None:
    """``gamma a + b`` against 1, and ``a + b`` (module docstring): ``gamma`` the least-squares
    slope of ln(FLOPs per example) on ln N over the finished runs, ``a``, ``b`` the N_opt and D_opt
    exponents; errors propagated as if the three were independent. None without both exponents."""
    rows = finite_rows(table, ("params", "examples", "compute"))
    if n_opt is None or d_opt is None or rows.sum() < 3:
        return None
    runs = subset(table, rows)
    ln_n = np.log(runs.numeric("params"))
    ln_f = np.log(runs.numeric("compute") / runs.numeric("examples"))
    design = np.stack([ln_n, np.ones_like(ln_n)], axis=1)
    (gamma, _), residuals, rank, _ = np.linalg.lstsq(design, ln_f, rcond=None)
    if rank < 2:
        return None
    dof = len(ln_n) - 2
    variance = float(residuals[0]) / dof if dof > 0 and residuals.size else 0.0
    gamma_error = math.sqrt(variance * np.linalg.inv(design.T @ design)[0, 0])
    a, b = n_opt["exponent"], d_opt["exponent"]
    total = gamma * a + b
    error = math.sqrt((gamma * n_opt["error"]) ** 2 + (a * gamma_error) ** 2 + d_opt["error"] ** 2)
    return {"flops_per_example_exponent": float(gamma), "flops_per_example_exponent_error": gamma_error,
            "sum": float(total), "error": error, "expected": 1.0,
            "deviation_sigmas": (total - 1.0) / error if error > 0 else None,
            "a_plus_b": a + b, "a_plus_b_error": math.hypot(n_opt["error"], d_opt["error"]),
            "a_plus_b_implied": float(1.0 + a * (1.0 - gamma))}


def analyse(table: RunsTable, *, bootstrap: int = 200, seed: int = 0) -> tuple[dict, dict]:
    """Every fit on a runs table: ``(fits, results)`` — ``fits`` JSON-ready (as ``fits.json``),
    ``results`` the fit objects the figures are drawn from."""
    from motionscale.errors import MotionscaleError
    from motionscale.scaling.isoflop import SEEDS_LACK_OF_FIT
    from motionscale.scaling.parametric import fit_parametric

    done = finished_runs(table)
    notes: list[str] = []
    results: dict = {"loss_params": _isoflop(done, "params", "loss"), "loss_examples": _isoflop(done, "examples", "loss")}
    if results["loss_params"] is None:
        raise MotionscaleError(f"{table.path}: fewer than 3 finished runs with a loss: nothing to fit")
    budgets = band_budgets(done)
    iso_n, iso_d = results["loss_params"], results["loss_examples"]
    n_opt, d_opt = _power(iso_n.power_law), _power(iso_d.power_law)
    fits: dict = {
        "runs_total": len(table), "runs_finished": len(done), "compute_convention": iso_n.compute_convention,
        "n_opt": n_opt, "d_opt": d_opt, "exponent_check": exponent_check(done, n_opt, d_opt),
        "loss_vs_compute": _loss_fits(iso_n),
        "bands": [], "groups": {}, "open_loop": {}, "optimal_sizes": [], "parametric": None,
        "isoflop_params": iso_n.to_dict(), "isoflop_examples": iso_d.to_dict(),
    }
    by_label_d = {b.label: b for b in iso_d.bands}
    for band, row in zip(iso_n.bands, _bands(iso_n, budgets)):
        bd = by_label_d.get(band.label)
        fits["bands"].append({**{k: row[k] for k in ("budget", "usable", "runs", "flags", "sizes", "seeds",
                                                     "seed_sd", "error_model")},
                              "n_opt": row["x_opt"], "n_opt_sigma_ln": row["x_opt_sigma_ln"],
                              "d_opt": None if bd is None else bd.x_opt,
                              "d_opt_sigma_ln": None if bd is None else bd.x_opt_sigma_ln,
                              "d_flags": [] if bd is None else list(bd.flags),
                              "d_error_model": None if bd is None or bd.parabola is None else bd.parabola.error_model,
                              "loss_opt": row["loss_opt"], "loss_opt_sigma": row["loss_opt_sigma"],
                              "params_range": row["x_range"]})
        if band.flags:
            notes.append(f"band C = {band.compute:.3g} in N: " + ", ".join(band.flags) + " (left out of the N_opt "
                            "and L_opt fits)")
        if bd is not None and bd.flags:
            notes.append(f"band C = {bd.compute:.3g} in D: " + ", ".join(bd.flags) + " (left out of the D_opt fit)")
        lumpy = [(name, b.parabola.lack_of_fit_p) for name, b in (("N", band), ("D", bd))
                 if b is not None and b.parabola is not None and b.parabola.error_model == SEEDS_LACK_OF_FIT]
        if lumpy:
            notes.append(f"band C = {band.compute:.3g} in {' and '.join(n for n, _ in lumpy)}: the size means scatter "
                         f"more than their seeds (lack-of-fit p = {lumpy[0][1]:.2g}): vertex errors from the means' "
                         "scatter")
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
    rows = finite_rows(done, ("params", "examples", "loss"))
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
    return json_safe(fits), results


