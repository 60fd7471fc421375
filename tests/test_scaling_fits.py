"""Iso-FLOP bands, power laws and the parametric fit: Jacobians, flags, recovery and coverage."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.scaling.isoflop import (
    INSIGNIFICANT_CURVATURE,
    NO_ERROR_ESTIMATE,
    NON_POSITIVE_CURVATURE,
    TOO_FEW_POINTS,
    VERTEX_OUTSIDE_RANGE,
    Parabola,
    fit_band,
    fit_parabola,
    group_bands,
    isoflop_fit,
)
from motionscale.scaling.parametric import fit_parametric, objective
from motionscale.scaling.powerlaw import PowerLawFit, fit_log_power_law, fit_power_law
from motionscale.scaling.synthetic import ChinchillaLaw, isoflop_runs, random_runs

LAW = ChinchillaLaw(E=1.7, A=400.0, B=410.0, alpha=0.34, beta=0.28)
BUDGETS = np.geomspace(1e14, 1e18, 7)


def _fd(f, theta, eps=1e-6):
    """Central finite differences of a scalar function."""
    out = np.empty(len(theta))
    for i in range(len(theta)):
        step = np.zeros(len(theta))
        step[i] = eps * max(1.0, abs(theta[i]))
        out[i] = (f(theta + step) - f(theta - step)) / (2 * step[i])
    return out


def test_vertex_jacobians_match_finite_differences():
    coef = np.array([0.7, -0.4, 3.1])
    p = Parabola(coef, np.eye(3), shift=0.0, dof=5)
    j_x, j_l = p.vertex_jacobians()
    vx = lambda c: Parabola(c, np.eye(3), 0.0, 5).vertex()[0]  # noqa: E731
    vl = lambda c: Parabola(c, np.eye(3), 0.0, 5).vertex()[1]  # noqa: E731
    np.testing.assert_allclose(j_x, _fd(vx, coef), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(j_l, _fd(vl, coef), rtol=1e-7, atol=1e-9)


def test_power_law_jacobian_and_inverse_match_finite_differences():
    fit = PowerLawFit(np.array([2.0, -0.3, 1.1]), np.eye(3), pivot=1e3, with_constant=True,
                      chi2=0.0, n=5, covariance="absolute")
    x = 4.2e3

    def value(theta):
        return PowerLawFit(theta, np.eye(3), 1e3, True, 0.0, 5, "absolute").predict(x)[0]

    np.testing.assert_allclose(fit.jacobian(x), _fd(value, fit.theta), rtol=1e-7)
    level = 2.5

    def ln_x(theta):
        return np.log(PowerLawFit(theta, np.eye(3), 1e3, True, 0.0, 5, "absolute").solve(level)[0])

    jac = _fd(ln_x, fit.theta)
    assert fit.solve(level)[1] == pytest.approx(np.sqrt(jac @ jac), rel=1e-6)
    assert fit.predict(fit.solve(level)[0])[0] == pytest.approx(level, rel=1e-12)
    slope = fit.slope_ln(x)
    ln_fd = (fit.predict(x * np.exp(1e-6))[0] - fit.predict(x * np.exp(-1e-6))[0]) / 2e-6
    assert slope == pytest.approx(ln_fd, rel=1e-6)


def test_parametric_gradient_matches_finite_differences():
    cols = random_runs(LAW, 30, rng=np.random.default_rng(3), noise=0.01)
    ln = [np.log(cols[k]) for k in ("params", "examples", "loss")]
    theta = np.array([5.8, 6.1, 0.5, 0.3, 0.3])
    _, grad = objective(theta, *ln)
    np.testing.assert_allclose(grad, _fd(lambda t: objective(t, *ln)[0], theta, 1e-7), rtol=1e-5,
                               atol=1e-12)


def test_parabola_recovers_exact_vertex():
    ln_x = np.linspace(10, 14, 7)
    y = 0.5 * (ln_x - 12.3) ** 2 + 2.0
    ln_opt, l_opt = fit_parabola(ln_x, y).vertex()
    assert ln_opt == pytest.approx(12.3, abs=1e-9) and l_opt == pytest.approx(2.0, abs=1e-9)


def test_band_flags():
    rng = np.random.default_rng(0)
    x = np.exp(np.linspace(10, 14, 9))
    ln_x = np.log(x)
    rows = np.arange(9)
    good = fit_band("g", 1.0, rows, x, 0.5 * (ln_x - 12) ** 2 + 2 + 1e-3 * rng.standard_normal(9))
    assert good.flags == () and good.usable
    assert fit_band("f", 1.0, rows[:2], x[:2], np.array([1.0, 2.0])).flags == (TOO_FEW_POINTS,)
    three = fit_band("t", 1.0, rows[:3], x[:3], np.array([3.0, 2.0, 3.5]))
    assert NO_ERROR_ESTIMATE in three.flags and not three.usable
    five = fit_band("5", 1.0, rows[:5], x[:5], np.array([3.0, 2.1, 2.0, 2.2, 3.1]))
    assert NO_ERROR_ESTIMATE in five.flags
    assert fit_band("5", 1.0, rows[:5], x[:5], np.array([3.0, 2.1, 2.0, 2.2, 3.1]),
                    band_errors="gaussian").flags == ()
    concave = fit_band("c", 1.0, rows, x, -(ln_x - 12) ** 2 + 1e-3 * rng.standard_normal(9))
    assert NON_POSITIVE_CURVATURE in concave.flags
    noise = 0.05 * np.random.default_rng(1).standard_normal(9)
    flat = fit_band("n", 1.0, rows, x, 2 + 0.01 * (ln_x - 12) ** 2 + noise)
    assert flat.parabola.coef[0] > 0 and INSIGNIFICANT_CURVATURE in flat.flags
    edge = fit_band("e", 1.0, rows, x, 0.5 * (ln_x - 15) ** 2 + 1e-3 * rng.standard_normal(9))
    assert edge.flags == (VERTEX_OUTSIDE_RANGE,)


def test_flagged_bands_are_left_out_unless_asked():
    cols = isoflop_runs(LAW, BUDGETS, rng=np.random.default_rng(1))
    # Move the last band's grid far to the right: its vertex falls below the sampled range.
    last = cols["band"] == "C6"
    cols["params"][last] *= np.exp(3.0)
    cols["examples"][last] /= np.exp(3.0)
    cols["loss"][last] = LAW.loss(cols["params"][last], cols["examples"][last])
    result = isoflop_fit(cols["compute"], cols["params"], cols["loss"], labels=cols["band"])
    assert VERTEX_OUTSIDE_RANGE in result.bands[-1].flags
    assert "C6" not in result.included and len(result.included) == 6
    forced = isoflop_fit(cols["compute"], cols["params"], cols["loss"], labels=cols["band"],
                         include_flagged=True)
    assert "C6" in forced.included
    assert forced.power_law.exponent != result.power_law.exponent


def test_group_bands_by_tolerance():
    c = np.array([1.0e15, 1.04e15, 0.98e15, 1e16, 1.05e16, 1e17])
    groups = group_bands(c, rtol=0.1)
    assert [g[1].tolist() for g in groups] == [[0, 1, 2], [3, 4], [5]]


@pytest.mark.parametrize("x_name, true", [("params", LAW.n_opt_exponent),
                                          ("examples", LAW.d_opt_exponent)])
def test_isoflop_recovers_known_law(x_name, true):
    cols = isoflop_runs(LAW, BUDGETS, rng=np.random.default_rng(7))
    r = isoflop_fit(cols["compute"], cols[x_name], cols["loss"], labels=cols["band"])
    assert all(not b.flags for b in r.bands)
    assert abs(r.power_law.exponent - true) < 3 * r.power_law.exponent_sigma
    fit = r.loss_with_constant
    assert abs(fit.exponent - LAW.loss_exponent) < 3 * fit.exponent_sigma
    assert abs(fit.constant - LAW.E) < 3 * fit.constant_sigma
    assert r.comparison["preferred"] == "with_constant" and r.comparison["f_test_p"] < 0.01


def test_power_law_coverage_over_repeated_draws():
    """The stated 1-sigma error of the N_opt exponent covers the truth ~68 % of the time.

    With 200 draws the binomial sd of the coverage is 0.033; the window [0.58, 0.78] rejects
    errors off by 25 % either way (coverage 0.54 / 0.79). Plain least-squares band errors
    (band_errors="gaussian") under-cover, which is why they are not the default.
    """
    z_student, z_gauss = [], []
    for seed in range(200):
        cols = isoflop_runs(LAW, BUDGETS, rng=np.random.default_rng(1000 + seed))
        for z, errors in ((z_student, "student"), (z_gauss, "gaussian")):
            fit = isoflop_fit(cols["compute"], cols["params"], cols["loss"], labels=cols["band"],
                              band_errors=errors).power_law
            z.append((fit.exponent - LAW.n_opt_exponent) / fit.exponent_sigma)
    z_student, z_gauss = np.abs(z_student), np.abs(z_gauss)
    assert 0.58 <= np.mean(z_student < 1) <= 0.78
    assert 0.90 <= np.mean(z_student < 2) <= 0.99
    assert np.mean(z_gauss < 1) < np.mean(z_student < 1)


def test_vertex_error_coverage_on_true_parabolas():
    ln_x = np.linspace(-1.5, 1.5, 9)
    hits_x, hits_l = [], []
    for seed in range(300):
        y = 0.8 * (ln_x - 0.2) ** 2 + 3.0 + 0.02 * np.random.default_rng(seed).standard_normal(9)
        p = fit_parabola(ln_x, y)
        (vx, vl), (sx, sl) = p.vertex(), p.vertex_sigmas()
        hits_x.append(abs(vx - 0.2) < sx)
        hits_l.append(abs(vl - 3.0) < sl)
    # Student-t sigma (variance nu/(nu-2)): coverage of ±1 sd for t_6 is 0.74.
    assert 0.64 <= np.mean(hits_x) <= 0.84
    assert 0.64 <= np.mean(hits_l) <= 0.84


def test_covariance_conventions():
    c = np.geomspace(1e15, 1e18, 6)
    y = 3e-3 * c**0.5 * np.exp(np.array([0.01, -0.02, 0.015, 0.0, -0.01, 0.02]))
    sig = np.full(6, 0.01)
    absolute = fit_log_power_law(c, y, sig)
    scaled = fit_log_power_law(c, y, sig, covariance="scaled")
    ratio = scaled.exponent_sigma / absolute.exponent_sigma
    assert ratio == pytest.approx(np.sqrt(absolute.chi2 / absolute.dof))
    assert absolute.covariance == "absolute" and fit_log_power_law(c, y).covariance == "scaled"
    with pytest.raises(ValueError):
        fit_log_power_law(c, y, covariance="absolute")
    assert absolute.prefactor * 1e16**absolute.exponent == pytest.approx(
        np.exp(absolute.predict_ln(1e16)[0]))


def test_power_law_fit_noise_free_and_negative_amplitude():
    x = np.geomspace(1e8, 1e12, 8)
    fit = fit_power_law(x, 0.3 - 0.2 * (x / 1e8) ** -0.4)  # an mAP-like rising curve
    assert fit.exponent == pytest.approx(-0.4, rel=1e-8)
    assert fit.constant == pytest.approx(0.3, rel=1e-8)
    assert fit.prefactor == pytest.approx(-0.2 * 1e8**0.4, rel=1e-7)


def test_parametric_noise_free_is_exact_and_converged():
    cols = random_runs(LAW, 60, noise=0.0, rng=np.random.default_rng(5))
    fit = fit_parametric(cols["params"], cols["examples"], cols["loss"])
    assert fit.converged
    for name, true in (("E", 1.7), ("A", 400.0), ("B", 410.0), ("alpha", 0.34), ("beta", 0.28)):
        assert getattr(fit, name) == pytest.approx(true, rel=1e-6)


def test_parametric_recovers_exponents_within_bootstrap_error():
    cols = random_runs(LAW, 100, noise=0.005, rng=np.random.default_rng(11))
    fit = fit_parametric(cols["params"], cols["examples"], cols["loss"], bootstrap=12, seed=3)
    out = fit.to_dict()
    assert out["converged"] and out["errors"] == "bootstrap"
    for name, true in (("alpha", 0.34), ("beta", 0.28), ("E", 1.7),
                       ("n_opt_exponent", LAW.n_opt_exponent), ("d_opt_exponent", LAW.d_opt_exponent)):
        assert abs(out[name] - true) < 3 * out[f"{name}_sigma"], name
    again = fit_parametric(cols["params"], cols["examples"], cols["loss"], bootstrap=12, seed=3)
    assert again.to_dict()["alpha_sigma"] == out["alpha_sigma"]


@settings(max_examples=60, deadline=None)
@given(
    curvature=st.floats(0.05, 5.0),
    vertex=st.floats(-2.0, 2.0),
    floor=st.floats(0.5, 10.0),
    n=st.integers(4, 12),
)
def test_parabola_vertex_and_jacobian_property(curvature, vertex, floor, n):
    ln_x = np.linspace(-2.5, 2.5, n) + 12.0
    p = fit_parabola(ln_x, curvature * (ln_x - 12.0 - vertex) ** 2 + floor, errors="gaussian")
    ln_opt, l_opt = p.vertex()
    assert ln_opt == pytest.approx(12.0 + vertex, abs=1e-7)
    assert l_opt == pytest.approx(floor, rel=1e-9)
    j_x, _ = p.vertex_jacobians()
    fd = _fd(lambda c: Parabola(c, p.cov, p.shift, p.dof).vertex()[0], p.coef)
    np.testing.assert_allclose(j_x, fd, rtol=1e-5, atol=1e-8)
