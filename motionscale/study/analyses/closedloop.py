"""``study closedloop``: do larger pretrained models make safer, more competent planners? (the
report §5.2: eta against pretraining compute).

For chosen finished runs of a study (:mod:`~motionscale.study.analyses.selection`; by default the
compute-optimal run of each budget), every step a call of the stage that does it:

1. **planner data**, once: the study's scenarios prepared again as planner examples
   (:func:`~motionscale.shards.prepare.prepare_again`, as ``data prepare --planner``: the route
   input added, the AV the one modeled agent), ``planner_shards/``;
2. **fine-tune** each chosen run on them with the same FLOP budget for every size
   (:func:`~motionscale.train.trainer.train` from the run's weights, as ``train --init``; the
   default budget is :func:`~motionscale.train.finetune.finetune_budget`'s study rule),
   ``finetune/<run id>/``;
3. **calibrate** alpha per model on ``calibration`` closed-loop scenes mined for interest
   (:func:`scene_sets`: standing starts, junction turns and lead vehicles first;
   :func:`~motionscale.closedloop.calibration.calibrate_alpha`, as ``sim calibrate``: the alpha
   whose more/less-progress failure ratio is nearest a common target, by bisection unless
   ``alphas`` gives a grid), ``calibrate/<run id>/``;
4. **simulate** the first ``evaluation`` of the other scenes with that alpha
   (:func:`~motionscale.closedloop.evaluation.simulate`, as ``sim run``), ``eval/<run id>/``;
5. **fit** eta against pretraining compute C with a power law plus a constant, ``eta = a C^b +
   eta_inf`` (:func:`fit_eta`), each eta weighted by its Wilson interval.

The closed-loop scenes are ``--scenes`` (any source), or SUMO scenarios of the study's synth
preset made for the loop (:func:`~motionscale.synth.engine.generate_dataset`, ``scenes/``: 35 s
segments, 30 s after the history, four per shard so ``--agents sumo`` can replay them, a seed
apart from the study's training scenarios). What it writes in the folder's ``closedloop/``:
``settings.json`` (the settings and the two scene sets by scenario id, ``calibration_ids`` and
``evaluation_ids``; other settings are refused in the same folder), ``table.csv``
(one row per model: N, pretraining C, fine-tune FLOPs, alpha with the calibration's more/less
counts and ratio reached there, scenarios, failed, eta and its interval, failures per kind, mean
outcome metrics) and ``fits.json``. Every step resumes: a finished fine-tune, calibration or simulation is read, not
redone. ``study report`` reads them (:func:`report_section`).
"""

from __future__ import annotations

import dataclasses
import html
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionscale.closedloop.calibration import AlphaSearch
from motionscale.closedloop.settings import SimSettings
from motionscale.data.sources import SYNTH_MANIFEST_NAME
from motionscale.errors import ConfigError
from motionscale.io import keep_settings, read_json, write_json
from motionscale.settings import setting
from motionscale.study.analyses.rows import read_rows, write_rows
from motionscale.study.analyses.selection import ChosenRun, RunSelection, select_runs
from motionscale.study.folder import StudyFolder
from motionscale.study.page import ReportSection, cell, table_html
from motionscale.study.spec import ClosedLoopSpec
from motionscale.train.run_paths import RunPaths

TABLE_CSV = "table.csv"
FITS_JSON = "fits.json"
SETTINGS_JSON = "settings.json"
SCENES_DIR = "scenes"
PLANNER_SHARDS_DIR = "planner_shards"
FINETUNE_DIR, CALIBRATE_DIR, EVAL_DIR = "finetune", "calibrate", "eval"
"""The folders of each chosen run's fine-tune, alpha calibration and closed-loop evaluation
(``<folder>/<run id>/``)."""
SCENE_SEED_OFFSET = 7919
"""Added to the study's synth seed for the closed-loop scenes, so they are not its training scenes."""
FAILURE_COLUMNS = ("collision", "more_progress", "less_progress")
METRIC_COLUMNS = ("progress", "logged_progress", "offroad", "kinematic_infeasible_fraction", "comfortable", "seconds")
CALIBRATION_COLUMNS = ("calibration_more", "calibration_less", "calibration_ratio")
"""The more/less-progress failures on the calibration scenes at the chosen alpha, and their ratio
((more + 0.5) / (less + 0.5), the one calibrated to the target)."""
SECTIONS = {"closedloop": "which scenes calibrate and evaluate, the alpha search and the fine-tune budget"}
"""The flag group of :class:`ClosedLoopSettings` in ``--help`` (its ``sim`` field has its own)."""


