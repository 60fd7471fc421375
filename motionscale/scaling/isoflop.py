"""Iso-FLOP analysis (report §4.1, docs/scaling.md): per-budget parabolas, their vertices, and the power laws
the vertices follow.

Each compute band is fitted with ``L = c2 t^2 + c1 t + c0`` in ``t = ln x - shift`` (``x`` = params
or examples, ``shift`` = the band's mean ``ln x``, which only conditions the fit). The vertex is
``t* = -c1 / (2 c2)``, ``L* = c0 - c1^2 / (4 c2)`` and its errors come from ``J Sigma J^T`` with
``J_x = [c1/(2c2^2), -1/(2c2), 0]`` and ``J_L = [c1^2/(4c2^2), -c1/(2c2), 1]``. ``Sigma`` is the
parabola's least-squares covariance: with per-run loss errors given, absolute, ``(X^T W X)^-1``;
otherwise (the usual case) the noise level is estimated from the band's own residuals,
``s^2 (X^T X)^-1`` with ``s^2 = RSS / nu`` on ``nu = n - 3`` degrees of freedom. A vertex error built
from an estimated ``s`` is Student-t distributed, not Gaussian, and ``1/s^2`` overstates the precision
on average by ``nu / (nu - 2)``: weighting the power-law fit by such errors under-covers (≈56 %
within 1 sigma instead of 68 % with 9 runs per band, measured on synthetic studies). So by default
(``band_errors="student"``) the covariance is multiplied by ``nu / (nu - 2)``, making every reported
sigma the standard deviation of the t-distributed error; with 5 runs or fewer that variance is
infinite and the band is flagged ``no_error_estimate``. ``band_errors="gaussian"`` keeps the plain
least-squares standard errors (what ``curve_fit`` reports), usable from 4 runs.

Seeds. Runs of a band at the same ``x`` (equal to 1e-9 relative: one size trained with several
seeds) are that size's replicates. With ``m`` sizes, ``n`` runs and ``n_j`` seeds of mean ``ybar_j``
at size ``j``, the runs' least-squares parabola is the parabola through the size means weighted by
``n_j``, i.e. with the errors ``sigma / sqrt(n_j)`` of a common seed noise ``sigma``: the
coefficients are the same either way. What the seeds add is a measure of ``sigma`` that does not
rest on the parabola being the right curve. The residual sum of squares splits into the seeds'
spread ``SS_seed = sum (y - ybar_j)^2`` on ``nu_seed = n - m`` dof (seeds - 1 per size, summed: the
band's pooled within-size variance ``s_seed^2``, which a size with one seed also gets) and the means'
lack of fit ``SS_lof = sum n_j (ybar_j - L(x_j))^2`` on ``nu_lof = m - 3``;
``F = SS_lof / (nu_lof s_seed^2)`` is the weighted parabola's reduced chi-square against the seed
errors (the squared Birge ratio). Two error models follow (``Parabola.error_model``):

- ``seeds``: ``F`` consistent with 1 (``p >= LACK_OF_FIT_P`` on ``(nu_lof, nu_seed)``): the means
  scatter about the parabola as the seeds scatter about the means, both sums estimate
  ``sigma^2``, and their pool ``s^2 = (SS_seed + SS_lof) / (n - 3)`` on ``n - 3`` dof is the better
  estimate (more dof: a smaller Student factor, and weights that are less noisy) — the same
  number the runs give read without seeds, checked against the seeds.
- ``seeds_lack_of_fit``: ``F`` significantly above 1. Each size then carries a deviation of its own
  that its seeds share (a shape that trains better or worse than its neighbours, a curve that is
  not quite a parabola), so its seeds are not independent points of the parabola: the seed
  errors are inflated by the Birge ratio, ``s^2 = F s_seed^2 = SS_lof / nu_lof``, on ``m - 3`` dof
  (Student factor ``nu_lof / (nu_lof - 2)``; with 5 sizes or fewer no error estimate).

A band without a repeated size keeps the model ``residuals`` above (``given`` with per-run errors).
Why this rule, measured as the share of synthetic studies (5 bands over 1.5 decades, 7 sizes, 2-3
seeds; 600 draws each) whose N_opt exponent lies within its stated 1 sigma, with pure seed noise
and with a deviation per size as large as the seed noise: runs as independent points (no seeds
seen) cover 0.70-0.71 and 0.45-0.56; Birge inflation ``max(1, F)`` of the seed errors in every band
0.76-0.80 with pure seed noise (the larger of two estimates of one variance runs high); each
size's own seed variance (1-2 dof) 0.37-0.55; the size means alone (``m - 3`` dof) 0.69-0.74, with
no estimate below 6 sizes; this rule 0.66-0.74 in all of them (2000 draws with the code here:
0.71 and 0.65 with 3 seeds, 0.71 and 0.68 with 2; tests/test_seed_fits.py checks both kinds). Its
cost: a band that lacks fit rests on ``m - 3`` dof, so the exponent scatters 4 % (pure seed noise)
to 9-13 % (size deviations) more than with the runs as independent points, whose stated errors
then cover 0.46-0.54 (2000 draws). ``LACK_OF_FIT_P = 0.2`` trades the two failure
modes: 0.1 under-covers with size deviations (0.63), 0.3 over-covers without (0.73-0.74).

A band is flagged, and left out of the power-law fits unless ``include_flagged=True``, when it has
fewer than 3 sizes (no parabola), too few for an error estimate (see above), a curvature that
is not positive or not ``curvature_sigmas`` standard errors above zero, or a vertex outside the
sampled range of ``x`` (an extrapolated optimum).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from motionscale.scaling.powerlaw import (
    LogPowerLawFit,
    PowerLawFit,
    compare_forms,
    fit_log_power_law,
    fit_power_law,
)
from motionscale.scaling.table import RunsTable, training_compute

TOO_FEW_POINTS = "too_few_points"
NO_ERROR_ESTIMATE = "no_error_estimate"
NON_POSITIVE_CURVATURE = "non_positive_curvature"
INSIGNIFICANT_CURVATURE = "insignificant_curvature"
VERTEX_OUTSIDE_RANGE = "vertex_outside_range"

RESIDUALS = "residuals"
SEEDS = "seeds"
SEEDS_LACK_OF_FIT = "seeds_lack_of_fit"
GIVEN = "given"
ERROR_MODELS = (RESIDUALS, SEEDS, SEEDS_LACK_OF_FIT, GIVEN)
"""The band error models (module docstring, Seeds)."""

LACK_OF_FIT_P = 0.2
"""A band's means lack fit when the F-test of their scatter against the seeds' gives p below this."""

SAME_X_RTOL = 1e-9
"""Runs whose x differ by less than this (relative) are one size."""


@dataclass(frozen=True)
class SeedSpread:
    """How a band's runs repeat their sizes (seeds: runs at the same x) and how their y spread."""

    size_of_run: np.ndarray
    """Index of each run's size, sizes in increasing x."""
    sum_squares: float
    """``SS_seed``: squared deviations of the runs from their size's mean."""

    @property
    def sizes(self) -> int:
        """Distinct x."""
        return int(self.size_of_run.max(initial=-1)) + 1

    @property
    def seeds(self) -> int:
        """Most runs at one size (1: no size repeated)."""
        return int(np.bincount(self.size_of_run).max(initial=0))

    @property
    def dof(self) -> int:
        """Degrees of freedom of the pooled seed variance: runs - sizes."""
        return len(self.size_of_run) - self.sizes

    @property
    def sd(self) -> float | None:
        """Pooled within-size standard deviation of y (None when no size is repeated)."""
        return float(np.sqrt(self.sum_squares / self.dof)) if self.dof else None


