"""Parametric fit of ``L(N, D) = E + A / N^alpha + B / D^beta`` (Chinchilla approach 3).

Fitted as ``ln L_hat = LSE(a - alpha ln N, b - beta ln D, e)`` with ``A = e^a``, ``B = e^b``,
``E = e^e`` against ``ln L``, minimising the summed Huber loss (``delta = 1e-3``) of the residuals
with L-BFGS-B and the analytic gradient.

Convergence: L-BFGS-B stops when ``(f_k - f_k+1) / max(|f_k|, |f_k+1|, 1) <= ftol``; the ``max(.., 1)``
makes that an *absolute* test when the objective is small, and a Huber sum with ``delta = 1e-3`` is
about ``1e-4``, so the default ``ftol`` (2.2e-9) stops far from the optimum. The objective is
therefore divided by ``delta^2`` (so a residual of ``delta`` costs 1/2), ``ftol``/``gtol`` are set
near machine precision, and the final gradient norm of the *unscaled* objective is reported and
checked against ``1e-6 * delta * n`` (each run contributes at most ``delta`` to a component).

Starts: the objective is evaluated, vectorised, on a grid of initialisations; L-BFGS-B runs from the
best few; the lowest end point wins.

Errors: ``--bootstrap N`` refits on N resamples of the runs (seeded), starting from the full-data
optimum and the best grid points, and reports the standard deviation and the 2.5/16/84/97.5
percentiles of every parameter and of the derived exponents. Without the bootstrap, the derived
exponents' sigmas come from the delta method applied to the Gauss-Newton covariance
``s^2 (J^T J)^-1`` of ``ln L_hat`` (least-squares asymptotics, ``s^2 = sum r^2 / (n - 5)``). That
ignores the Huber weighting (with ``delta = 1e-3`` and percent-level noise the fit is close to a
least-absolute-deviations one, which is less efficient than least squares), so it runs low — by
about 20 % for ``alpha`` on the synthetic studies of the tests; use the bootstrap for intervals.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np
from scipy import optimize
from scipy.special import logsumexp, softmax
from threadpoolctl import threadpool_limits

from motionscale.errors import SchemaError
from motionscale.scaling.table import RunsTable

HUBER_DELTA = 1e-3
PARAM_NAMES = ("a", "b", "e", "alpha", "beta")
# Chinchilla's grid, thinned: it is only used to pick the starts of the local searches.
DEFAULT_GRID = {
    "a": np.arange(0.0, 30.0, 5.0),
    "b": np.arange(0.0, 30.0, 5.0),
    "e": np.arange(-1.0, 1.5, 0.5),
    "alpha": np.array([0.0, 0.25, 0.5, 1.0, 1.5, 2.0]),
    "beta": np.array([0.0, 0.25, 0.5, 1.0, 1.5, 2.0]),
}


def _terms(theta: np.ndarray, ln_n: np.ndarray, ln_d: np.ndarray) -> np.ndarray:
    """``[a - alpha ln N, b - beta ln D, e]`` for each run: shape ``[..., n, 3]``."""
    a, b, e, alpha, beta = (theta[..., i, None] for i in range(5))
    first, second = a - alpha * ln_n, b - beta * ln_d
    return np.stack([first, second, np.broadcast_to(e, first.shape)], axis=-1)


def predict_ln_loss(theta: np.ndarray, n: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``ln L_hat(N, D)`` for parameters ``theta = (a, b, e, alpha, beta)``."""
    return logsumexp(_terms(np.asarray(theta, float), np.log(n), np.log(d)), axis=-1)


def huber(r: np.ndarray, delta: float = HUBER_DELTA) -> np.ndarray:
    """Huber loss: ``r^2/2`` for ``|r| <= delta``, ``delta (|r| - delta/2)`` beyond."""
    ar = np.abs(r)
    return np.where(ar <= delta, 0.5 * r**2, delta * (ar - 0.5 * delta))


def objective(
    theta: np.ndarray, ln_n: np.ndarray, ln_d: np.ndarray, ln_l: np.ndarray, delta: float = HUBER_DELTA
) -> tuple[float, np.ndarray]:
    """Summed Huber loss of ``ln L_hat - ln L`` and its analytic gradient in ``theta``."""
    terms = _terms(theta, ln_n, ln_d)
    # logsumexp and softmax by hand: scipy's versions cost more than the arithmetic at this size.
    top = terms.max(axis=-1, keepdims=True)
    ex = np.exp(terms - top)
    total = ex.sum(axis=-1)
    r = top[:, 0] + np.log(total) - ln_l
    w = ex / total[:, None]
    psi = np.clip(r, -delta, delta)
    grad = np.array([
        np.sum(psi * w[:, 0]),
        np.sum(psi * w[:, 1]),
        np.sum(psi * w[:, 2]),
        -np.sum(psi * w[:, 0] * ln_n),
        -np.sum(psi * w[:, 1] * ln_d),
    ])
    return float(np.sum(huber(r, delta))), grad


