"""Seeds in the iso-FLOP band fits: the stated 1σ of the N_opt exponent covers the truth at the
stated rate on studies with known seed noise, and a study with one seed per size fits as before."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.scaling.isoflop import (
    RESIDUALS,
    SEEDS,
    SEEDS_LACK_OF_FIT,
    fit_band,
    fit_parabola,
    group_bands,
    isoflop_fit,
)
from motionscale.scaling.powerlaw import fit_log_power_law
from motionscale.scaling.synthetic import ChinchillaLaw, isoflop_runs

EXPONENT = 0.55
BUDGETS = np.geomspace(1e12, 10**13.5, 5)
DRAWS = 300
TOLERANCE = 3 * np.sqrt(0.68 * 0.32 / DRAWS)
"""Three standard errors of a proportion 0.68 measured on DRAWS draws."""


def seeded_study(rng, *, seeds=3, sizes=7, noise=0.01, size_noise=0.0) -> dict[str, np.ndarray]:
    """Columns of an iso-FLOP study whose loss is a parabola in ln N about N_opt = 3 C^EXPONENT:
    ``sizes`` models per budget over N_opt e^±1.5 (the grid off-centre by up to ±0.3 in ln N), each
    trained with ``seeds`` seeds; a run's loss has Gaussian seed noise ``noise``, and each size a
    deviation of its own (shared by its seeds) of sd ``size_noise``."""
    cols = {k: [] for k in ("compute", "params", "examples", "loss", "band", "seed")}
    for i, c in enumerate(BUDGETS):
        ln_opt = np.log(3.0) + EXPONENT * np.log(c)
        ln_n = ln_opt + np.linspace(-1.5, 1.5, sizes) + rng.uniform(-0.3, 0.3)
        offset = size_noise * rng.standard_normal(sizes)
        for seed in range(seeds):
            loss = 2.0 + 5.0 * c**-0.1 + 0.15 * (ln_n - ln_opt) ** 2 + offset + noise * rng.standard_normal(sizes)
            cols["compute"] += [c] * sizes
            cols["params"] += list(np.exp(ln_n))
            cols["examples"] += list(c / (6 * np.exp(ln_n)))
            cols["loss"] += list(loss)
            cols["band"] += [f"C{i}"] * sizes
            cols["seed"] += [seed] * sizes
    return {k: np.array(v) for k, v in cols.items()}


def independent(cols):
    """The same runs with every run its own size (x apart by 1e-7 relative): the seeds not seen."""
    out = dict(cols)
    out["params"] = cols["params"] * np.exp(1e-7 * cols["seed"])
    return out


def size_means(cols):
    """One run per size: the mean loss of its seeds."""
    keys = list(zip(cols["band"], cols["params"]))
    first = {key: i for i, key in reversed(list(enumerate(keys)))}
    rows = np.array(sorted(first.values()))
    loss = np.array([np.mean(cols["loss"][[k == keys[i] for k in keys]]) for i in rows])
    return {**{k: v[rows] for k, v in cols.items()}, "loss": loss}


def n_opt_fit(cols):
    """``(exponent, sigma, bands)`` of N_opt(C) from the unflagged bands' vertices, as
    :func:`isoflop_fit` weights them, without its loss-vs-compute fits (most of its time)."""
    bands = [fit_band(label, cols["compute"][rows][0], rows, cols["params"][rows], cols["loss"][rows])
             for label, rows in group_bands(cols["compute"], cols["band"])]
    used = [b for b in bands if b.usable and not b.flags]
    fit = fit_log_power_law(np.array([b.compute for b in used]), np.array([b.x_opt for b in used]),
                            np.array([b.x_opt_sigma_ln for b in used]), covariance="absolute")
    return fit.exponent, fit.exponent_sigma, bands


def coverage(z) -> float:
    return float(np.mean(np.abs(z) < 1))


def test_helper_is_the_isoflop_power_law():
    cols = seeded_study(np.random.default_rng(5))
    result = isoflop_fit(cols["compute"], cols["params"], cols["loss"], labels=cols["band"])
    exponent, sigma, bands = n_opt_fit(cols)
    assert (exponent, sigma) == pytest.approx((result.power_law.exponent, result.power_law.exponent_sigma), rel=1e-12)
    assert [b.x_opt_sigma_ln for b in bands] == [b.x_opt_sigma_ln for b in result.bands]


def test_seed_noise_coverage_and_tightness():
    """Pure seed noise, 3 seeds x 7 sizes x 5 budgets: the stated 1σ of the N_opt exponent covers
    the true exponent 68 % of the time (± 3 binomial standard errors), its scatter is within 10 %
    of treating every run as its own size (the coefficients are the same; the weights of bands
    that fail the lack-of-fit test rest on fewer dof), and its stated σ is smaller than fitting the
    size means alone (the seeds' spread carries information the means do not)."""
    z, err, sig, err_runs, sig_means, models = [], [], [], [], [], set()
    for draw in range(DRAWS):
        cols = seeded_study(np.random.default_rng(2700 + draw))
        exponent, sigma, bands = n_opt_fit(cols)
        models |= {b.parabola.error_model for b in bands}
        z.append((exponent - EXPONENT) / sigma)
        err.append(exponent - EXPONENT)
        sig.append(sigma)
        err_runs.append(n_opt_fit(independent(cols))[0] - EXPONENT)
        sig_means.append(n_opt_fit(size_means(cols))[1])
    rate, rms, rms_runs = coverage(z), np.sqrt(np.mean(np.square(err))), np.sqrt(np.mean(np.square(err_runs)))
    message = (f"1σ coverage {rate:.3f} (2σ {np.mean(np.abs(z) < 2):.3f}) over {DRAWS} draws; rms error "
               f"{rms:.5f} (runs as independent points {rms_runs:.5f}); median σ {np.median(sig):.5f} "
               f"(size means alone {np.median(sig_means):.5f})")
    assert abs(rate - 0.68) <= TOLERANCE, message
    assert rms <= 1.1 * rms_runs, message
    assert np.median(sig) < np.median(sig_means), message
    assert models == {SEEDS, SEEDS_LACK_OF_FIT}, message


def test_size_deviations_coverage():
    """Each size deviating from the parabola by as much as the seed noise (shared by its seeds):
    the seeds' fit still covers at the stated rate; treating the runs as independent points
    (what the fit does without seeds) under-covers."""
    z, z_runs = [], []
    for draw in range(DRAWS):
        cols = seeded_study(np.random.default_rng(5400 + draw), size_noise=0.01)
        for out, table in ((z, cols), (z_runs, independent(cols))):
            exponent, sigma, _ = n_opt_fit(table)
            out.append((exponent - EXPONENT) / sigma)
    rate, rate_runs = coverage(z), coverage(z_runs)
    message = f"1σ coverage {rate:.3f}; runs as independent points {rate_runs:.3f} over {DRAWS} draws"
    assert abs(rate - 0.68) <= TOLERANCE, message
    assert rate_runs < 0.68 - TOLERANCE, message


def test_one_seed_fits_as_before():
    """Golden values of the fit before it knew seeds (commit 75ca262), on a table without repeats."""
    cols = isoflop_runs(ChinchillaLaw(), np.geomspace(1e15, 1e18, 5), runs_per_band=7, rng=np.random.default_rng(27))
    golden = {("params", "student"): (0.43935738568867594, 0.00787515923536239, 0.027312791685818266),
              ("params", "gaussian"): (0.43935738568867594, 0.005568578498248613, 0.01931306021417765),
              ("examples", "student"): (0.5606426143113209, 0.007875159235362401, 0.02731279168581825),
              ("examples", "gaussian"): (0.5606426143113212, 0.00556857849824862, 0.019313060214177637)}
    for (x, errors), (exponent, sigma, band0) in golden.items():
        r = isoflop_fit(cols["compute"], cols[x], cols["loss"], labels=cols["band"], band_errors=errors)
        assert (r.power_law.exponent, r.power_law.exponent_sigma, r.bands[0].x_opt_sigma_ln) == (exponent, sigma, band0)
        assert {b.parabola.error_model for b in r.bands} == {RESIDUALS}
        assert all(b.seeds.seeds == 1 and b.seeds.sd is None for b in r.bands)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(4, 12), seed=st.integers(0, 2**31 - 1), errors=st.sampled_from(["student", "gaussian"]))
