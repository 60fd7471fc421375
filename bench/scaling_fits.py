"""Benchmark of the scaling fits on synthetic studies; prints one JSON object.

- ``isoflop_studies_per_s``: full iso-FLOP analyses (7 bands x 9 runs: parabolas, x_opt power law,
  both loss forms and their comparison) per second.
- ``parametric_fits_per_s``: parametric fits (100 runs, grid + 8 L-BFGS-B starts) per second, and
  as the baseline the same starts with scipy's default L-BFGS-B settings on the unscaled objective
  (the SPEC §6 ftol pitfall): the ratio of times, and how far each ends from the optimum
  (objective excess over the best, gradient norm, and the largest shift of alpha or beta).

Run as ``.venv/bin/python bench/scaling_fits.py``. Timings on a shared machine are noisy.
"""

from __future__ import annotations

import json
import time

import numpy as np
from scipy import optimize
from threadpoolctl import threadpool_limits

from motionscale.scaling.isoflop import isoflop_fit
from motionscale.scaling.parametric import DEFAULT_GRID, _grid_starts, fit_parametric, objective
from motionscale.scaling.synthetic import ChinchillaLaw, isoflop_runs, random_runs


def main() -> None:
    """Time the fits and print the JSON summary."""
    law = ChinchillaLaw()
    budgets = np.geomspace(1e14, 1e18, 7)
    studies = [isoflop_runs(law, budgets, rng=np.random.default_rng(s)) for s in range(50)]
    t0 = time.perf_counter()
    for cols in studies:
        isoflop_fit(cols["compute"], cols["params"], cols["loss"], labels=cols["band"])
    iso_rate = len(studies) / (time.perf_counter() - t0)

    tables = [random_runs(law, 100, noise=0.005, rng=np.random.default_rng(s)) for s in range(5)]
    ours, base, excess_base, grad_base, grad_ours, shift = 0.0, 0.0, [], [], [], []
    for cols in tables:
        ln = [np.log(cols[k]) for k in ("params", "examples", "loss")]
        t0 = time.perf_counter()
        fit = fit_parametric(cols["params"], cols["examples"], cols["loss"])
        ours += time.perf_counter() - t0
        starts = _grid_starts(*ln, DEFAULT_GRID, 8, 1e-3)
        t0 = time.perf_counter()
        with threadpool_limits(limits=1, user_api="blas"):  # as the library does
            runs = [optimize.minimize(lambda th: objective(th, *ln), s, jac=True, method="L-BFGS-B")
                    for s in starts]
        base += time.perf_counter() - t0
        best = min(runs, key=lambda r: r.fun)
        excess_base.append(float(best.fun - fit.objective) / fit.objective)
        grad_base.append(float(np.linalg.norm(objective(best.x, *ln)[1])))
        grad_ours.append(fit.gradient_norm)
        shift.append(float(np.abs(best.x[3:] - fit.theta[3:]).max()))
    print(json.dumps({
        "isoflop_studies_per_s": round(iso_rate, 2),
        "parametric_fits_per_s": round(len(tables) / ours, 3),
        "baseline_default_lbfgsb_fits_per_s": round(len(tables) / base, 3),
        "time_ratio_ours_over_baseline": round(ours / base, 3),
        "baseline_relative_objective_excess_median": float(np.median(excess_base)),
        "baseline_gradient_norm_median": float(np.median(grad_base)),
        "ours_gradient_norm_median": float(np.median(grad_ours)),
        "baseline_exponent_shift_median": float(np.median(shift)),
        "note": "2 cores shared with other jobs: timings are noisy",
    }))


if __name__ == "__main__":
    main()
