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

A band is flagged, and left out of the power-law fits unless ``include_flagged=True``, when it has
fewer than 3 runs (no parabola), too few for an error estimate (see above), a curvature that
is not positive or not ``curvature_sigmas`` standard errors above zero, or a vertex outside the
sampled range of ``x`` (an extrapolated optimum).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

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


@dataclass(frozen=True)
class Parabola:
    """``y = c2 t^2 + c1 t + c0`` with ``t = ln x - shift``; ``cov`` is that of ``(c2, c1, c0)``."""

    coef: np.ndarray
    cov: np.ndarray
    shift: float
    dof: int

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
    """Least-squares parabola in ``ln x`` (at least 3 points); covariance as the module says.

    Without ``sigma`` the covariance is NaN when it cannot be estimated (``errors="student"``: fewer
    than 3 residual dof; ``"gaussian"``: none).
    """
    if errors not in BAND_ERRORS:
        raise ValueError(f"errors must be one of {BAND_ERRORS}, not {errors!r}")
    ln_x = np.asarray(ln_x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if len(ln_x) < 3:
        raise ValueError("a parabola needs at least 3 points")
    shift = float(ln_x.mean())
    t = ln_x - shift
    design = np.stack([t**2, t, np.ones_like(t)], axis=1)
    w = np.ones_like(t) if sigma is None else 1.0 / np.asarray(sigma, dtype=np.float64) ** 2
    normal_inv = np.linalg.inv(design.T @ (w[:, None] * design))
    coef = normal_inv @ (design.T @ (w * y))
    dof = len(t) - 3
    min_dof = 3 if errors == "student" else 1
    if sigma is not None:
        cov = normal_inv
    elif dof >= min_dof:
        s2 = float(np.sum((y - design @ coef) ** 2) / dof)
        cov = normal_inv * s2 * (dof / (dof - 2) if errors == "student" else 1.0)
    else:
        cov = np.full((3, 3), np.nan)
    return Parabola(coef, cov, shift, dof)


@dataclass(frozen=True)
class Band:
    """One iso-FLOP band: its runs, its parabola (None below 3 runs) and the vertex."""

    label: str
    compute: float
    rows: np.ndarray
    ln_x: np.ndarray
    y: np.ndarray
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

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "label": self.label,
            "compute": self.compute,
            "n_runs": len(self.rows),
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
    if len(ln_x) < 3 or np.ptp(ln_x) == 0:
        return Band(label, compute, rows, ln_x, y, None, None, None, None, None, (TOO_FEW_POINTS,))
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
        label, compute, rows, ln_x, y, parabola,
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
