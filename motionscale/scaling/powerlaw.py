"""Power-law fits with full covariances and first-order error propagation (report Appendix B).

Two fitters, for two kinds of quantity:

- :func:`fit_log_power_law`: ``y = k C^a`` as a straight line ``ln y = ln k0 + a (ln C - ln C0)``,
  weighted by errors given on ``ln y`` (the iso-FLOP vertices x_opt carry ``sigma(ln x_opt)``).
- :func:`fit_power_law`: ``y = a' (C/C0)^b [+ c]`` by nonlinear least squares on ``y`` itself,
  with or without the constant (``L_inf``); both forms are fitted on the same residual scale so
  their chi-squares can be compared (:func:`compare_forms`).

``C0`` is the geometric mean of the abscissae: rescaling keeps ``C^b`` near 1 so the problem is
well conditioned, and the reported prefactor is transformed back to ``C`` in its own units.

Covariance convention (``covariance=``): ``"absolute"`` takes the given sigmas as the true 1-sigma
errors, ``Sigma = (J^T W J)^-1``; ``"scaled"`` multiplies that by chi2/dof, i.e. the sigmas only
give relative weights and their scale is estimated from the residuals (scipy ``curve_fit``'s
default). Default: absolute when sigmas are given, scaled when they are not (unit weights).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize, stats

COVARIANCE_CONVENTIONS = ("absolute", "scaled")


def _convention(sigma: np.ndarray | None, covariance: str | None) -> str:
    if covariance is None:
        return "absolute" if sigma is not None else "scaled"
    if covariance not in COVARIANCE_CONVENTIONS:
        raise ValueError(f"covariance must be one of {COVARIANCE_CONVENTIONS}, not {covariance!r}")
    if covariance == "absolute" and sigma is None:
        raise ValueError("covariance='absolute' needs per-point sigmas")
    return covariance


def _scale_covariance(cov: np.ndarray, chi2: float, dof: int, convention: str) -> np.ndarray:
    if convention == "absolute":
        return cov
    if dof <= 0:
        return np.full_like(cov, np.nan)
    return cov * (chi2 / dof)


def _sigmas(sigma, n: int) -> np.ndarray | None:
    if sigma is None:
        return None
    sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (n,))
    if not np.all(np.isfinite(sigma) & (sigma > 0)):
        raise ValueError("sigmas must be finite and > 0")
    return sigma


@dataclass(frozen=True)
class LogPowerLawFit:
    """``y = prefactor * C^exponent`` fitted as a line in log space about the pivot ``C0``.

    ``cov`` is the covariance of ``(ln k0, exponent)`` where ``k0`` is the value at ``C0``.
    """

    ln_k0: float
    exponent: float
    cov: np.ndarray
    pivot: float
    chi2: float
    dof: int
    covariance: str

    @property
    def exponent_sigma(self) -> float:
        """1-sigma error of the exponent."""
        return float(np.sqrt(self.cov[1, 1]))

    @property
    def prefactor(self) -> float:
        """``k`` in ``y = k C^a`` with ``C`` in its own units."""
        return float(np.exp(self.ln_k0 - self.exponent * np.log(self.pivot)))

    @property
    def prefactor_sigma_ln(self) -> float:
        """1-sigma error of ``ln k`` (strongly anti-correlated with the exponent far from C0)."""
        j = np.array([1.0, -np.log(self.pivot)])
        return float(np.sqrt(j @ self.cov @ j))

    def predict_ln(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``ln y`` at ``c`` and its 1-sigma error from ``J Sigma J^T`` with ``J = [1, ln(C/C0)]``."""
        t = np.log(np.asarray(c, dtype=np.float64) / self.pivot)
        jac = np.stack([np.ones_like(t), t], axis=-1)
        var = np.einsum("...i,ij,...j->...", jac, self.cov, jac)
        return self.ln_k0 + self.exponent * t, np.sqrt(var)

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "form": "k * C^a (fitted in log space)",
            "exponent": self.exponent,
            "exponent_sigma": self.exponent_sigma,
            "prefactor": self.prefactor,
            "prefactor_sigma_ln": self.prefactor_sigma_ln,
            "pivot": self.pivot,
            "chi2": self.chi2,
            "dof": self.dof,
            "covariance": self.covariance,
        }


