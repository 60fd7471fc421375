"""Comparing scaling curves: iso-loss between two data sources (report §8) and crossovers between
metric-vs-inference-compute curves of different models (report §7).

Both fit each curve with ``y = a x^b + c`` (:func:`~motionscale.scaling.powerlaw.fit_power_law`).
Runs carry no error of their own unless a sigma column is named, so the covariance is by default
the residual-scaled one (chi2/dof, unit weights): the noise level is estimated from the curve.
With sigmas the covariance is theirs (absolute), or with ``birge`` theirs widened by
``max(1, chi2/dof)`` (the Birge ratio), so that scatter beyond the stated sigmas still counts.

Iso-loss: for each loss level in the range both tables observed (no extrapolation outside either
curve's data), the ``x`` each source needs, ``sigma(ln x)`` by the delta method, and the exchange
rate ``x_B / x_A`` with ``sigma(ln ratio)^2 = sigma_A^2 + sigma_B^2`` (independent fits).

Crossovers: where two fitted curves cross inside the x range both models were measured on; the
error of the crossing point is ``sigma(ln x*) = sigma_diff(x*) / |d diff / d ln x|`` with
``sigma_diff^2`` the sum of both curves' ``J Sigma J^T`` (first order, independent fits).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from itertools import combinations

import numpy as np
from scipy import optimize

from motionscale.errors import DataError, SchemaError
from motionscale.scaling.powerlaw import PowerLawFit, fit_power_law
from motionscale.scaling.table import RunsTable


def _fit_curve(x, y, sigma, where: str, path: str, birge: bool = False) -> PowerLawFit:
    if len(x) < 4:
        raise SchemaError(
            f"{where}: {len(x)} runs; a power law with constant needs at least 4", path=path
        )
    if np.ptp(np.log(x)) == 0:
        raise SchemaError(f"{where}: every run has the same x", path=path)
    fit = fit_power_law(x, y, sigma, with_constant=True)
    if birge and sigma is not None and fit.chi2 > fit.dof > 0:
        # The sigmas' covariance scaled by chi2/dof is fit_power_law's "scaled" convention.
        fit = replace(fit, cov=fit.cov * (fit.chi2 / fit.dof), covariance="scaled")
    return fit


@dataclass(frozen=True)
class IsolossResult:
    """Fits of both sources and, per loss level, the x each needs and their ratio."""

    x_name: str
    y_name: str
    paths: tuple[str, str]
    fit_a: PowerLawFit
    fit_b: PowerLawFit
    loss_range: tuple[float, float]
    levels: list[dict]

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "x": self.x_name,
            "y": self.y_name,
            "a": {"path": self.paths[0], "fit": self.fit_a.to_dict()},
            "b": {"path": self.paths[1], "fit": self.fit_b.to_dict()},
            "common_loss_range": list(self.loss_range),
            "levels": self.levels,
            "ratio": "x_b / x_a: the x of B that reaches the loss one unit of A's x reaches",
        }


def isoloss(
    x_a: np.ndarray,
    y_a: np.ndarray,
    x_b: np.ndarray,
    y_b: np.ndarray,
    *,
    levels: np.ndarray | None = None,
    n_levels: int = 5,
    sigma_a: np.ndarray | None = None,
    sigma_b: np.ndarray | None = None,
    birge: bool = False,
    x_name: str = "x",
    y_name: str = "loss",
    paths: tuple[str, str] = ("A", "B"),
) -> IsolossResult:
    """Iso-loss comparison of source A ``(x_a, y_a)`` and source B ``(x_b, y_b)``.

    ``levels`` default to ``n_levels`` evenly spaced over the common observed loss range; levels
    outside it, or not finite, are refused. ``birge`` widens a fit with sigmas by
    ``max(1, chi2/dof)`` (module docstring).
    """
    fit_a = _fit_curve(np.asarray(x_a), np.asarray(y_a), sigma_a, "table A", paths[0], birge)
    fit_b = _fit_curve(np.asarray(x_b), np.asarray(y_b), sigma_b, "table B", paths[1], birge)
    lo = max(np.min(y_a), np.min(y_b))
    hi = min(np.max(y_a), np.max(y_b))
    if lo >= hi:
        raise DataError(
            f"the {y_name} ranges [{np.min(y_a):.4g}, {np.max(y_a):.4g}] and "
            f"[{np.min(y_b):.4g}, {np.max(y_b):.4g}] do not overlap: no iso-loss comparison "
            "without extrapolation", path=f"{paths[0]} vs {paths[1]}",
        )
    if levels is None:
        levels = np.linspace(lo, hi, n_levels)
    levels = np.asarray(levels, dtype=np.float64)
    outside = levels[~((levels >= lo) & (levels <= hi))]  # NaN levels too
    if len(outside):
        raise DataError(
            f"levels {outside.tolist()} lie outside the common {y_name} range [{lo:.6g}, {hi:.6g}]",
            path=f"{paths[0]} vs {paths[1]}",
        )
    xa, sa = fit_a.solve(levels)
    xb, sb = fit_b.solve(levels)
    rows = []
    for level, xa_i, sa_i, xb_i, sb_i in zip(levels, xa, sa, xb, sb):
        ratio = xb_i / xa_i
        rows.append({
            "loss": float(level),
            "x_a": float(xa_i), "x_a_sigma_ln": float(sa_i),
            "x_b": float(xb_i), "x_b_sigma_ln": float(sb_i),
            "ratio": float(ratio), "ratio_sigma_ln": float(np.hypot(sa_i, sb_i)),
        })
    return IsolossResult(x_name, y_name, paths, fit_a, fit_b, (float(lo), float(hi)), _nan_to_none(rows))


def isoloss_from_tables(
    a: RunsTable, b: RunsTable, *, x: str, y: str = "loss", y_sigma: str | None = None, **kwargs
) -> IsolossResult:
    """:func:`isoloss` on two runs tables sharing the columns ``x`` and ``y``."""
    return isoloss(
        a.numeric(x), a.numeric(y), b.numeric(x), b.numeric(y),
        sigma_a=None if y_sigma is None else a.numeric(y_sigma),
        sigma_b=None if y_sigma is None else b.numeric(y_sigma),
        x_name=x, y_name=y, paths=(a.path, b.path), **kwargs,
    )


def _nan_to_none(rows: list[dict]) -> list[dict]:
    return [{k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in r.items()}
            for r in rows]


@dataclass(frozen=True)
class CrossoverResult:
    """Per-model fits of a metric against inference compute, and where the curves cross."""

    x_name: str
    metric: str
    higher_is_better: bool
    fits: dict[str, PowerLawFit]
    ranges: dict[str, tuple[float, float]]
    crossovers: list[dict]

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "x": self.x_name,
            "metric": self.metric,
            "higher_is_better": self.higher_is_better,
            "models": {
                name: {"fit": fit.to_dict(), "x_range": list(self.ranges[name])}
                for name, fit in self.fits.items()
            },
            "crossovers": self.crossovers,
        }


def crossovers(
    models: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    *,
    sigma: np.ndarray | None = None,
    higher_is_better: bool = False,
    x_name: str = "inference_flops",
    metric: str = "metric",
    path: str = "table",
    grid_points: int = 2048,
) -> CrossoverResult:
    """Fit ``y(x)`` per model and locate every crossing of two models' curves in their common range.

    Each crossing reports ``better_after``: the model that is better (lower, or higher with
    ``higher_is_better``) just beyond the crossing.
    """
    models = np.asarray(models)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    names = list(dict.fromkeys(models.tolist()))
    if len(names) < 2:
        raise SchemaError(f"crossovers need at least two models, found {names}", path=path)
    fits, ranges = {}, {}
    for name in names:
        rows = models == name
        fits[name] = _fit_curve(
            x[rows], y[rows], None if sigma is None else np.asarray(sigma)[rows],
            f"model {name!r}", path,
        )
        ranges[name] = (float(x[rows].min()), float(x[rows].max()))
    found = []
    for first, second in combinations(names, 2):
        lo = max(ranges[first][0], ranges[second][0])
        hi = min(ranges[first][1], ranges[second][1])
        if lo >= hi:
            continue
        fa, fb = fits[first], fits[second]

        def diff(ln_x):
            return fa.predict(np.exp(ln_x))[0] - fb.predict(np.exp(ln_x))[0]

        grid = np.linspace(np.log(lo), np.log(hi), grid_points)
        values = diff(grid)
        for i in np.flatnonzero(np.sign(values[:-1]) * np.sign(values[1:]) < 0):
            root = optimize.brentq(diff, grid[i], grid[i + 1], xtol=1e-13)
            x_star = np.exp(root)
            jac_a, jac_b = fa.jacobian(x_star), fb.jacobian(x_star)
            var = jac_a @ fa.cov @ jac_a + jac_b @ fb.cov @ jac_b
            slope = float(fa.slope_ln(x_star) - fb.slope_ln(x_star))
            # Beyond the root the sign of (first - second) is that of the slope.
            first_lower_after = slope < 0
            better_after = first if first_lower_after != higher_is_better else second
            found.append({
                "models": [first, second],
                "x": float(x_star),
                "x_sigma_ln": float(np.sqrt(var) / abs(slope)) if slope else None,
                "value": float(fa.predict(x_star)[0]),
                "better_after": better_after,
            })
    found.sort(key=lambda c: c["x"])
    return CrossoverResult(x_name, metric, higher_is_better, fits, ranges, _nan_to_none(found))


def crossovers_from_table(
    table: RunsTable,
    *,
    metric: str,
    x: str = "inference_flops",
    model: str = "model",
    y_sigma: str | None = None,
    higher_is_better: bool = False,
) -> CrossoverResult:
    """:func:`crossovers` on a table with one row per (model, inference setting)."""
    return crossovers(
        table.labels(model), table.numeric(x), table.numeric(metric, positive=False),
        sigma=None if y_sigma is None else table.numeric(y_sigma),
        higher_is_better=higher_is_better, x_name=x, metric=metric, path=table.path,
    )