def _search_setting(name: str):
    """The field ``name`` of :class:`~motionscale.closedloop.calibration.AlphaSearch` (its
    default and help: ``sim calibrate``'s flag) as a field of :class:`ClosedLoopSettings`."""
    f = AlphaSearch.__dataclass_fields__[name]
    return setting(f.default, f.metadata["help"], "closedloop")


@dataclass(frozen=True)
class ClosedLoopSettings:
    """How the chosen runs are fine-tuned, calibrated and simulated: the study's own options and,
    in ``sim``, the settings every closed-loop simulation shares (their defaults are the report's
    setting: R = 128 rollouts, a replan every 0.1 s, 30 s)."""

    finetune_flops: float = setting(ClosedLoopSpec.finetune_flops, "fine-tune budget of every model (0: a tenth "
                                                                   "of the study's smallest budget)", "closedloop")
    scenes: tuple[str, ...] = setting(ClosedLoopSpec.scenes, "closed-loop scenes, any source (default: SUMO scenes of "
                                                             "the study's preset made for the loop in "
                                                             "DIR/closedloop/scenes, 35 s each)",
                                      "closedloop", flag=False)
    synth_scenarios: int = setting(ClosedLoopSpec.synth_scenarios, "scenes to make without --scenes", "closedloop")
    calibration: int = setting(ClosedLoopSpec.calibration, "scenes for alpha, mined for interest (standing starts, "
                                                           "junction turns, lead vehicles first)", "closedloop")
    evaluation: int = setting(ClosedLoopSpec.evaluation, "scenes for eta: the first of the others, in order",
                              "closedloop")
    alphas: tuple[float, ...] = _search_setting("alphas")
    alpha_max: float = _search_setting("alpha_max")
    alpha_evaluations: int = _search_setting("alpha_evaluations")
    target: float = _search_setting("target")
    sim: SimSettings = setting(SimSettings(), "the simulation settings", flag=False)
    selection: RunSelection = setting(RunSelection(), "which finished runs", flag=False)

    def __post_init__(self) -> None:
        # The spec section's checks, by flag name: a search it cannot run is refused before any fine-tune.
        ClosedLoopSpec(**{f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                          if f.name not in ("sim", "selection")}).check(lambda name: "--" + name.replace("_", "-"))

    @classmethod
    def from_spec(cls, section: ClosedLoopSpec, **given) -> ClosedLoopSettings:
        """The settings of a study's ``[closedloop]`` section, the values in ``given`` (fields of
        this class or of :class:`~motionscale.closedloop.settings.SimSettings`, by name: the flags
        of ``study closedloop``) overriding it."""
        values = {f.name: getattr(section, f.name) for f in dataclasses.fields(section) if f.name != "enabled"}
        values.update(given)
        simulation = {f.name for f in dataclasses.fields(SimSettings)}
        return cls(sim=SimSettings(**{k: v for k, v in values.items() if k in simulation}),
                   **{k: v for k, v in values.items() if k not in simulation})

    @property
    def search(self) -> AlphaSearch:
        """How each model's alpha is calibrated (the fields it shares with ``sim calibrate``)."""
        return AlphaSearch(self.alphas, self.alpha_max, self.alpha_evaluations, self.target)

    def recorded(self, finetune_flops: float, scenes: list[str]) -> dict:
        """The settings as saved in ``settings.json``, flat (the budget and scenes resolved; the
        simulation's as :meth:`~motionscale.closedloop.settings.SimSettings.recorded`; not which
        runs: a rerun may add runs to the same folder)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("sim", "selection")}
        values.update(finetune_flops=finetune_flops, scenes=scenes, alphas=list(self.alphas))
        return {**values, **self.sim.recorded()}


def _scenes(spec, settings: ClosedLoopSettings, root: Path, quiet: bool) -> list[str]:
    """The closed-loop scenes: ``settings.scenes``, or SUMO scenes synthesised for the loop."""
    if settings.scenes:
        return list(settings.scenes)
    if spec.data.shards or spec.data.sources:
        raise ConfigError("this study's data are not synthesised: give the closed-loop scenes with --scenes "
                          "(scenario files or folders of any source)")
    scenes = root / SCENES_DIR
    if not (scenes / SYNTH_MANIFEST_NAME).exists():
        from motionscale.synth.engine import SynthConfig, generate_dataset

        # 35 s segments (30 s after the history), one run of 4 AV choices per shard: what --agents sumo replays.
        config = SynthConfig(scenarios=settings.synth_scenarios, seed=spec.data.synth_seed + SCENE_SEED_OFFSET,
                             preset=spec.data.synth_preset, segment_seconds=35.0, shard_size=4)
        generate_dataset(config, scenes, show_progress=not quiet)
    return [str(scenes)]


def scene_sets(scenes: list[str], settings: ClosedLoopSettings) -> tuple[list[str], list[str]]:
    """The scenario ids of the calibration and evaluation scenes: ``settings.calibration`` mined
    from the scenes of ``scenes`` by their kind over the simulated length
    (:func:`~motionscale.closedloop.taxonomy.mine_scenes`), then the first
    ``settings.evaluation`` of the others in order (fewer where the scenes run out) — disjoint."""
    from motionscale.closedloop.taxonomy import classify_scenes, mine_scenes
    from motionscale.data.sources import read_scenes

    labelled = classify_scenes(read_scenes(scenes), settings.sim.steps)
    mined = set(mine_scenes([kind for _, kind in labelled], settings.calibration))
    calibration = [scenario for i, (scenario, _) in enumerate(labelled) if i in mined]
    evaluation = [scenario for i, (scenario, _) in enumerate(labelled) if i not in mined][:settings.evaluation]
    return calibration, evaluation


def _finetune(chosen_run: ChosenRun, shards: Path, budget: float, planner: RunPaths, seed: int, threads: int,
              quiet: bool) -> RunPaths:
    """The run fine-tuned into a planner in the run folder ``planner`` (resumed if killed, kept if
    done)."""
    from motionscale.train.checkpoint import load_run_config
    from motionscale.train.config import from_dict
    from motionscale.train.finetune import finetune_settings
    from motionscale.train.trainer import train

    if planner.summary.exists():
        return planner
    if planner.checkpoint.exists():
        train(load_run_config(planner.root).replace(out=str(planner.root)), resume=True, progress=not quiet)
    else:
        values = finetune_settings(chosen_run.run_dir, {"data": str(shards), "budget_flops": budget, "seed": seed,
                                                       "threads": threads, "out": str(planner.root)})
        train(from_dict(values, source=f"the fine-tune of {chosen_run.id}"), progress=not quiet)
    return planner


def _calibrate(planner: Path, settings: ClosedLoopSettings, scenes: list[str], scenario_ids: list[str],
               directory: Path, quiet: bool) -> dict:
    """The alpha calibration of one planner on the calibration scenes (``scenario_ids`` of
    ``scenes``): its calibration.json entry."""
    from motionscale.closedloop.calibration import CALIBRATION_NAME, calibrate_alpha
    from motionscale.train.checkpoint import load_trained_model

    path = directory / CALIBRATION_NAME
    if not path.exists():
        calibrate_alpha([str(planner)], scenes, directory, settings.sim, load_model=load_trained_model,
                        search=settings.search, scenario_ids=scenario_ids, progress=not quiet)
    return read_json(path, "the alpha calibration")["planners"][str(planner)]


def _simulate(planner: Path, alpha: float, settings: ClosedLoopSettings, scenes: list[str], scenario_ids: list[str],
              directory: Path, quiet: bool) -> dict:
    """The closed loop of one planner on the evaluation scenes (``scenario_ids`` of ``scenes``) at
    ``alpha``: its summary.json."""
    from motionscale.closedloop.evaluation import SUMMARY_NAME, simulate
    from motionscale.train.checkpoint import load_trained_model

    path = directory / SUMMARY_NAME
    if not path.exists():
        simulate(str(planner), scenes, directory, settings.sim, load_model=load_trained_model, alpha=alpha,
                 scenario_ids=scenario_ids, progress=not quiet)
    return read_json(path, "the closed-loop summary")


def table_row(chosen_run: ChosenRun, planner: RunPaths, calibration: dict, summary: dict) -> dict:
    """One model's row of ``table.csv``: the chosen run, its fine-tune's run folder, its
    calibration entry and its evaluation summary."""
    trained = read_json(planner.summary, "the fine-tune's summary")
    low, high = summary["eta_ci"]
    return {"run": chosen_run.id, "label": chosen_run.label, "layers": chosen_run.layers, "width": chosen_run.width,
            "params": chosen_run.params, "compute": chosen_run.compute, "budget": chosen_run.budget,
            "finetune_flops": trained.get("finetune_flops"),
            "finetune_loss_av": trained.get("val_loss_av"), "alpha": calibration["alpha"],
            **{k: calibration[k.removeprefix("calibration_")] for k in CALIBRATION_COLUMNS},
            "scenarios": summary["scenarios"], "failed": summary["failed"], "eta": summary["eta"],
            "eta_low": low, "eta_high": high, **{k: summary["failures"][k] for k in FAILURE_COLUMNS},
            **{k: summary["metrics"].get(k) for k in METRIC_COLUMNS}, "finetune": str(planner.root)}


def wilson_sigma(low: float, high: float, z: float = 1.959964) -> float:
    """A 1-sigma error for a rate from its 95% Wilson interval: half its width over z. Unlike the
    binomial sqrt(eta (1 - eta) / n) it is not zero at eta = 0 or 1."""
    return (high - low) / (2.0 * z)


def fit_eta(compute, eta, sigma) -> dict:
    """``eta = a C^b + eta_inf`` fitted to the models' eta against pretraining compute ``C``,
    weighted by ``sigma`` (absolute 1-sigma errors): ``{"fit": PowerLawFit.to_dict()}``, or
    ``{"error": why}`` when there is nothing to fit (fewer than 3 compute values, one eta for
    all, a degenerate fit). With exactly 3 models the curve passes through them (0 dof)."""
    from motionscale.scaling.powerlaw import fit_power_law

    c, y, s = (np.asarray(v, np.float64) for v in (compute, eta, sigma))
    if np.unique(c).size < 3:
        return {"error": f"{np.unique(c).size} distinct pretraining compute value(s); a power law plus a constant "
                         "needs 3 or more"}
    if np.ptp(y) == 0:
        return {"error": f"eta is {y[0]:g} for every model: no trend to fit"}
    try:
        fit = fit_power_law(c, y, s, with_constant=True, covariance="absolute")
    except (ValueError, np.linalg.LinAlgError) as exc:
        return {"error": f"the fit failed: {exc}"}
    with np.errstate(all="ignore"):
        values = fit.to_dict()
    if not all(math.isfinite(values[k]) for k in ("prefactor", "prefactor_sigma", "exponent", "exponent_sigma",
                                                   "constant", "constant_sigma")):
        return {"error": "the fit is degenerate (non-finite parameters or errors)"}
    return {"fit": values}


def _fit_from_rows(rows: list[dict]) -> dict:
    usable = [r for r in rows if r["eta"] is not None and r["scenarios"]]
    budgets = {float(r["budget"]) for r in usable}
    if len(budgets) < 3:
        # Runs of one band differ in compute only by rounding to whole steps: not a compute trend.
        return {"error": f"the models come from {len(budgets)} pretraining budget(s); a power law plus a constant "
                         "needs 3 or more", "models": len(usable)}
    result = fit_eta([float(r["compute"]) for r in usable], [float(r["eta"]) for r in usable],
                     [wilson_sigma(float(r["eta_low"]), float(r["eta_high"])) for r in usable])
    return {**result, "models": len(usable), "x": "pretraining compute C [FLOPs]", "y": "eta (failed share)"}


@dataclass(frozen=True)
class ClosedLoopResult:
    """What :func:`run` wrote and found."""

    table: Path
    fits_json: Path
    rows: list[dict]
    """The rows of ``table.csv``, one per model."""
    fits: dict
    finetune_flops: float


def run(folder: StudyFolder, settings: ClosedLoopSettings = ClosedLoopSettings(), *,
        progress: bool = True) -> ClosedLoopResult:
    """Fine-tune, calibrate and simulate the chosen runs (module docstring) and write
    ``table.csv`` and ``fits.json``."""
    from motionscale.shards.prepare import prepare_again
    from motionscale.train.finetune import finetune_budget

    quiet = not progress
    spec = folder.spec()
    chosen = select_runs(folder, settings.selection)
    root = folder.closedloop
    budget = settings.finetune_flops or finetune_budget(
        float(r.budget) for r in select_runs(folder, RunSelection(runs=("all",))))
    scenes = _scenes(spec, settings, root, quiet)
    calibration_ids, evaluation_ids = scene_sets(scenes, settings)
    keep_settings(root / SETTINGS_JSON, {**settings.recorded(budget, scenes), "calibration_ids": calibration_ids,
                                         "evaluation_ids": evaluation_ids}, "a closed-loop study",
                  f"give the same ones to resume, or remove {root} to start over")
    data = {r.data for r in chosen}
    if len(data) != 1:
        raise ConfigError(f"the chosen runs were trained on {len(data)} different data folders; choose runs of one")
    shards = root / PLANNER_SHARDS_DIR
    workers = spec.data.workers or os.cpu_count() or 1
    prepare_again(next(iter(data)), shards, lambda config: config.planner(), workers=workers, progress=progress)
    rows = []
    for index, chosen_run in enumerate(chosen):
        if progress:
            print(f"closed loop {index + 1}/{len(chosen)}: {chosen_run.label} ({chosen_run.id}; {chosen_run.reason})",
                  file=sys.stderr)
        planner = _finetune(chosen_run, shards, budget, RunPaths(root / FINETUNE_DIR / chosen_run.id),
                            settings.sim.seed, settings.sim.threads, quiet)
        calibration = _calibrate(planner.root, settings, scenes, calibration_ids, root / CALIBRATE_DIR / chosen_run.id,
                                 quiet)
        summary = _simulate(planner.root, calibration["alpha"], settings, scenes, evaluation_ids,
                            root / EVAL_DIR / chosen_run.id, quiet)
        rows.append(table_row(chosen_run, planner, calibration, summary))
    write_rows(root / TABLE_CSV, rows)
    fits = _fit_from_rows(rows)
    write_json(root / FITS_JSON, fits)
    return ClosedLoopResult(table=root / TABLE_CSV, fits_json=root / FITS_JSON, rows=rows, fits=fits,
                            finetune_flops=budget)


def headline(fits: dict) -> str:
    """One line: the fitted law with its errors, or why there is none."""
    if "error" in fits:
        return f"eta(C) not fitted: {fits['error']}"
    f = fits["fit"]
    return (f"eta = {f['prefactor']:.3g} C^({f['exponent']:.3f} ± {f['exponent_sigma']:.3f}) + "
            f"{f['constant']:.3f} ± {f['constant_sigma']:.3f} over {fits['models']} models ({f['dof']} dof)")


def _figure(rows: list[dict], fits: dict, path: Path) -> Path:
    """eta against pretraining compute with the Wilson intervals, labelled per model, and the fit."""
    from motionscale.viz.figures import pyplot, save_plot

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    points = sorted(rows, key=lambda r: float(r["compute"]))
    c = np.array([float(r["compute"]) for r in points])
    eta = np.array([float(r["eta"]) for r in points])
    low = np.array([float(r["eta_low"]) for r in points])
    high = np.array([float(r["eta_high"]) for r in points])
    ax.errorbar(c, eta, yerr=[eta - low, high - eta], fmt="o", color="C0", capsize=3, label="eta, 95% Wilson interval")
    for r, x, y in zip(points, c, eta):
        # Below the point near the top, where a label above would leave the axes.
        ax.annotate(r["label"], (x, y), textcoords="offset points", xytext=(5, -12 if y > 0.9 else 5), fontsize=8)
    ax.margins(x=0.12)
    if "fit" in fits:
        f = fits["fit"]
        grid = np.geomspace(c.min() / 1.5, c.max() * 1.5, 100)
        ax.plot(grid, f["prefactor"] * grid ** f["exponent"] + f["constant"], "-", color="C1",
                label=headline(fits).split(" over ")[0])
    ax.set_xscale("log")
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("pretraining compute C [FLOPs]")
    ax.set_ylabel("eta: share of failed scenarios")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_plot(fig, path)


def report_section(folder: StudyFolder, figures_dir: Path, formats: tuple[str, ...]) -> ReportSection | None:
    """The closed-loop section of the study report from the folder's ``closedloop/`` (None when
    ``study closedloop`` has not been run): the table per model, the fit and the eta-vs-compute
    figure."""
    root = folder.closedloop
    rows = read_rows(root / TABLE_CSV)
    if not rows:
        return None
    fits = read_json(root / FITS_JSON, "the closed-loop fit") if (root / FITS_JSON).exists() else _fit_from_rows(rows)
    settings = read_json(root / SETTINGS_JSON, "the closed-loop study settings")
    figures_dir = Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    figures = tuple(_figure(rows, fits, figures_dir / f"closedloop_eta.{fmt}") for fmt in formats)
    header = ["model", "run", "N", "pretraining C", "fine-tune FLOPs", "alpha", "calibration more / less (ratio)",
              "scenarios", "failed", "eta (95%)", "collision / more / less", "progress [m]", "logged progress [m]"]
    # A table written before the calibration columns existed shows dashes there.
    body = [[html.escape(r["label"]), html.escape(r["run"]), cell(r["params"]), cell(r["compute"]),
             cell(r["finetune_flops"]), cell(r["alpha"]),
             f"{cell(r.get('calibration_more'))} / {cell(r.get('calibration_less'))} "
             f"({cell(r.get('calibration_ratio'))})", cell(r["scenarios"]), cell(r["failed"]),
             f"{float(r['eta']):.2f} [{float(r['eta_low']):.2f}, {float(r['eta_high']):.2f}]",
             " / ".join(str(r[k]) for k in FAILURE_COLUMNS), cell(r["progress"]), cell(r["logged_progress"])]
            for r in rows]
    search = ("a grid of alphas " + ",".join(f"{a:g}" for a in settings["alphas"]) if settings["alphas"] else
              f"bisection on [0, {settings['alpha_max']:g}] in {settings['alpha_evaluations']} simulations")
    text = (f"<p>Each model fine-tuned into a route-conditioned planner on {float(settings['finetune_flops']):.3g} FLOPs "
            f"(the same for every size), alpha calibrated to a more/less-progress failure ratio of "
            f"{settings['target']:g} on {settings['calibration']} scenes mined for interest (standing starts, junction "
            f"turns, lead vehicles first; {search}; the more / less counts and their ratio (more + 0.5) / (less + "
            f"0.5) reached there in the table), then simulated on {settings['evaluation']} others ("
            f"{settings['seconds']:g} s, R = {settings['rollouts']}, a replan every "
            f"{settings['replan_every']} steps, {html.escape(settings['agents'])} agents). eta is the share of failed "
            f"scenarios ({'an at-fault' if settings.get('collisions') == 'at-fault' else 'a'} collision, or progress "
            f"significantly off the logged driver's). "
            f"<b>{html.escape(headline(fits))}</b>. From <code>motionscale study closedloop</code> "
            f"(<code>{html.escape(str(root / TABLE_CSV))}</code>); docs/closedloop.md.</p>")
    return ReportSection(key="closedloop", title="Closed-loop planning (eta against pretraining compute)",
                         body_html=text + table_html(header, body), figures=figures,
                         captions={"closedloop_eta": "share of failed closed-loop scenarios against the pretraining "
                                                     "compute of the fine-tuned planner, with the power law + constant"},
                         fits=fits)