def _grid_starts(ln_n, ln_d, ln_l, grid: dict, keep: int, delta: float) -> np.ndarray:
    starts = np.array(list(product(*(grid[k] for k in PARAM_NAMES))), dtype=np.float64)
    values = np.empty(len(starts))
    for lo in range(0, len(starts), 512):  # chunks bound the [chunk, n, 3] temporary
        chunk = starts[lo : lo + 512]
        r = logsumexp(_terms(chunk, ln_n, ln_d), axis=-1) - ln_l
        values[lo : lo + 512] = huber(r, delta).sum(axis=-1)
    return starts[np.argsort(values)[:keep]]


def _minimise(starts, ln_n, ln_d, ln_l, delta):
    scale = 1.0 / delta**2

    def scaled(theta):
        f, g = objective(theta, ln_n, ln_d, ln_l, delta)
        return f * scale, g * scale

    best = None
    # L-BFGS-B calls BLAS on 5-vectors thousands of times; waking BLAS threads for each call made
    # the fit ~10x slower on a loaded machine, so BLAS is held to one thread meanwhile.
    with threadpool_limits(limits=1, user_api="blas"):
        for start in starts:
            res = optimize.minimize(
                scaled, start, jac=True, method="L-BFGS-B",
                options={"ftol": 1e-15, "gtol": 1e-10, "maxiter": 20000, "maxfun": 40000,
                         "maxcor": 20},
            )
            if best is None or res.fun < best.fun:
                best = res
    return best