def fit_log_power_law(
    c: np.ndarray, y: np.ndarray, sigma_ln: np.ndarray | None = None, *, covariance: str | None = None
) -> LogPowerLawFit:
    """Weighted least-squares line through ``(ln c, ln y)`` with errors ``sigma_ln`` on ``ln y``."""
    c = np.asarray(c, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if c.shape != y.shape or c.ndim != 1 or len(c) < 2:
        raise ValueError("need at least two (c, y) pairs of equal length")
    if np.any(c <= 0) or np.any(y <= 0):
        raise ValueError("a log-space power law needs c > 0 and y > 0")
    sigma_ln = _sigmas(sigma_ln, len(c))
    convention = _convention(sigma_ln, covariance)
    pivot = float(np.exp(np.mean(np.log(c))))
    t = np.log(c / pivot)
    w = np.ones_like(t) if sigma_ln is None else 1.0 / sigma_ln**2
    design = np.stack([np.ones_like(t), t], axis=1)
    normal = design.T @ (w[:, None] * design)
    cov = np.linalg.inv(normal)
    theta = cov @ (design.T @ (w * np.log(y)))
    resid = np.log(y) - design @ theta
    chi2 = float(np.sum(w * resid**2))
    dof = len(c) - 2
    cov = _scale_covariance(cov, chi2, dof, convention)
    return LogPowerLawFit(float(theta[0]), float(theta[1]), cov, pivot, chi2, dof, convention)


@dataclass(frozen=True)
class PowerLawFit:
    """``y = a' (C/C0)^b + c`` (``c`` fixed at 0 when ``with_constant`` is False).

    ``theta`` is ``(a', b[, c])`` and ``cov`` its covariance in the rescaled parametrisation.
    """

    theta: np.ndarray
    cov: np.ndarray
    pivot: float
    with_constant: bool
    chi2: float
    n: int
    covariance: str

    @property
    def dof(self) -> int:
        """Points minus fitted parameters."""
        return self.n - len(self.theta)

    @property
    def exponent(self) -> float:
        """The exponent ``b``."""
        return float(self.theta[1])

    @property
    def exponent_sigma(self) -> float:
        """1-sigma error of ``b``."""
        return float(np.sqrt(self.cov[1, 1]))

    @property
    def constant(self) -> float:
        """``c`` (``L_inf``), 0 for the pure power law."""
        return float(self.theta[2]) if self.with_constant else 0.0

    @property
    def constant_sigma(self) -> float:
        """1-sigma error of ``c`` (0 for the pure power law)."""
        return float(np.sqrt(self.cov[2, 2])) if self.with_constant else 0.0

    @property
    def prefactor(self) -> float:
        """``a`` in ``y = a C^b + c`` with ``C`` in its own units: ``a' C0^-b``."""
        return float(self.theta[0] * self.pivot ** (-self.theta[1]))

    @property
    def prefactor_sigma(self) -> float:
        """1-sigma error of ``a`` by the delta method (``da/da' = C0^-b``, ``da/db = -a ln C0``)."""
        j = np.zeros(len(self.theta))
        j[0] = self.pivot ** (-self.theta[1])
        j[1] = -self.prefactor * np.log(self.pivot)
        return float(np.sqrt(j @ self.cov @ j))

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """``d y / d theta`` at ``x``: ``[s^b, a' s^b ln s(, 1)]`` with ``s = x / C0`` (Appendix B)."""
        s = np.asarray(x, dtype=np.float64) / self.pivot
        sb = s ** self.theta[1]
        cols = [sb, self.theta[0] * sb * np.log(s)]
        if self.with_constant:
            cols.append(np.ones_like(s))
        return np.stack(cols, axis=-1)

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``y`` at ``x`` and its 1-sigma error ``sqrt(J Sigma J^T)``."""
        s = np.asarray(x, dtype=np.float64) / self.pivot
        mean = self.theta[0] * s ** self.theta[1] + self.constant
        jac = self.jacobian(x)
        return mean, np.sqrt(np.einsum("...i,ij,...j->...", jac, self.cov, jac))

    def slope_ln(self, x: np.ndarray) -> np.ndarray:
        """``dy / d ln x`` at ``x``: ``a' b s^b``."""
        s = np.asarray(x, dtype=np.float64) / self.pivot
        return self.theta[0] * self.theta[1] * s ** self.theta[1]

    def solve(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ``x`` at which the curve reaches ``y`` and the 1-sigma error of ``ln x``.

        ``ln x = ln C0 + ln u / b`` with ``u = (y - c) / a'``, so ``J = [-1/(a' b), -ln u / b^2,
        -1/(b (y - c))]``. NaN where ``u <= 0`` (the level is beyond the asymptote ``c``).
        """
        y = np.asarray(y, dtype=np.float64)
        a, b = self.theta[0], self.theta[1]
        u = (y - self.constant) / a
        with np.errstate(invalid="ignore", divide="ignore"):
            ln_u = np.where(u > 0, np.log(np.where(u > 0, u, 1.0)), np.nan)
            cols = [np.full_like(y, -1.0 / (a * b)), -ln_u / b**2]
            if self.with_constant:
                cols.append(-1.0 / (b * (y - self.constant)))
        jac = np.stack(cols, axis=-1)
        sigma = np.sqrt(np.einsum("...i,ij,...j->...", jac, self.cov, jac))
        return self.pivot * np.exp(ln_u / b), np.where(np.isnan(ln_u), np.nan, sigma)

    def to_dict(self) -> dict:
        """JSON-ready summary, prefactor in the abscissa's own units."""
        return {
            "form": "a * C^b + L_inf" if self.with_constant else "a * C^b",
            "prefactor": self.prefactor,
            "prefactor_sigma": self.prefactor_sigma,
            "exponent": self.exponent,
            "exponent_sigma": self.exponent_sigma,
            "constant": self.constant,
            "constant_sigma": self.constant_sigma,
            "pivot": self.pivot,
            "chi2": self.chi2,
            "dof": self.dof,
            "covariance": self.covariance,
        }