def seed_spread(ln_x: np.ndarray, y: np.ndarray) -> SeedSpread:
    """The sizes of a band's runs (``ln x`` equal to :data:`SAME_X_RTOL`) and their seeds' spread."""
    ln_x = np.asarray(ln_x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    order = np.argsort(ln_x, kind="stable")
    size_of_run = np.zeros(len(ln_x), dtype=np.int64)
    size_of_run[order[1:]] = np.cumsum(np.diff(ln_x[order]) > SAME_X_RTOL)
    counts = np.bincount(size_of_run, minlength=1)
    means = np.bincount(size_of_run, y, minlength=1) / np.maximum(counts, 1)
    return SeedSpread(size_of_run, float(np.sum((y - means[size_of_run]) ** 2)))


def _lack_of_fit_p(rss: float, spread: SeedSpread) -> float | None:
    """p-value of the F-test of the size means' scatter about the parabola (``rss - SS_seed`` on
    sizes - 3 dof) against the seeds' (``SS_seed`` on runs - sizes); None with 3 sizes."""
    lof_dof = spread.sizes - 3
    if not lof_dof:
        return None
    lof = max(rss - spread.sum_squares, 0.0) / lof_dof
    if lof == 0 or spread.sum_squares == 0:
        return 1.0 if lof == 0 else 0.0
    return float(stats.f.sf(lof / (spread.sum_squares / spread.dof), lof_dof, spread.dof))


@dataclass(frozen=True)
class Parabola:
    """``y = c2 t^2 + c1 t + c0`` with ``t = ln x - shift``; ``cov`` is that of ``(c2, c1, c0)``,
    from the error model ``error_model`` (:data:`ERROR_MODELS`) with ``dof`` degrees of freedom;
    ``lack_of_fit_p`` is the p-value of the means' scatter against the seeds' (None without both)."""

    coef: np.ndarray
    cov: np.ndarray
    shift: float
    dof: int
    error_model: str = RESIDUALS
    lack_of_fit_p: float | None = None

    def vertex(self) -> tuple[float, float]:
        """``(ln x*, y*)`` of the vertex."""
        c2, c1, c0 = self.coef
        return float(-c1 / (2 * c2) + self.shift), float(c0 - c1**2 / (4 * c2))

    def vertex_jacobians(self) -> tuple[np.ndarray, np.ndarray]:
        """``(d t*/d c, d y*/d c)`` with ``c = (c2, c1, c0)`` (docs/scaling.md, Method)."""
        c2, c1, _ = self.coef
        j_x = np.array([c1 / (2 * c2**2), -1 / (2 * c2), 0.0])
        j_l = np.array([c1**2 / (4 * c2**2), -c1 / (2 * c2), 1.0])
        return j_x, j_l

    def vertex_sigmas(self) -> tuple[float, float]:
        """1-sigma errors of ``ln x*`` and ``y*``."""
        j_x, j_l = self.vertex_jacobians()
        return float(np.sqrt(j_x @ self.cov @ j_x)), float(np.sqrt(j_l @ self.cov @ j_l))

    def predict(self, ln_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``y`` at ``ln x`` and its 1-sigma error from ``J = [t^2, t, 1]``."""
        t = np.asarray(ln_x, dtype=np.float64) - self.shift
        jac = np.stack([t**2, t, np.ones_like(t)], axis=-1)
        return jac @ self.coef, np.sqrt(np.einsum("...i,ij,...j->...", jac, self.cov, jac))


BAND_ERRORS = ("student", "gaussian")


def fit_parabola(
    ln_x: np.ndarray, y: np.ndarray, sigma: np.ndarray | None = None, *, errors: str = "student"
) -> Parabola:
    """Least-squares parabola in ``ln x`` (at least 3 distinct x); covariance as the module says:
    from ``sigma`` when given, else from the residuals, checked against the seeds' spread where a
    size is repeated.

    Without ``sigma`` the covariance is NaN when it cannot be estimated (``errors="student"``: fewer
    than 3 dof; ``"gaussian"``: none).
    """
    if errors not in BAND_ERRORS:
        raise ValueError(f"errors must be one of {BAND_ERRORS}, not {errors!r}")
    ln_x = np.asarray(ln_x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    spread = seed_spread(ln_x, y)
    if spread.sizes < 3:
        raise ValueError("a parabola needs at least 3 distinct x")
    shift = float(ln_x.mean())
    t = ln_x - shift
    design = np.stack([t**2, t, np.ones_like(t)], axis=1)
    w = np.ones_like(t) if sigma is None else 1.0 / np.asarray(sigma, dtype=np.float64) ** 2
    normal_inv = np.linalg.inv(design.T @ (w[:, None] * design))
    coef = normal_inv @ (design.T @ (w * y))
    if sigma is not None:
        return Parabola(coef, normal_inv, shift, len(t) - 3, GIVEN)
    rss = float(np.sum((y - design @ coef) ** 2))
    model, dof, p = RESIDUALS, len(t) - 3, None
    if spread.dof:
        p = _lack_of_fit_p(rss, spread)
        model = SEEDS_LACK_OF_FIT if p is not None and p < LACK_OF_FIT_P else SEEDS
    if model == SEEDS_LACK_OF_FIT:
        # The seed errors times the Birge ratio: the means' own scatter, on their sizes - 3 dof.
        dof = spread.sizes - 3
        rss -= spread.sum_squares
    min_dof = 3 if errors == "student" else 1
    if dof >= min_dof:
        s2 = rss / dof
        cov = normal_inv * s2 * (dof / (dof - 2) if errors == "student" else 1.0)
    else:
        cov = np.full((3, 3), np.nan)
    return Parabola(coef, cov, shift, dof, model, p)


@dataclass(frozen=True)
class Band:
    """One iso-FLOP band: its runs, their seeds, its parabola (None below 3 sizes) and the vertex."""

    label: str
    compute: float
    rows: np.ndarray
    ln_x: np.ndarray
    y: np.ndarray
    seeds: SeedSpread
    parabola: Parabola | None
    x_opt: float | None
    x_opt_sigma_ln: float | None
    loss_opt: float | None
    loss_opt_sigma: float | None
    flags: tuple[str, ...]

    @property
    def usable(self) -> bool:
        """Whether the band has a vertex with finite errors (needed by any weighted fit)."""
        return (
            self.x_opt is not None
            and np.isfinite(self.x_opt_sigma_ln)
            and np.isfinite(self.loss_opt_sigma)
            and self.x_opt_sigma_ln > 0
        )

    def size_means(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(x, mean y, 1 sigma of the mean from the seeds)`` per size, in increasing x; the sigmas
        are the pooled seed sd over sqrt(seeds at that size), None when no size is repeated."""
        counts = np.bincount(self.seeds.size_of_run)
        x = np.exp(np.bincount(self.seeds.size_of_run, self.ln_x) / counts)
        means = np.bincount(self.seeds.size_of_run, self.y) / counts
        sd = self.seeds.sd
        return x, means, None if sd is None else sd / np.sqrt(counts)

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        p = self.parabola
        return {
            "label": self.label,
            "compute": self.compute,
            "n_runs": len(self.rows),
            "sizes": self.seeds.sizes,
            "seeds": self.seeds.seeds,
            "seed_sd": self.seeds.sd,
            "seed_dof": self.seeds.dof,
            "error_model": None if p is None else p.error_model,
            "error_dof": None if p is None else p.dof,
            "lack_of_fit_p": None if p is None else p.lack_of_fit_p,
            "x_range": [float(np.exp(self.ln_x.min())), float(np.exp(self.ln_x.max()))],
            "x_opt": self.x_opt,
            "x_opt_sigma_ln": self.x_opt_sigma_ln,
            "loss_opt": self.loss_opt,
            "loss_opt_sigma": self.loss_opt_sigma,
            "curvature": None if self.parabola is None else float(self.parabola.coef[0]),
            "curvature_sigma": None
            if self.parabola is None
            else float(np.sqrt(self.parabola.cov[0, 0])),
            "flags": list(self.flags),
        }


def fit_band(
    label: str,
    compute: float,
    rows: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    sigma: np.ndarray | None = None,
    *,
    curvature_sigmas: float = 2.0,
    band_errors: str = "student",
) -> Band:
    """Fit one band's parabola in ``ln x`` and flag it (see the module docstring)."""
    ln_x = np.log(np.asarray(x, dtype=np.float64))
    y = np.asarray(y, dtype=np.float64)
    seeds = seed_spread(ln_x, y)
    if seeds.sizes < 3:
        return Band(label, compute, rows, ln_x, y, seeds, None, None, None, None, None, (TOO_FEW_POINTS,))
    parabola = fit_parabola(ln_x, y, sigma, errors=band_errors)
    flags = []
    if np.isnan(parabola.cov).any():
        flags.append(NO_ERROR_ESTIMATE)
    c2 = parabola.coef[0]
    c2_sigma = np.sqrt(parabola.cov[0, 0])
    if c2 <= 0:
        flags.append(NON_POSITIVE_CURVATURE)
    elif not c2 > curvature_sigmas * c2_sigma:
        # A NaN sigma also lands here: an unmeasured curvature is not a significant one.
        flags.append(INSIGNIFICANT_CURVATURE)
    ln_x_opt, loss_opt = parabola.vertex()
    sig_x, sig_l = parabola.vertex_sigmas()
    if not ln_x.min() <= ln_x_opt <= ln_x.max():
        flags.append(VERTEX_OUTSIDE_RANGE)
    return Band(
        label, compute, rows, ln_x, y, seeds, parabola,
        float(np.exp(ln_x_opt)), sig_x, loss_opt, sig_l, tuple(flags),
    )


def group_bands(
    compute: np.ndarray, labels: np.ndarray | None = None, *, rtol: float = 0.1
) -> list[tuple[str, np.ndarray]]:
    """Rows of each compute band, in increasing compute: by ``labels`` when given, else greedily
    from the smallest budget, a band taking every run within a factor ``1 + rtol`` of its first."""
    compute = np.asarray(compute, dtype=np.float64)
    if labels is not None:
        groups = [(str(lab), np.flatnonzero(labels == lab)) for lab in dict.fromkeys(labels)]
    else:
        order = np.argsort(compute, kind="stable")
        ln_c = np.log(compute[order])
        groups, start = [], 0
        for i in range(1, len(order) + 1):
            if i == len(order) or ln_c[i] - ln_c[start] > np.log1p(rtol):
                rows = np.sort(order[start:i])
                groups.append((f"{np.exp(ln_c[start:i].mean()):.3g}", rows))
                start = i
    return sorted(groups, key=lambda g: np.mean(np.log(compute[g[1]])))


@dataclass(frozen=True)
class IsoflopResult:
    """Bands, the power law of their optimal ``x``, and the optimal loss against compute."""

    x_name: str
    y_name: str
    compute_convention: str
    bands: list[Band]
    included: list[str]
    power_law: LogPowerLawFit | None
    loss_without_constant: PowerLawFit | None
    loss_with_constant: PowerLawFit | None
    comparison: dict | None
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready summary (keys as the CLI documents)."""
        def opt(fit):
            return None if fit is None else fit.to_dict()

        loss = {
            "with_constant": opt(self.loss_with_constant),
            "without_constant": opt(self.loss_without_constant),
            "comparison": self.comparison,
        }
        return {
            "x": self.x_name,
            "y": self.y_name,
            "compute_convention": self.compute_convention,
            "bands": [band.to_dict() for band in self.bands],
            "included_bands": self.included,
            "power_law": opt(self.power_law),
            "loss_vs_compute": loss,
            "notes": self.notes,
        }


def isoflop_fit(
    compute: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    *,
    labels: np.ndarray | None = None,
    sigma: np.ndarray | None = None,
    rtol: float = 0.1,
    curvature_sigmas: float = 2.0,
    band_errors: str = "student",
    include_flagged: bool = False,
    covariance: str = "absolute",
    x_name: str = "params",
    y_name: str = "loss",
    compute_convention: str = "given",
) -> IsoflopResult:
    """The whole iso-FLOP analysis on arrays (one entry per run).

    ``x_opt(C) = k C^a`` is fitted in log space weighted by ``sigma(ln x_opt)``; ``L_opt(C)`` by
    ``a C^b`` and ``a C^b + L_inf`` weighted by ``sigma(L_opt)``; both with the ``covariance``
    convention of :mod:`motionscale.scaling.powerlaw` (default absolute: the vertex errors are
    already estimated from each band's residuals). ``rtol`` must be finite and > 0,
    ``curvature_sigmas`` finite and >= 0 (a :class:`~motionscale.errors.ConfigError` otherwise: a NaN
    would flag or group every band silently).
    """
    from motionscale.errors import ConfigError

    if not (np.isfinite(rtol) and rtol > 0):
        raise ConfigError(f"rtol must be a finite number > 0, got {rtol}")
    if not (np.isfinite(curvature_sigmas) and curvature_sigmas >= 0):
        raise ConfigError(f"curvature_sigmas must be a finite number >= 0, got {curvature_sigmas}")
    compute = np.asarray(compute, dtype=np.float64)
    bands = []
    for label, rows in group_bands(compute, labels, rtol=rtol):
        band_c = float(np.exp(np.log(compute[rows]).mean()))
        band_sigma = None if sigma is None else np.asarray(sigma)[rows]
        bands.append(
            fit_band(label, band_c, rows, np.asarray(x)[rows], np.asarray(y)[rows], band_sigma,
                     curvature_sigmas=curvature_sigmas, band_errors=band_errors)
        )
    chosen = [b for b in bands if b.usable and (include_flagged or not b.flags)]
    notes = []
    left_out = [b.label for b in bands if b not in chosen]
    if left_out:
        notes.append(f"bands left out of the power-law fits: {', '.join(left_out)}")
    c = np.array([b.compute for b in chosen])
    power_law = loss0 = loss1 = comparison = None
    if len(chosen) >= 2:
        power_law = fit_log_power_law(
            c, np.array([b.x_opt for b in chosen]), np.array([b.x_opt_sigma_ln for b in chosen]),
            covariance=covariance,
        )
        l_opt = np.array([b.loss_opt for b in chosen])
        l_sig = np.array([b.loss_opt_sigma for b in chosen])
        loss0 = fit_power_law(c, l_opt, l_sig, with_constant=False, covariance=covariance)
        if len(chosen) >= 3:
            loss1 = fit_power_law(c, l_opt, l_sig, with_constant=True, covariance=covariance)
            comparison = compare_forms(loss0, loss1)
        else:
            notes.append("fewer than 3 usable bands: no fit with a constant")
    else:
        notes.append("fewer than 2 usable bands: no power-law fits")
    return IsoflopResult(
        x_name, y_name, compute_convention, bands, [b.label for b in chosen],
        power_law, loss0, loss1, comparison, notes,
    )


def isoflop_from_table(
    table: RunsTable,
    *,
    x: str = "params",
    y: str = "loss",
    y_sigma: str | None = None,
    **kwargs,
) -> IsoflopResult:
    """:func:`isoflop_fit` on a runs table; bands from its ``band`` column when it has one."""
    compute, convention = training_compute(table)
    labels = table.labels("band") if table.has("band") else None
    sigma = None if y_sigma is None else table.numeric(y_sigma)
    return isoflop_fit(
        compute, table.numeric(x), table.numeric(y), labels=labels, sigma=sigma,
        x_name=x, y_name=y, compute_convention=convention, **kwargs,
    )
