"""The report's scaling figures, drawn with matplotlib's Agg backend and written atomically as PNG.

Every band is ±3 sigma from first-order propagation of the fit covariance (Appendix B).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from motionscale.scaling.isoflop import IsoflopResult
from motionscale.scaling.isoloss import CrossoverResult, IsolossResult
from motionscale.viz.figures import colors, pyplot, save_plot

AXIS_LABELS = {
    "params": "non-embedding parameters N",
    "examples": "training examples D",
    "compute": "training compute C [FLOPs]",
    "inference_flops": "inference compute [FLOPs]",
}


def _label(name: str) -> str:
    return AXIS_LABELS.get(name, name)


def plot_bands(result: IsoflopResult, path: str | os.PathLike) -> Path:
    """Loss against x per iso-FLOP band: runs, parabolas with ±3 sigma bands, vertices; where a
    size was trained with several seeds, the runs faint and each size's mean with ±3 sigma from
    the seeds."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 5))
    for band, color in zip(result.bands, colors(len(result.bands))):
        x = np.exp(band.ln_x)
        flagged = " [" + ", ".join(band.flags) + "]" if band.flags else ""
        label = f"C = {band.compute:.2e}{flagged}"
        size_x, means, sigmas = band.size_means()
        if sigmas is None:
            ax.scatter(x, band.y, color=color, s=18, zorder=3, label=label)
        else:
            ax.scatter(x, band.y, color=color, s=8, alpha=0.35, zorder=3)
            ax.errorbar(size_x, means, yerr=3 * sigmas, fmt="o", ms=4, color=color, capsize=2, zorder=4,
                        label=f"{label}, {band.seeds.seeds} seeds")
        if band.parabola is None:
            continue
        grid = np.linspace(band.ln_x.min(), band.ln_x.max(), 200)
        mean, sigma = band.parabola.predict(grid)
        style = "--" if band.flags else "-"
        ax.plot(np.exp(grid), mean, style, color=color, lw=1.2)
        if np.all(np.isfinite(sigma)):
            ax.fill_between(np.exp(grid), mean - 3 * sigma, mean + 3 * sigma, color=color, alpha=0.2)
        ax.plot(band.x_opt, band.loss_opt, marker="*", color=color, ms=10, mec="k", mew=0.5)
    ax.set_xscale("log")
    ax.set_xlabel(_label(result.x_name))
    ax.set_ylabel(result.y_name)
    ax.set_title(f"Iso-FLOP bands: {result.y_name} vs {result.x_name} (±3σ)")
    ax.legend(fontsize=7, title="band (compute, FLOPs)", title_fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    return save_plot(fig, Path(path))


def _compute_grid(c: np.ndarray) -> np.ndarray:
    return np.geomspace(c.min() / 2, c.max() * 2, 200)


def plot_optimal_x(result: IsoflopResult, path: str | os.PathLike) -> Path:
    """Optimal x against compute: band vertices (±3 sigma bars), power law with ±3 sigma band."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    used = [b for b in result.bands if b.label in result.included]
    left = [b for b in result.bands if b.x_opt is not None and b.label not in result.included]
    for group, style, name in ((used, "o", "band optimum (±3σ)"), (left, "x", "flagged, not fitted")):
        if not group:
            continue
        c = np.array([b.compute for b in group])
        x = np.array([b.x_opt for b in group])
        s = np.nan_to_num(np.array([b.x_opt_sigma_ln for b in group], dtype=float))
        ax.errorbar(c, x, yerr=[x - x * np.exp(-3 * s), x * np.exp(3 * s) - x], fmt=style,
                    color="k" if group is used else "tab:red", capsize=3, label=name)
    fit = result.power_law
    if fit is not None:
        grid = _compute_grid(np.array([b.compute for b in used]))
        mean, sigma = fit.predict_ln(grid)
        ax.plot(grid, np.exp(mean), color="tab:blue",
                label=f"{fit.prefactor:.3g} · C^({fit.exponent:.3f} ± {fit.exponent_sigma:.3f})")
        ax.fill_between(grid, np.exp(mean - 3 * sigma), np.exp(mean + 3 * sigma), color="tab:blue",
                        alpha=0.2, label="±3σ")
        name = "N" if result.x_name == "params" else "D" if result.x_name == "examples" else "x"
        ax.text(0.04, 0.93, f"{name}_opt ∝ C^{fit.exponent:.3f} ± {fit.exponent_sigma:.3f}",
                transform=ax.transAxes, fontsize=10, va="top")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(_label("compute"))
    ax.set_ylabel(f"optimal {_label(result.x_name)}")
    ax.set_title(f"Compute-optimal {result.x_name}")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(True, which="both", alpha=0.3)
    return save_plot(fig, Path(path))


def plot_optimal_loss(result: IsoflopResult, path: str | os.PathLike) -> Path:
    """Optimal loss against compute: power law (left) and power law plus constant (right)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    used = [b for b in result.bands if b.label in result.included]
    c = np.array([b.compute for b in used])
    y = np.array([b.loss_opt for b in used])
    s = np.array([b.loss_opt_sigma for b in used])
    fits = (result.loss_without_constant, result.loss_with_constant)
    for ax, fit, title in zip(axes, fits, ("a·C^b", "a·C^b + L∞")):
        if len(used):
            ax.errorbar(c, y, yerr=3 * s, fmt="o", color="k", capsize=3, label="band optimum (±3σ)")
        if fit is not None:
            grid = _compute_grid(c)
            mean, sigma = fit.predict(grid)
            text = f"b = {fit.exponent:.4f} ± {fit.exponent_sigma:.4f}"
            if fit.with_constant:
                text += f"\nL∞ = {fit.constant:.4g} ± {fit.constant_sigma:.2g}"
            text += f"\nχ²/dof = {fit.chi2:.3g}/{fit.dof}"
            ax.plot(grid, mean, color="tab:blue", label=f"fit {title}")
            ax.fill_between(grid, mean - 3 * sigma, mean + 3 * sigma, color="tab:blue", alpha=0.2,
                            label="±3σ")
            ax.text(0.96, 0.95, text, transform=ax.transAxes, ha="right", va="top", fontsize=9)
        ax.set_xscale("log")
        ax.set_xlabel(_label("compute"))
        ax.set_title(f"optimal {result.y_name}: {title}")
        ax.legend(fontsize=8, loc="lower left")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel(f"optimal {result.y_name}")
    if result.comparison is not None:
        fig.suptitle(f"preferred by AIC: {result.comparison['preferred']}", fontsize=9)
    return save_plot(fig, Path(path))


def plot_loss_curves(
    compute: np.ndarray, loss: np.ndarray, runs: np.ndarray, path: str | os.PathLike,
    *, y_name: str = "loss",
) -> Path:
    """Loss against compute for every run: one line per run id (a single point per run for a
    table of final losses)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    names = list(dict.fromkeys(np.asarray(runs).tolist()))
    for name, color in zip(names, colors(len(names))):
        rows = np.asarray(runs) == name
        order = np.argsort(compute[rows])
        ax.plot(compute[rows][order], loss[rows][order], "-o" if rows.sum() == 1 else "-",
                color=color, lw=0.8, ms=3)
    ax.set_xscale("log")
    ax.set_xlabel(_label("compute"))
    ax.set_ylabel(y_name)
    ax.set_title(f"{y_name} vs training compute, {len(names)} runs")
    ax.grid(True, which="both", alpha=0.3)
    return save_plot(fig, Path(path))


def plot_isoflop(result: IsoflopResult, directory: str | os.PathLike, *, compute=None, loss=None,
                 runs=None) -> list[Path]:
    """Every iso-FLOP figure into ``directory``; the loss-curve figure when curves are given."""
    out = Path(directory)
    x = result.x_name
    paths = [
        plot_bands(result, out / f"bands_{x}.png"),
        plot_optimal_x(result, out / f"optimal_{x}.png"),
        plot_optimal_loss(result, out / "optimal_loss.png"),
    ]
    if compute is not None:
        paths.append(plot_loss_curves(compute, loss, runs, out / "loss_curves.png",
                                      y_name=result.y_name))
    return paths


def plot_isoloss(result: IsolossResult, directory: str | os.PathLike, *, a_xy, b_xy) -> list[Path]:
    """Loss against x for both sources with fits (left) and x_B against x_A at equal loss (right)."""
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    for (x, y), fit, name, color in ((a_xy, result.fit_a, "A", "tab:blue"),
                                     (b_xy, result.fit_b, "B", "tab:orange")):
        grid = np.geomspace(np.min(x), np.max(x), 200)
        mean, sigma = fit.predict(grid)
        left.scatter(x, y, color=color, s=15, label=f"{name}: {Path(result.paths[0 if name == 'A' else 1]).stem}")
        left.plot(grid, mean, color=color,
                  label=f"{name} fit: b = {fit.exponent:.3f} ± {fit.exponent_sigma:.3f}")
        left.fill_between(grid, mean - 3 * sigma, mean + 3 * sigma, color=color, alpha=0.2)
    left.axhspan(*result.loss_range, color="grey", alpha=0.1, label="common loss range")
    left.set_xscale("log")
    left.set_xlabel(_label(result.x_name))
    left.set_ylabel(result.y_name)
    left.legend(fontsize=8)
    left.grid(True, which="both", alpha=0.3)
    rows = [r for r in result.levels if r["x_a"] is not None and r["x_b"] is not None]
    xa = np.array([r["x_a"] for r in rows])
    xb = np.array([r["x_b"] for r in rows])
    sb = np.array([r["ratio_sigma_ln"] for r in rows])
    right.errorbar(xa, xb, yerr=[xb - xb * np.exp(-3 * sb), xb * np.exp(3 * sb) - xb], fmt="o",
                   capsize=3, label="equal loss (±3σ on the ratio)")
    lim = np.array([min(xa.min(), xb.min()), max(xa.max(), xb.max())]) if len(rows) else np.ones(2)
    right.plot(lim, lim, "k:", lw=0.8, label="x_B = x_A")
    if len(rows):
        ratio = np.exp(np.mean(np.log(xb / xa)))
        right.text(0.04, 0.93, f"x_B / x_A ≈ {ratio:.3g} (geometric mean over levels)",
                   transform=right.transAxes, va="top", fontsize=9)
    right.set_xscale("log")
    right.set_yscale("log")
    right.set_xlabel(f"A: {_label(result.x_name)}")
    right.set_ylabel(f"B: {_label(result.x_name)}")
    right.set_title("iso-loss")
    right.legend(fontsize=8, loc="lower right")
    right.grid(True, which="both", alpha=0.3)
    return [save_plot(fig, Path(directory) / "isoloss.png")]


def plot_crossovers(result: CrossoverResult, directory: str | os.PathLike, *, models, x, y) -> list[Path]:
    """The metric against inference compute per model with fits, and the crossings."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (name, fit), color in zip(result.fits.items(), colors(len(result.fits))):
        rows = np.asarray(models) == name
        grid = np.geomspace(*result.ranges[name], 200)
        mean, sigma = fit.predict(grid)
        ax.scatter(np.asarray(x)[rows], np.asarray(y)[rows], color=color, s=15)
        ax.plot(grid, mean, color=color, label=f"{name}: b = {fit.exponent:.3f} ± {fit.exponent_sigma:.3f}")
        ax.fill_between(grid, mean - 3 * sigma, mean + 3 * sigma, color=color, alpha=0.2)
    for cross in result.crossovers:
        ax.axvline(cross["x"], color="grey", ls=":", lw=0.8)
        ax.annotate(f"{cross['better_after']} better →", (cross["x"], cross["value"]), fontsize=7,
                    xytext=(3, 6), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_xlabel(_label(result.x_name))
    ax.set_ylabel(result.metric)
    ax.set_title(f"{result.metric} vs {result.x_name}: crossovers")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    return [save_plot(fig, Path(directory) / f"crossovers_{result.metric}.png")]


def plot_optimal_x_by_metric(results: dict[str, IsoflopResult], path: str | os.PathLike) -> Path:
    """The optimal x per band of several iso-FLOP analyses of the same runs (say loss-, minADE-
    and wADE-optimal sizes) against compute, ±3 sigma bars, with each one's power law when fitted;
    flagged bands drawn hollow."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    names = list(results)
    spread = np.linspace(-0.04, 0.04, len(names)) if len(names) > 1 else np.zeros(1)
    for (name, result), color, shift in zip(results.items(), colors(len(names)), spread):
        bands = [b for b in result.bands if b.x_opt is not None]
        for included in (True, False):
            group = [b for b in bands if (b.label in result.included) == included]
            if not group:
                continue
            c = np.array([b.compute for b in group]) * np.exp(shift)  # side by side, not on top
            x = np.array([b.x_opt for b in group])
            s = np.nan_to_num(np.array([b.x_opt_sigma_ln for b in group], dtype=float))  # no estimate: no bar
            ax.errorbar(c, x, yerr=[x - x * np.exp(-3 * s), x * np.exp(3 * s) - x], fmt="o", color=color,
                        mfc=color if included else "none", capsize=3,
                        label=f"{result.y_name}-optimal" + ("" if included else " (flagged)"))
        if result.power_law is not None:
            grid = _compute_grid(np.array([b.compute for b in bands]))
            mean, _ = result.power_law.predict_ln(grid)
            ax.plot(grid, np.exp(mean), color=color, lw=1,
                    label=f"{result.y_name}: C^({result.power_law.exponent:.2f} ± {result.power_law.exponent_sigma:.2f})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(_label("compute"))
    first = next(iter(results.values()))
    ax.set_ylabel(f"optimal {_label(first.x_name)}")
    ax.set_title(f"Optimal {first.x_name} by metric (±3σ)")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    return save_plot(fig, Path(path))
