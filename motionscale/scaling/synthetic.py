"""Runs tables drawn from a known scaling law, to check that the fits recover what they should.

The law is Chinchilla's ``L(N, D) = E + A / N^alpha + B / D^beta`` with compute ``C = k N D``
(``k = 6`` by default, the ``C ~= 6 N D`` rule). Minimising ``L`` on ``k N D = C`` gives
``N_opt = G (C/k)^(beta/(alpha+beta))``, ``D_opt = (C/k) / N_opt`` with
``G = (alpha A / (beta B))^(1/(alpha+beta))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motionscale.scaling.parametric import optimal_exponents


@dataclass(frozen=True)
class ChinchillaLaw:
    """``L(N, D) = E + A / N^alpha + B / D^beta`` and its compute-optimal frontier for ``C = k N D``."""

    E: float = 1.7
    A: float = 400.0
    B: float = 410.0
    alpha: float = 0.34
    beta: float = 0.28
    k: float = 6.0

    def loss(self, n: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Noise-free loss of ``n`` parameters trained on ``d`` examples."""
        return self.E + self.A / np.asarray(n) ** self.alpha + self.B / np.asarray(d) ** self.beta

    @property
    def n_opt_exponent(self) -> float:
        """``a`` in ``N_opt ∝ C^a`` (:func:`~motionscale.scaling.parametric.optimal_exponents`)."""
        return optimal_exponents(self.alpha, self.beta)[0]

    @property
    def d_opt_exponent(self) -> float:
        """``b`` in ``D_opt ∝ C^b`` (:func:`~motionscale.scaling.parametric.optimal_exponents`)."""
        return optimal_exponents(self.alpha, self.beta)[1]

    @property
    def loss_exponent(self) -> float:
        """``b`` in ``L_opt(C) = a C^b + E``: ``-alpha beta / (alpha + beta)``."""
        return -self.alpha * self.beta / (self.alpha + self.beta)

    def n_opt(self, c: np.ndarray) -> np.ndarray:
        """Compute-optimal parameters at compute ``c``."""
        g = (self.alpha * self.A / (self.beta * self.B)) ** (1.0 / (self.alpha + self.beta))
        return g * (np.asarray(c) / self.k) ** self.n_opt_exponent

    def d_opt(self, c: np.ndarray) -> np.ndarray:
        """Compute-optimal examples at compute ``c``."""
        return np.asarray(c) / self.k / self.n_opt(c)

    def loss_opt(self, c: np.ndarray) -> np.ndarray:
        """Loss on the compute-optimal frontier."""
        return self.loss(self.n_opt(c), self.d_opt(c))


def isoflop_runs(
    law: ChinchillaLaw,
    budgets: np.ndarray,
    *,
    runs_per_band: int = 9,
    half_width: float = 1.5,
    offset: float = 0.3,
    noise: float = 0.005,
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """Columns of an iso-FLOP study: per budget ``runs_per_band`` models log-spaced over
    ``N_opt * exp(±half_width)``, the grid shifted by a uniform random ``±offset`` in ``ln N`` (real
    grids are not centred on the unknown optimum), losses with multiplicative log-normal ``noise``.
    """
    budgets = np.asarray(budgets, dtype=np.float64)
    grid = np.linspace(-half_width, half_width, runs_per_band)
    shifts = rng.uniform(-offset, offset, size=(len(budgets), 1))
    n = law.n_opt(budgets)[:, None] * np.exp(grid[None, :] + shifts)
    c = np.broadcast_to(budgets[:, None], n.shape)
    d = c / law.k / n
    loss = law.loss(n, d) * np.exp(noise * rng.standard_normal(n.shape))
    band = np.broadcast_to(np.arange(len(budgets))[:, None], n.shape)
    return {
        "params": n.ravel(),
        "examples": d.ravel(),
        "compute": c.ravel().copy(),
        "loss": loss.ravel(),
        "band": np.array([f"C{i}" for i in band.ravel()]),
    }


def random_runs(
    law: ChinchillaLaw,
    n_runs: int,
    *,
    params: tuple[float, float] = (1e6, 1e9),
    examples: tuple[float, float] = (1e7, 1e11),
    noise: float = 0.005,
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """Columns of ``n_runs`` runs with log-uniform ``params`` and ``examples`` (for the parametric fit)."""
    n = np.exp(rng.uniform(*np.log(params), size=n_runs))
    d = np.exp(rng.uniform(*np.log(examples), size=n_runs))
    loss = law.loss(n, d) * np.exp(noise * rng.standard_normal(n_runs))
    return {"params": n, "examples": d, "compute": law.k * n * d, "loss": loss}
