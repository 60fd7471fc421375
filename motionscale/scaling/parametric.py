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

Identifiability: the design must pin down all five parameters. With fewer than three distinct
values of N, ``A``, ``alpha`` and ``E`` trade off exactly (two values of ``A/N^alpha`` fit any
alpha), likewise ``B``, ``beta`` and D; with ``ln D`` an affine function of ``ln N`` the two terms
cannot be told apart; duplicated rows add no point. Such designs are refused before the fit
(:func:`check_design`), so the optimiser's ``converged`` and the tiny sigmas of a flat direction
are never reported as a result. Past those counts, ``condition_number`` (of the Jacobian of
``ln L_hat`` at the optimum, columns scaled to unit norm) is reported; above
:data:`MAX_CONDITION` the fit is flagged ``identified: false``.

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
MIN_POINTS = 6
"""Distinct (N, D) points the fit needs: five parameters and one residual degree of freedom."""
MIN_DISTINCT = 3
"""Distinct values of N (and of D) that identify ``alpha`` (``beta``) next to ``A`` and ``E``."""
MAX_CONDITION = 1e5
"""Largest Jacobian condition number of an identified fit. Measured on synthetic studies: runs
spread over 2-3 decades of N and D give 1e2-1e3, 8 runs over half a decade ~8e3 (wide but honest
sigmas); D nearly proportional to N gives 2e5-5e5 (with 0.5 % noise beta comes out 0.01 against a
true 0.28, with a sigma of 0.02), one or two distinct N ~1e16."""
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


def _distinct(values: np.ndarray) -> np.ndarray:
    # ln values rounded to 1e-9: the same N written with a few more digits is the same point.
    return np.round(np.log(np.asarray(values, np.float64)), 9)


def design_summary(n: np.ndarray, d: np.ndarray) -> dict:
    """``{"runs", "distinct_params", "distinct_examples", "distinct_points", "collinear"}`` of a
    design; ``collinear``: ``ln D`` is an affine function of ``ln N`` over the distinct points."""
    ln_n, ln_d = _distinct(n), _distinct(d)
    points = np.unique(np.stack([ln_n, ln_d], axis=1), axis=0)
    centred = points - points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False) if len(points) > 1 else np.zeros(2)
    collinear = bool(len(points) > 1 and sv[-1] <= 1e-9 * max(sv[0], 1e-300))
    return {"runs": int(len(ln_n)), "distinct_params": int(np.unique(ln_n).size),
            "distinct_examples": int(np.unique(ln_d).size), "distinct_points": int(len(points)),
            "collinear": collinear}


def design_problems(design: dict) -> list[str]:
    """Why a :func:`design_summary` cannot identify the five parameters (empty when it can)."""
    problems = []
    if design["distinct_points"] < MIN_POINTS:
        problems.append(f"{design['distinct_points']} distinct (params, examples) points in {design['runs']} runs; "
                        f"the fit needs at least {MIN_POINTS} (repeated rows add none)")
    for key, name, symbol, term in (("distinct_params", "params", "alpha", "A/N^alpha"),
                                    ("distinct_examples", "examples", "beta", "B/D^beta")):
        if design[key] < MIN_DISTINCT:
            problems.append(f"{design[key]} distinct {name} value(s): {symbol} is not identified (needs at least "
                            f"{MIN_DISTINCT}; on fewer, {term} + E fits any exponent)")
    # A line with one coordinate fixed is already reported by the counts above.
    if design["collinear"] and min(design["distinct_params"], design["distinct_examples"]) >= MIN_DISTINCT:
        problems.append("examples is a power of params over every run (ln D affine in ln N): the N and D "
                        "terms cannot be told apart; vary them independently")
    return problems


def check_design(n: np.ndarray, d: np.ndarray, *, path: str | None = None) -> dict:
    """The :func:`design_summary` of runs ``(n, d)``; raises :class:`SchemaError` listing every
    reason the design cannot identify ``alpha`` or ``beta``."""
    design = design_summary(n, d)
    problems = design_problems(design)
    if problems:
        raise SchemaError("the parametric fit cannot be made: " + "; ".join(problems), path=path)
    return design


def condition_number(theta: np.ndarray, n: np.ndarray, d: np.ndarray) -> float:
    """Condition number of the Jacobian of ``ln L_hat`` in ``(a, b, e, alpha, beta)`` at the
    runs, columns scaled to unit norm (so it measures near-dependence, not units)."""
    ln_n, ln_d = np.log(n), np.log(d)
    w = softmax(_terms(np.asarray(theta, float), ln_n, ln_d), axis=-1)
    jac = np.stack([w[:, 0], w[:, 1], w[:, 2], -w[:, 0] * ln_n, -w[:, 1] * ln_d], axis=1)
    norms = np.linalg.norm(jac, axis=0)
    if np.any(norms == 0):
        return float("inf")
    sv = np.linalg.svd(jac / norms, compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")


def optimal_exponents(alpha: float, beta: float) -> tuple[float, float]:
    """``(a, b)`` of the compute-optimal allocation ``N_opt ∝ C^a``, ``D_opt ∝ C^b`` of
    ``L = E + A / N^alpha + B / D^beta`` at ``C ∝ N D``: ``a = beta / (alpha + beta)``,
    ``b = alpha / (alpha + beta)``."""
    return beta / (alpha + beta), alpha / (alpha + beta)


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
    design: dict
    condition_number: float

    @property
    def identified(self) -> bool:
        """Whether the Jacobian at the optimum is well conditioned (:data:`MAX_CONDITION`)."""
        return self.condition_number <= MAX_CONDITION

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
        """``a`` in ``N_opt ∝ C^a`` (:func:`optimal_exponents`)."""
        return optimal_exponents(self.alpha, self.beta)[0]

    @property
    def d_opt_exponent(self) -> float:
        """``b`` in ``D_opt ∝ C^b`` (:func:`optimal_exponents`)."""
        return optimal_exponents(self.alpha, self.beta)[1]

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
            converged=self.converged, huber_delta=HUBER_DELTA, design=dict(self.design),
            condition_number=self.condition_number, identified=self.identified,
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
    """Fit the parametric law to runs ``(n, d, loss)``; ``bootstrap`` resamples for intervals.

    Raises :class:`SchemaError` for a design that cannot identify the parameters
    (:func:`check_design`) and :class:`ValueError` for a negative ``bootstrap``.
    """
    if bootstrap < 0:
        raise ValueError(f"bootstrap must be >= 0, got {bootstrap}")
    ln_n, ln_d, ln_l = (np.log(np.asarray(v, dtype=np.float64)) for v in (n, d, loss))
    design = check_design(n, d)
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
    return ParametricFit(best.x.copy(), value, grad_norm, converged, len(ln_l), cov, draws, design,
                         condition_number(best.x, np.asarray(n, np.float64), np.asarray(d, np.float64)))


def parametric_from_table(table: RunsTable, *, y: str = "loss", **kwargs) -> ParametricFit:
    """:func:`fit_parametric` on a runs table's ``params``, ``examples`` and ``y`` columns."""
    n, d, loss = table.numeric("params"), table.numeric("examples"), table.numeric(y)
    if len(loss) < MIN_POINTS:
        raise SchemaError(f"{len(loss)} runs; the parametric fit needs at least {MIN_POINTS}", path=table.path)
    check_design(n, d, path=table.path)
    return fit_parametric(n, d, loss, **kwargs)