def test_without_repeats_the_covariance_is_the_residuals_one(n, seed, errors):
    rng = np.random.default_rng(seed)
    ln_x = np.sort(rng.uniform(10, 14, n))
    y = 0.5 * (ln_x - 12) ** 2 + 0.05 * rng.standard_normal(n)
    p = fit_parabola(ln_x, y, errors=errors)
    design = np.stack([(ln_x - ln_x.mean()) ** 2, ln_x - ln_x.mean(), np.ones(n)], axis=1)
    dof = n - 3
    if errors == "student" and dof < 3:
        assert np.isnan(p.cov).all()
    else:
        factor = dof / (dof - 2) if errors == "student" else 1.0
        s2 = np.sum((y - design @ p.coef) ** 2) / dof * factor
        np.testing.assert_allclose(p.cov, np.linalg.inv(design.T @ design) * s2, rtol=1e-10)
    assert (p.error_model, p.dof, p.lack_of_fit_p) == (RESIDUALS, dof, None)


def test_error_models_of_a_seeded_band():
    """The lack-of-fit test: means that scatter as the seeds do pool both (n - 3 dof); means
    that scatter more are the seed errors inflated by the Birge ratio (sizes - 3 dof); seeds that
    agree exactly leave only the means' scatter."""
    ln_x = np.repeat(np.linspace(-1.5, 1.5, 7), 3)
    rng = np.random.default_rng(0)
    curve = 0.2 * ln_x**2 + 2.0
    consistent = fit_parabola(ln_x, curve + np.tile([-0.01, 0.0, 0.01], 7))  # means on the curve
    assert consistent.error_model == SEEDS and consistent.dof == 18 and consistent.lack_of_fit_p > 0.99
    seeds_noise = 0.01 * rng.standard_normal(21)
    lumpy = curve + np.repeat(0.05 * rng.standard_normal(7), 3) + seeds_noise
    p = fit_parabola(ln_x, lumpy)
    assert p.error_model == SEEDS_LACK_OF_FIT and p.dof == 4 and p.lack_of_fit_p < 0.2
    band = fit_band("b", 1.0, np.arange(21), np.exp(ln_x), lumpy)
    x, means, sigmas = band.size_means()
    np.testing.assert_allclose(means, lumpy.reshape(7, 3).mean(axis=1))
    np.testing.assert_allclose(sigmas, band.seeds.sd / np.sqrt(3))
    assert (band.seeds.sizes, band.seeds.seeds, band.seeds.dof) == (7, 3, 14)
    assert band.seeds.sd == pytest.approx(np.sqrt(np.sum((lumpy - np.repeat(means, 3)) ** 2) / 14))
    # The covariance is the seed errors' times the reduced chi-square of the means against them.
    t = np.unique(ln_x) - ln_x.mean()
    design = np.stack([t**2, t, np.ones(7)], axis=1)
    resid = means - design @ p.coef
    birge = np.sum(3 * resid**2 / band.seeds.sd**2) / 4
    expected = np.linalg.inv(design.T @ (3 * design)) * band.seeds.sd**2 * birge * 4 / 2
    np.testing.assert_allclose(p.cov, expected, rtol=1e-8)
    exact = fit_parabola(ln_x, np.repeat(means, 3))
    assert exact.error_model == SEEDS_LACK_OF_FIT and exact.lack_of_fit_p == 0.0
    two_sizes = fit_band("two", 1.0, np.arange(6), np.exp(np.repeat([1.0, 2.0], 3)), np.arange(6.0))
    assert two_sizes.parabola is None and two_sizes.flags == ("too_few_points",)
