"""What the FLOPs per example say of the N_opt and D_opt exponents (``study.fits.exponent_check``):
with ``C = f(N) D`` and ``f ∝ N^gamma``, ``gamma a + b = 1`` and ``a + b = 1 + a (1 - gamma)``, not 1."""

from __future__ import annotations

import numpy as np
import pytest

from motionscale.scaling.table import RunsTable
from motionscale.study.fits import analyse


def _study(gamma: float, rng: np.random.Generator) -> RunsTable:
    """An iso-FLOP study of 5 budgets x 9 sizes where a run of N parameters costs
    ``f(N) = 100 N^gamma`` FLOPs per example and the loss is ``1 + 40 / N^0.35 + 300 / D^0.3``."""
    columns: dict[str, list] = {name: [] for name in ("params", "examples", "compute", "loss", "band")}
    for i, budget in enumerate(np.geomspace(1e12, 1e14, 5)):
        # Centred on the band's optimum, where 0.35 A N^-0.35 = 0.3 gamma B D^-0.3.
        centre = (0.35 * 40 / (0.3 * gamma * 300 * 100**0.3) * budget**0.3) ** (1 / (0.35 + 0.3 * gamma))
        for n in centre * np.exp(np.linspace(-1.6, 1.6, 9)):
            d = budget / (100.0 * n**gamma)
            loss = (1 + 40 / n**0.35 + 300 / d**0.3) * np.exp(0.002 * rng.standard_normal())
            for name, value in zip(columns, (n, d, budget, loss, f"C{i}")):
                columns[name].append(str(value))
    return RunsTable("synthetic", columns)


@pytest.mark.parametrize("gamma", [1.0, 0.6])
def test_the_exponents_obey_gamma_a_plus_b_and_a_plus_b_is_one_only_for_gamma_one(gamma):
    fits, _ = analyse(_study(gamma, np.random.default_rng(0)), bootstrap=0)
    check = fits["exponent_check"]
    assert check["flops_per_example_exponent"] == pytest.approx(gamma, abs=1e-9)
    assert check["sum"] == pytest.approx(1.0, abs=1e-6)  # D_opt = C / f(N_opt) vertex by vertex
    a = fits["n_opt"]["exponent"]
    assert check["a_plus_b"] == pytest.approx(1 + a * (1 - gamma), abs=1e-6) == check["a_plus_b_implied"]
    if gamma < 1:
        assert check["a_plus_b"] - 1 > 5 * check["a_plus_b_error"]  # a + b = 1 would be refuted


def test_no_check_without_both_exponents():
    table = _study(1.0, np.random.default_rng(1))
    few = RunsTable("few", {k: v[:9] for k, v in table.raw.items()})  # one band: no power law
    fits, _ = analyse(few, bootstrap=0)
    assert fits["n_opt"] is None and fits["exponent_check"] is None