@dataclass(frozen=True)
class ParametricFit:
    """Fitted ``L = E + A/N^alpha + B/D^beta`` with convergence diagnostics and errors."""

    theta: np.ndarray
    objective: float
    gradient_norm: float
    converged: bool
    n_runs: int
    cov: np.ndarray
    bootstrap: np.ndarray | None

    @property
    def E(self) -> float:
        """Irreducible loss ``E``."""
        return float(np.exp(self.theta[2]))

    @property
    def A(self) -> float:
        """``A``."""
        return float(np.exp(self.theta[0]))

    @property
    def B(self) -> float:
        """``B``."""
        return float(np.exp(self.theta[1]))

    @property
    def alpha(self) -> float:
        """Parameter exponent ``alpha``."""
        return float(self.theta[3])

    @property
    def beta(self) -> float:
        """Data exponent ``beta``."""
        return float(self.theta[4])

    @property
    def n_opt_exponent(self) -> float:
        """``a`` in ``N_opt ∝ C^a``: ``beta / (alpha + beta)``."""
        return self.beta / (self.alpha + self.beta)

    @property
    def d_opt_exponent(self) -> float:
        """``b`` in ``D_opt ∝ C^b``: ``alpha / (alpha + beta)``."""
        return self.alpha / (self.alpha + self.beta)

    def predict(self, n: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Fitted loss at ``(n, d)``."""
        return np.exp(predict_ln_loss(self.theta, n, d))

    def _derived(self, theta: np.ndarray) -> np.ndarray:
        """``(E, A, B, alpha, beta, n_opt_exponent, d_opt_exponent)`` from raw parameters ``[..., 5]``."""
        alpha, beta = theta[..., 3], theta[..., 4]
        return np.stack([
            np.exp(theta[..., 2]), np.exp(theta[..., 0]), np.exp(theta[..., 1]),
            alpha, beta, beta / (alpha + beta), alpha / (alpha + beta),
        ], axis=-1)

    def _delta_sigmas(self) -> np.ndarray:
        a, b, e, alpha, beta = self.theta
        s = alpha + beta
        jac = np.zeros((7, 5))
        jac[0, 2], jac[1, 0], jac[2, 1] = np.exp(e), np.exp(a), np.exp(b)
        jac[3, 3] = jac[4, 4] = 1.0
        jac[5, 3], jac[5, 4] = -beta / s**2, alpha / s**2
        jac[6, 3], jac[6, 4] = beta / s**2, -alpha / s**2
        return np.sqrt(np.einsum("ij,jk,ik->i", jac, self.cov, jac))

    def to_dict(self) -> dict:
        """JSON-ready summary; ``errors`` says whether sigmas are bootstrap or delta-method ones."""
        names = ("E", "A", "B", "alpha", "beta", "n_opt_exponent", "d_opt_exponent")
        values = self._derived(self.theta)
        out = {name: float(v) for name, v in zip(names, values)}
        out.update(
            n_runs=self.n_runs, objective=self.objective, gradient_norm=self.gradient_norm,
            converged=self.converged, huber_delta=HUBER_DELTA,
        )
        if self.bootstrap is not None:
            draws = self._derived(self.bootstrap)
            out["errors"] = "bootstrap"
            out["bootstrap_samples"] = len(self.bootstrap)
            sig = draws.std(axis=0, ddof=1)
            q = np.percentile(draws, [2.5, 16.0, 84.0, 97.5], axis=0)
            out["intervals"] = {
                name: {"p2.5": float(q[0, i]), "p16": float(q[1, i]), "p84": float(q[2, i]),
                       "p97.5": float(q[3, i])}
                for i, name in enumerate(names)
            }
        else:
            out["errors"] = "delta method on the Gauss-Newton covariance (approximate)"
            sig = self._delta_sigmas()
        out.update({f"{name}_sigma": float(s) for name, s in zip(names, sig)})
        return out


def _gauss_newton_cov(theta, ln_n, ln_d, ln_l) -> np.ndarray:
    terms = _terms(theta, ln_n, ln_d)
    w = softmax(terms, axis=-1)
    jac = np.stack([w[:, 0], w[:, 1], w[:, 2], -w[:, 0] * ln_n, -w[:, 1] * ln_d], axis=1)
    r = logsumexp(terms, axis=-1) - ln_l
    dof = len(r) - 5
    if dof <= 0:
        return np.full((5, 5), np.nan)
    return np.linalg.pinv(jac.T @ jac) * float(r @ r / dof)


def fit_parametric(
    n: np.ndarray,
    d: np.ndarray,
    loss: np.ndarray,
    *,
    bootstrap: int = 0,
    seed: int = 0,
    grid: dict | None = None,
    starts: int = 8,
    delta: float = HUBER_DELTA,
) -> ParametricFit:
    """Fit the parametric law to runs ``(n, d, loss)``; ``bootstrap`` resamples for intervals."""
    ln_n, ln_d, ln_l = (np.log(np.asarray(v, dtype=np.float64)) for v in (n, d, loss))
    if len(ln_l) < 6:
        raise ValueError("the parametric fit needs at least 6 runs (5 parameters)")
    grid = DEFAULT_GRID if grid is None else grid
    start_points = _grid_starts(ln_n, ln_d, ln_l, grid, starts, delta)
    best = _minimise(start_points, ln_n, ln_d, ln_l, delta)
    value, grad = objective(best.x, ln_n, ln_d, ln_l, delta)
    grad_norm = float(np.linalg.norm(grad))
    # Judged by the gradient, not by best.success: with ftol near machine precision L-BFGS-B
    # often ends on a line-search failure at the optimum. Each run contributes at most delta to a
    # gradient component, so the scale of "tiny" is delta * n.
    converged = grad_norm <= 1e-6 * delta * len(ln_l)
    draws = None
    if bootstrap > 0:
        rng = np.random.default_rng(seed)
        # The full-data optimum is close to every resample's; the best grid point guards
        # against a resample whose optimum moved to another basin.
        boot_starts = np.vstack([best.x[None, :], start_points[:1]])
        draws = np.empty((bootstrap, 5))
        for i in range(bootstrap):
            idx = rng.integers(0, len(ln_l), len(ln_l))
            draws[i] = _minimise(boot_starts, ln_n[idx], ln_d[idx], ln_l[idx], delta).x
    cov = _gauss_newton_cov(best.x, ln_n, ln_d, ln_l)
    return ParametricFit(best.x.copy(), value, grad_norm, converged, len(ln_l), cov, draws)


def parametric_from_table(table: RunsTable, *, y: str = "loss", **kwargs) -> ParametricFit:
    """:func:`fit_parametric` on a runs table's ``params``, ``examples`` and ``y`` columns."""
    n, d, loss = table.numeric("params"), table.numeric("examples"), table.numeric(y)
    if len(loss) < 6:
        raise SchemaError(f"{len(loss)} runs; the parametric fit needs at least 6", path=table.path)
    return fit_parametric(n, d, loss, **kwargs)
