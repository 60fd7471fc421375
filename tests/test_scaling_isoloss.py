"""Iso-loss exchange rates and inference-compute crossovers on curves with known answers."""

import numpy as np
import pytest

from motionscale.errors import DataError, SchemaError
from motionscale.scaling.isoloss import crossovers, isoloss

X_A = np.geomspace(1e3, 1e6, 10)
X_B = np.geomspace(3e2, 3e5, 10)
WORTH = 4.0  # one unit of B's x is worth WORTH units of A's: x_B / x_A = 1 / WORTH at equal loss


def observed(x):
    """The loss curve of source A (observed miles in the report's §8)."""
    return 1.0 + 5.0 * (x / 1e3) ** -0.3


def _draw(seed, noise=0.01):
    rng = np.random.default_rng(seed)
    return (observed(X_A) + noise * rng.standard_normal(10),
            observed(WORTH * X_B) + noise * rng.standard_normal(10))


def test_isoloss_recovers_the_exchange_rate():
    y_a, y_b = _draw(1)  # one draw; the statistics are checked in test_isoloss_error_coverage
    result = isoloss(X_A, y_a, X_B, y_b, x_name="miles")
    lo, hi = result.loss_range
    assert lo == pytest.approx(max(y_a.min(), y_b.min())) and hi == pytest.approx(min(y_a.max(), y_b.max()))
    assert len(result.levels) == 5
    for row in result.levels:
        assert abs(np.log(row["ratio"] * WORTH)) < 3 * row["ratio_sigma_ln"]
    exact = isoloss(X_A, observed(X_A), X_B, observed(WORTH * X_B), levels=[2.0, 3.0])
    for row in exact.levels:
        assert row["ratio"] == pytest.approx(1 / WORTH, rel=1e-6)
        assert row["x_a"] == pytest.approx(1e3 * ((row["loss"] - 1) / 5) ** (-1 / 0.3), rel=1e-6)


def test_isoloss_error_coverage():
    """1-sigma coverage of ln(ratio) over 200 draws; scaled covariance with 7 dof per fit gives
    t-like errors (about 0.65 expected); the window rejects errors off by 25 %."""
    hits = []
    for seed in range(200):
        y_a, y_b = _draw(100 + seed)
        row = isoloss(X_A, y_a, X_B, y_b, levels=[2.5]).levels[0]
        hits.append(abs(np.log(row["ratio"] * WORTH)) < row["ratio_sigma_ln"])
    assert 0.55 <= np.mean(hits) <= 0.76


def test_isoloss_refuses_disjoint_ranges_and_outside_levels():
    with pytest.raises(DataError, match="do not overlap"):
        isoloss(X_A, observed(X_A), X_A, observed(X_A) + 100.0)
    with pytest.raises(DataError, match="outside the common loss range"):
        isoloss(X_A, observed(X_A), X_B, observed(WORTH * X_B), levels=[0.5])
    with pytest.raises(SchemaError, match="at least 4"):
        isoloss(X_A[:3], observed(X_A[:3]), X_B, observed(X_B))


def _inference_table(noise, seed=0):
    rng = np.random.default_rng(seed)
    x = np.geomspace(1e9, 1e12, 8)
    specs = {"S": (1.0, 1.0, 1.0), "M": (0.8, 2.0, 3.0), "L": (0.6, 4.0, 10.0)}
    models, xs, ys = [], [], []
    for name, (floor, amp, cost) in specs.items():
        y = floor + amp * (cost * x / 1e9) ** -0.5
        models += [name] * 8
        xs.append(cost * x)
        ys.append(y + noise * rng.standard_normal(8))
    return np.array(models), np.concatenate(xs), np.concatenate(ys), specs


def _true_crossing(spec_a, spec_b):
    from scipy.optimize import brentq

    def diff(ln_x):
        x = np.exp(ln_x)
        return (spec_a[0] + spec_a[1] * (x / 1e9) ** -0.5) - (spec_b[0] + spec_b[1] * (x / 1e9) ** -0.5)

    return np.exp(brentq(diff, np.log(1e9), np.log(1e14)))


def test_crossovers_found_where_the_curves_cross():
    models, x, y, specs = _inference_table(noise=0.0)
    result = crossovers(models, x, y, metric="min_ade")
    found = {tuple(c["models"]): c for c in result.crossovers}
    assert set(found) == {("S", "M"), ("S", "L"), ("M", "L")}
    for (a, b), cross in found.items():
        assert cross["x"] == pytest.approx(_true_crossing(specs[a], specs[b]), rel=1e-5)
        assert cross["better_after"] == b  # the larger model wins at high inference compute
    noisy = crossovers(*_inference_table(noise=0.003)[:3], metric="min_ade")
    for cross in noisy.crossovers:
        a, b = cross["models"]
        true = _true_crossing(specs[a], specs[b])
        assert abs(np.log(cross["x"] / true)) < 4 * cross["x_sigma_ln"]


def test_crossover_direction_for_higher_is_better():
    models, x, y, _ = _inference_table(noise=0.0)
    result = crossovers(models, x, -y, higher_is_better=True, metric="map")
    assert all(c["better_after"] == c["models"][1] for c in result.crossovers)
    with pytest.raises(SchemaError, match="at least two models"):
        crossovers(np.array(["S"] * 8), x[:8], y[:8])
