"""One evaluation as a function: :func:`evaluate` loads the predictor (a trained run or a
kinematic baseline), opens the data, predicts and scores every example and returns the typed
report, also written to ``settings.out`` and drawn to ``settings.plots`` when asked
(docs/evaluate.md). ``motionscale evaluate`` and a study's runs call it alike.
"""

from __future__ import annotations

from motionscale.evaluate.results import EvaluationReport
from motionscale.evaluate.settings import EvaluationSettings
from motionscale.model.threads import torch_threads

REPORT_SETTINGS = ("preset", "horizon_s", "agents", "modes", "womd_modes", "rollouts", "rollout_counts",
                   "inference_flops_per_example", "top_p", "temperature", "seed", "threshold", "iterations",
                   "aggregation", "mode_scores", "score_temperature", "batch", "memory_mb", "max_examples")
"""The keys of a report's ``settings``, in order; a predictor's setting that a baseline does not
have (rollouts, sampling, aggregation) is None."""


def _check_model_memory(settings: EvaluationSettings, device: str) -> None:
    """Refuse, from the run's config.json and before its checkpoint is read, a model that would
    not fit ``device`` beside the sampling budget ``memory_mb``."""
    from motionscale.model.accounting import check_memory
    from motionscale.train.checkpoint import RunDirectory, model_config_from_saved

    run = RunDirectory(settings.checkpoint)
    check_memory(model_config_from_saved(run.saved_config(), run.config), training=False, device=device,
                 extra_bytes=int(settings.memory_mb * 2**20), what=f"evaluate --checkpoint {settings.checkpoint}")


def _open(settings: EvaluationSettings):
    """(predictor, the report's ``predictor`` entry, the evaluation data) of ``settings``."""
    from motionscale.evaluate.sources import open_eval_data
    from motionscale.examples import preset
    from motionscale.predict.predictors import BaselinePredictor, ModelPredictor

    if settings.checkpoint is not None:
        from motionscale.train.checkpoint import load_trained_model
        from motionscale.train.runtime import pick_device

        device = str(pick_device(settings.device))
        _check_model_memory(settings, device)
        model, config = load_trained_model(settings.checkpoint, device)
        predictor = ModelPredictor(model, config, rollouts=settings.rollouts[-1], top_p=settings.top_p,
                                   temperature=settings.temperature, seed=settings.seed, device=device,
                                   memory_mb=settings.memory_mb, aggregation=settings.aggregation_config())
        description = {"name": "model", "checkpoint": settings.checkpoint, "layers": model.cfg.layers,
                       "width": model.cfg.width, "device": device}
        return predictor, description, open_eval_data(list(settings.data), config)
    # A baseline follows the preset, else the shards' config, else the womd preset.
    data = open_eval_data(list(settings.data), preset(settings.preset) if settings.preset else None)
    return BaselinePredictor(settings.baseline, data.config), {"name": settings.baseline}, data


def _write_plots(folder: str, plotted, config) -> list[str]:
    """One bird's-eye picture per kept example (its WOMD modes and the ground truth) in ``folder``."""
    from pathlib import Path

    import numpy as np

    from motionscale.evaluate.truth import future_truth
    from motionscale.io import safe_name
    from motionscale.viz.modes import save_modes_plot

    written = []
    for n, (item, modes, b, evaluated) in enumerate(plotted):
        tracks = item.example.modeled.track_index[evaluated]
        keep = modes.valid[b][evaluated]
        truth_xy, truth_valid = future_truth(item.scene, item.example.current_index, tracks, config.future_steps,
                                             config.action_stride)
        path = Path(folder) / f"{n:03d}_{safe_name(item.scene.scenario_id)}_{item.example.current_index}.png"
        save_modes_plot(path, item.scene, item.example.current_index, tracks,
                        modes.trajectories[b][evaluated], np.where(keep, modes.probabilities[b][evaluated], np.nan),
                        truth_xy, truth_valid,
                        title=f"scenario {item.scene.scenario_id} · step {item.example.current_index} · "
                              f"{int(keep.any(axis=0).sum())} modes, {int(np.sum(evaluated))} agents")
        written.append(str(path))
    return written


def evaluate(settings: EvaluationSettings, *, progress: bool = False) -> EvaluationReport:
    """Evaluate as ``settings`` say and return the report; ``settings.out`` gets its JSON
    (atomically) and ``settings.plots`` its pictures. Both paths are checked before anything is
    loaded, so a finished evaluation is not lost to an unwritable path. ``progress`` shows a bar on
    stderr. A data set without a single example is a :class:`~motionscale.errors.DataError`
    naming the skip reasons."""
    import sys
    import time

    from tqdm import tqdm

    from motionscale.errors import DataError, check_output_dir, check_output_file
    from motionscale.evaluate.evaluator import run_evaluation, summarize
    from motionscale.io import write_json

    if settings.out:
        check_output_file(settings.out, "--out")
    if settings.plots:
        check_output_dir(settings.plots, "--plots")
    predictor, description, data = _open(settings)
    config = data.config
    asked = predictor.settings(settings.modes, settings.womd_modes, settings.rollouts)
    limit = settings.max_examples
    total = data.total if limit is None else min(data.total or limit, limit)
    start = time.perf_counter()
    with tqdm(total=total, unit="example", desc="evaluate", disable=not progress, file=sys.stderr) as bar, \
            torch_threads(settings.threads):
        result = run_evaluation(data.items(), predictor, config=config, modes=settings.modes,
                                womd_modes=settings.womd_modes, batch_size=settings.batch, max_examples=limit,
                                agents=settings.agents, keep_for_plots=settings.plot_examples if settings.plots else 0,
                                progress=bar, rollout_counts=asked["rollout_counts"])
    if result.examples == 0:
        skipped = ", ".join(f"{reason} {n}" for reason, n in sorted(data.skipped.items())) or "no scenes"
        raise DataError(f"no example to evaluate with the {config.name!r} preset (skipped: {skipped})", path=data.path)
    metrics = summarize(result, wall_s=time.perf_counter() - start)
    values = {"preset": config.name, "horizon_s": config.future_steps / config.tokens.steps_per_second,
              "agents": settings.agents, "batch": settings.batch, "max_examples": limit, **asked}
    report = EvaluationReport(
        predictor=description,
        data={"path": data.path, "kind": data.kind, "split": "validation" if data.kind == "shards" else None},
        settings={key: values.get(key) for key in REPORT_SETTINGS},
        skipped=dict(sorted(data.skipped.items())),
        metrics=metrics,
        plots=_write_plots(settings.plots, result.plotted, config) if settings.plots else [],
    )
    if settings.out:
        write_json(settings.out, report.to_dict())
    return report