def _power_model(theta: np.ndarray, s: np.ndarray, with_constant: bool) -> np.ndarray:
    return theta[0] * s ** theta[1] + (theta[2] if with_constant else 0.0)


def _start(s: np.ndarray, y: np.ndarray, w: np.ndarray, with_constant: bool) -> np.ndarray:
    """A starting point: for each trial constant, a straight line through ln|y - c| vs ln s."""
    span = float(np.ptp(y)) or float(np.abs(y).max()) or 1.0
    trials = [0.0]
    if with_constant:
        gaps = span * np.geomspace(1e-3, 1e2, 41)
        trials = np.concatenate([y.min() - gaps, y.max() + gaps])
    best, best_cost = None, np.inf
    ln_s = np.log(s)
    for c in trials:
        shifted = y - c
        sign = np.sign(shifted[0])
        if sign == 0 or np.any(np.sign(shifted) != sign):
            continue
        slope, intercept = np.polyfit(ln_s, np.log(np.abs(shifted)), 1)
        theta = np.array([sign * np.exp(intercept), slope] + ([c] if with_constant else []))
        cost = float(np.sum((w * (y - _power_model(theta, s, with_constant))) ** 2))
        if cost < best_cost:
            best, best_cost = theta, cost
    if best is None:
        raise ValueError("y changes sign: a power law without constant cannot fit it")
    return best


def fit_power_law(
    x: np.ndarray,
    y: np.ndarray,
    sigma: np.ndarray | None = None,
    *,
    with_constant: bool = True,
    covariance: str | None = None,
) -> PowerLawFit:
    """Fit ``y = a x^b (+ c)`` by (weighted) nonlinear least squares with an analytic Jacobian.

    ``x`` is rescaled by its geometric mean before fitting. Starts from the best log-linear fit
    over a grid of trial constants, then Levenberg-Marquardt to machine-precision tolerances.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    k = 3 if with_constant else 2
    if x.shape != y.shape or x.ndim != 1 or len(x) < k:
        raise ValueError(f"need at least {k} (x, y) pairs of equal length")
    if np.any(x <= 0):
        raise ValueError("a power law needs x > 0")
    sigma = _sigmas(sigma, len(x))
    convention = _convention(sigma, covariance)
    pivot = float(np.exp(np.mean(np.log(x))))
    s = x / pivot
    w = np.ones_like(s) if sigma is None else 1.0 / sigma
    ln_s = np.log(s)

    def residuals(theta):
        return w * (_power_model(theta, s, with_constant) - y)

    def jacobian(theta):
        sb = s ** theta[1]
        cols = [sb, theta[0] * sb * ln_s] + ([np.ones_like(s)] if with_constant else [])
        return w[:, None] * np.stack(cols, axis=1)

    theta0 = _start(s, y, w, with_constant)
    sol = optimize.least_squares(
        residuals, theta0, jac=jacobian, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15,
        max_nfev=20000,
    )
    jac = jacobian(sol.x)
    cov = np.linalg.pinv(jac.T @ jac)
    chi2 = float(np.sum(sol.fun**2))
    cov = _scale_covariance(cov, chi2, len(x) - k, convention)
    return PowerLawFit(sol.x.copy(), cov, pivot, with_constant, chi2, len(x), convention)


def compare_forms(without: PowerLawFit, with_constant: PowerLawFit) -> dict:
    """Which of ``a C^b`` and ``a C^b + L_inf`` (fitted to the same points) describes them better.

    AIC: with absolute sigmas ``chi2 + 2k``; with scaled ones ``n ln(RSS/n) + 2k`` (Gaussian
    likelihood with the variance estimated). The nested F-test
    ``F = (RSS0 - RSS1) / (RSS1 / (n - 3))`` on (1, n - 3) degrees of freedom needs no sigma
    scale. ``preferred`` is the form with the lower AIC.
    """
    n = with_constant.n
    rss0, rss1 = without.chi2, with_constant.chi2
    if with_constant.covariance == "absolute":
        aic0, aic1 = rss0 + 4.0, rss1 + 6.0
    else:
        floor = np.finfo(float).tiny
        aic0 = n * np.log(max(rss0, floor) / n) + 4.0
        aic1 = n * np.log(max(rss1, floor) / n) + 6.0
    out = {"aic_without_constant": float(aic0), "aic_with_constant": float(aic1)}
    dof = n - 3
    if dof > 0 and rss1 > 0:
        f = max(rss0 - rss1, 0.0) / (rss1 / dof)
        out.update(f_statistic=float(f), f_test_p=float(stats.f.sf(f, 1, dof)))
    else:
        out.update(f_statistic=None, f_test_p=None)
    out["preferred"] = "with_constant" if aic1 < aic0 else "without_constant"
    return out
