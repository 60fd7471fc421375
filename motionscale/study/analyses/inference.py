"""``study inference``: inference-compute scaling of a study's models (the report's §6).

For chosen finished runs of a study folder (:mod:`~motionscale.study.analyses.selection`), every
rollout count R of a sweep (8, 16, ..., 1024 by default) is evaluated on the same validation
examples by :func:`~motionscale.evaluate.run.evaluate` with ``rollouts = (8, 16, ...)`` (one
sample of the largest R per example, nested prefixes for the others), with K = 6 modes for every
metric as in the report. What it writes in the folder's ``inference/``:

- ``evaluations/<run id>-<settings key>.json``: each run's evaluation report (and ``.txt``, its
  terminal table). A (run, settings) pair already there is not evaluated again, so a rerun only
  evaluates what is missing; the key hashes what changes the numbers (R list, K, examples, seed);
- ``table.csv``: one row per (run, R) — run, label, layers, width, params N, training compute,
  budget, R, inference FLOPs per example (``inference_flops``: model + aggregation, as
  ``evaluate`` counts them) and the metrics: ``min_ade`` / ``min_fde`` / ``wade`` over every
  evaluated agent, and the WOMD metrics at 8 s per object type (``miss_rate_8s_vehicle``, ...)
  and ``overall`` (``miss_rate_8s``, ...: the mean over the types that had predictions, the
  challenge's convention);
- ``crossovers.json``: per metric, :func:`~motionscale.scaling.isoloss.crossovers_from_table`'s
  fits of ``metric = a x^b + c`` against inference FLOPs per model and the crossings, with the
  crossings of consecutive sizes listed under ``consecutive``;
- ``figures/``: ``crossovers_<metric>.png`` (metric against inference FLOPs, log x, one curve per
  size, fits and crossings) and ``qualitative_rollouts`` (one validation scene's modes from 16 and
  from the largest R rollouts of the smallest chosen model, drawn by the evaluation's plots);
- ``inference.json``: the settings, the chosen runs and why, the qualitative images.
"""

from __future__ import annotations

import hashlib
import html
import json
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from motionscale.errors import ConfigError, MotionscaleError
from motionscale.io import atomic_write, plain_name, read_json, write_json
from motionscale.settings import setting
from motionscale.study.analyses.rows import write_rows
from motionscale.study.analyses.selection import ChosenRun, RunSelection, select_runs
from motionscale.study.folder import StudyFolder
from motionscale.study.page import ReportSection, cell, check_formats, table_html

TABLE_CSV = "table.csv"
CROSSOVERS_JSON = "crossovers.json"
MANIFEST_JSON = "inference.json"
EVALUATIONS_DIR, QUALITATIVE_DIR, FIGURES_DIR = "evaluations", "qualitative", "figures"
QUALITATIVE_ROLLOUTS = 16
"""The small R of the qualitative figure (the report's 16 vs 1024; the sweep's smallest R when its
largest is not above 16)."""
HORIZON = "8s"
WOMD_COLUMNS = {"min_ade": "min_ade", "min_fde": "min_fde", "miss_rate": "miss_rate", "overlap_rate": "overlap_rate",
                "mean_average_precision": "map", "soft_mean_average_precision": "soft_map"}
"""WomdMetrics field -> table column stem (``<stem>_8s`` overall, ``<stem>_8s_<type>`` per type)."""
CROSSOVER_METRICS = {"min_ade": False, "min_fde": False, "miss_rate_8s": False, "map_8s": True}
"""Metrics whose curves are fitted and crossed, with whether higher is better (the report's four)."""
LABELS = {"min_ade": "minADE [m]", "min_fde": "minFDE [m]", "miss_rate_8s": "miss rate (8 s)", "map_8s": "mAP (8 s)"}


@dataclass(frozen=True)
class InferenceSettings:
    """Which runs, and how each is evaluated (the evaluation settings of the same names)."""

    rollouts: tuple[int, ...] = setting((8, 16, 32, 64, 128, 256, 512, 1024), "rollout counts R, increasing, "
                                                                              "comma separated")
    modes: int = setting(6, "modes K for every metric (at most 6, as the report)")
    max_examples: int = setting(32, "validation examples")
    seed: int = setting(0, "sampling seed, the same for every run")
    batch: int = setting(8, "examples per batch")
    memory_mb: float = setting(1024.0, "memory budget of one sampling call")
    threads: int = setting(0, "torch CPU threads (0: torch's default)")
    device: str = setting("auto", "auto, cpu or cuda")
    formats: tuple[str, ...] = setting(("png", "svg"), "figure formats, comma separated (png and any of svg, pdf)")
    selection: RunSelection = setting(RunSelection(), "which finished runs", flag=False)

    def __post_init__(self) -> None:
        if not self.rollouts or min(self.rollouts) < 1 or list(self.rollouts) != sorted(set(self.rollouts)):
            raise ConfigError(f"--rollouts must be increasing counts >= 1, got {list(self.rollouts)}")
        if not 1 <= self.modes <= 6:
            raise ConfigError(f"--modes must be in 1..6 (the WOMD metrics score at most 6), got {self.modes}")
        if self.max_examples < 1:
            raise ConfigError(f"--max-examples must be >= 1, got {self.max_examples}")
        check_formats(self.formats)

    def key(self) -> str:
        """A short hash of the settings that change the numbers (not batch, memory, threads:
        the sampler is deterministic whatever they are)."""
        values = {"rollouts": list(self.rollouts), "modes": self.modes, "max_examples": self.max_examples,
                  "seed": self.seed, "device": self.device}
        return hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()[:10]

    def recorded(self) -> dict:
        """The evaluation settings as ``inference.json`` records them, with their :meth:`key`."""
        values = {name: getattr(self, name) for name in ("modes", "max_examples", "seed", "batch", "memory_mb",
                                                         "threads", "device")}
        return {"rollouts": list(self.rollouts), **values, "key": self.key()}


@dataclass(frozen=True)
class InferenceResult:
    """What :func:`run` wrote and did."""

    table: Path
    crossovers_json: Path
    crossovers: dict
    """Per metric, the crossovers (``crossovers.json``'s ``metrics``)."""
    figures: tuple[Path, ...]
    evaluated: tuple[str, ...]
    """The runs evaluated now."""
    skipped: tuple[str, ...]
    """The runs whose evaluation was already there."""
    rows: int
    wall_s: float


def _evaluate(run: ChosenRun, settings: InferenceSettings, rollouts: tuple[int, ...], max_examples: int,
              out: Path, *, score_temperature: float, plots: Path | None = None, progress: bool = True) -> Path:
    """The evaluation of ``run`` into ``out`` (its terminal table beside it), unless ``out``
    exists; mode probabilities scored at ``score_temperature`` (the study spec's)."""
    from motionscale.evaluate.report import format_report
    from motionscale.evaluate.run import evaluate
    from motionscale.evaluate.settings import EvaluationSettings

    if out.exists():
        return out
    report = evaluate(EvaluationSettings(
        checkpoint=run.run_dir, data=(run.data,), rollouts=rollouts, modes=settings.modes, womd_modes=settings.modes,
        max_examples=max_examples, seed=settings.seed, batch=settings.batch, memory_mb=settings.memory_mb,
        threads=settings.threads, device=settings.device, out=str(out), plots=None if plots is None else str(plots),
        plot_examples=1, score_temperature=score_temperature), progress=progress)
    with atomic_write(out.with_suffix(".txt"), "w") as handle:
        handle.write(format_report(report) + "\n")
    return out


def _metric_columns(metrics) -> dict[str, float | None]:
    """One row's metrics from an evaluation's :class:`~motionscale.evaluate.results.Metrics`."""
    row: dict[str, float | None] = {}
    everyone = metrics.displacement["all"]
    row.update(min_ade=everyone.min_ade, min_fde=everyone.min_fde, wade=everyone.wade)
    for field, stem in WOMD_COLUMNS.items():
        # The op reports -1 for a type without any prediction: no number, and not in the mean.
        values = {kind: getattr(horizons[HORIZON], field) for kind, horizons in metrics.womd.items()}
        present = [v for v in values.values() if v >= 0]
        row[f"{stem}_{HORIZON}"] = sum(present) / len(present) if present else None
        row.update({f"{stem}_{HORIZON}_{kind}": (v if v >= 0 else None) for kind, v in values.items()})
    return row


def table_rows(run: ChosenRun, evaluation: Path) -> list[dict]:
    """The (run, R) rows of one sweep's evaluation report, in increasing R."""
    from motionscale.evaluate.results import EvaluationReport

    report = EvaluationReport.read(evaluation)
    flops = report.settings["inference_flops_per_example"]
    largest = str(report.settings["rollouts"])
    rows = []
    for r in sorted(flops, key=int):
        metrics = report.metrics if r == largest else report.metrics.by_rollouts[r]
        rows.append({"run": run.id, "model": run.label, "layers": run.layers, "width": run.width,
                     "params": run.params, "compute": run.compute, "budget": run.budget, "rollouts": int(r),
                     "inference_flops": flops[r]["total"], "inference_flops_model": flops[r]["model"],
                     "inference_flops_aggregation": flops[r]["aggregation"], "examples": metrics.examples,
                     **_metric_columns(metrics)})
    return rows


def find_crossovers(rows: list[dict], order: list[str], source: str = TABLE_CSV) -> tuple[dict, dict]:
    """Per metric of :data:`CROSSOVER_METRICS`, the crossovers of the models' curves
    (``crossovers_from_table`` on the table ``source`` names), with the crossings of consecutive
    models of ``order`` (labels in increasing N) under ``consecutive``: ``(JSON-ready results, fit
    objects)``; a metric that cannot be fitted gets ``{"error": why}``."""
    from motionscale.scaling.isoloss import crossovers_from_table
    from motionscale.scaling.table import RunsTable

    pairs = {frozenset(pair) for pair in zip(order, order[1:])}
    out, results = {}, {}
    for metric, higher in CROSSOVER_METRICS.items():
        if len(order) < 2:
            out[metric] = {"error": "one model: crossovers need at least two sizes"}
            continue
        table = RunsTable(source, {k: [row.get(k) for row in rows] for k in ("model", "inference_flops", metric)})
        try:
            result = crossovers_from_table(table, metric=metric, higher_is_better=higher)
        except (MotionscaleError, ValueError, RuntimeError) as exc:
            # A curve with gaps (no prediction of any type), too few R or a fit that fails.
            out[metric] = {"error": str(exc)}
            continue
        consecutive = [c for c in result.crossovers if frozenset(c["models"]) in pairs]
        results[metric] = replace(result, crossovers=consecutive)
        out[metric] = {**result.to_dict(), "consecutive": consecutive}
    return out, results


def write_figures(results: dict, rows: list[dict], qualitative: dict | None, directory: Path,
                  formats: tuple[str, ...]) -> list[Path]:
    """``crossovers_<metric>.png`` per fitted metric (consecutive crossings marked) and the
    ``qualitative_rollouts`` figure in each format; returns the paths."""
    from motionscale.scaling.plots import plot_crossovers
    from motionscale.viz.figures import image_row

    paths = []
    for metric, result in results.items():
        models = [row["model"] for row in rows]
        paths += plot_crossovers(result, directory, models=models, x=[row["inference_flops"] for row in rows],
                                 y=[row[metric] for row in rows])
    if qualitative:
        # The two mode pictures (few and many rollouts, same scene, same model) side by side.
        images = [(f"{rollouts} rollouts -> {qualitative['modes']} modes", image)
                  for rollouts, image in sorted(qualitative["images"].items(), key=lambda item: int(item[0]))]
        title = (f"Modes of one validation scene from few and many rollouts of the same model "
                 f"({qualitative['label']}, N = {qualitative['params']:,}); modes blue-green, ground truth red")
        paths += [image_row(images, title, directory / f"qualitative_rollouts.{fmt}", panel=(5.5, 5.8))
                  for fmt in formats]
    return paths


def run(folder: StudyFolder, settings: InferenceSettings = InferenceSettings(), *,
        progress: bool = True) -> InferenceResult:
    """Evaluate the chosen runs at every R (resumable) and write the folder's ``inference/``
    (module docstring)."""
    chosen = select_runs(folder, settings.selection)
    root = folder.inference
    temperature = folder.spec().evaluation.score_temperature
    # In the evaluations' names: one made at another score temperature is never taken for this one's.
    key = f"{settings.key()}-T{temperature:g}"
    started = time.perf_counter()
    evaluated, skipped, rows = [], [], []
    for n, chosen_run in enumerate(chosen, 1):
        out = root / EVALUATIONS_DIR / f"{chosen_run.id}-{key}.json"
        if out.exists():
            skipped.append(chosen_run.id)
        else:
            if progress:
                print(f"[{n}/{len(chosen)}] {chosen_run.label} (run {chosen_run.id}, N = {chosen_run.params:,}): R = "
                      f"{','.join(map(str, settings.rollouts))} on {settings.max_examples} examples", file=sys.stderr)
            _evaluate(chosen_run, settings, settings.rollouts, settings.max_examples, out,
                      score_temperature=temperature, progress=progress)
            evaluated.append(chosen_run.id)
        rows += table_rows(chosen_run, out)
    qualitative = None
    many = settings.rollouts[-1]
    few = QUALITATIVE_ROLLOUTS if QUALITATIVE_ROLLOUTS < many else settings.rollouts[0]
    if few < many:
        smallest = chosen[0]
        pictures = root / QUALITATIVE_DIR / f"{smallest.id}-{key}"
        images = {}
        for r in (few, many):
            if progress and not (pictures / f"R{r}.json").exists():
                print(f"qualitative figure: {smallest.label}, first validation example, R = {r}", file=sys.stderr)
            _evaluate(smallest, settings, (r,), 1, pictures / f"R{r}.json", score_temperature=temperature,
                      plots=pictures / f"R{r}", progress=progress)
            images[str(r)] = str(sorted((pictures / f"R{r}").glob("*.png"))[0])
        qualitative = {"run": smallest.id, "label": smallest.label, "params": smallest.params,
                       "modes": settings.modes, "images": images}
    write_rows(root / TABLE_CSV, rows)
    crossovers, results = find_crossovers(rows, [r.label for r in chosen], f"{root.name}/{TABLE_CSV}")
    write_json(root / CROSSOVERS_JSON, {"x": "inference_flops (per example, model + aggregation)",
                                        "metrics": crossovers})
    figures = write_figures(results, rows, qualitative, root / FIGURES_DIR, settings.formats)
    write_json(root / MANIFEST_JSON, {
        "settings": {**settings.recorded(), "key": key, "score_temperature": temperature},
        "runs": [{**asdict(r), "evaluation": str(root / EVALUATIONS_DIR / f"{r.id}-{key}.json")} for r in chosen],
        "qualitative": qualitative, "figures": [str(p) for p in figures]})
    return InferenceResult(table=root / TABLE_CSV, crossovers_json=root / CROSSOVERS_JSON, crossovers=crossovers,
                           figures=tuple(figures), evaluated=tuple(evaluated), skipped=tuple(skipped), rows=len(rows),
                           wall_s=time.perf_counter() - started)


def report_section(folder: StudyFolder, figures_dir: Path, formats: tuple[str, ...]) -> ReportSection | None:
    """The inference-scaling section of the study report from the folder's ``inference/`` (None
    when ``study inference`` has not been run): the chosen runs, the table (the four headline
    metrics), the crossovers of consecutive sizes and the figures, copied into ``figures_dir``."""
    from motionscale.scaling.table import read_runs

    root = folder.inference
    if not (root / MANIFEST_JSON).exists():
        return None
    manifest = read_json(root / MANIFEST_JSON, "the inference study's manifest")
    crossovers = read_json(root / CROSSOVERS_JSON, "the inference study's crossovers")["metrics"]
    table = read_runs(root / TABLE_CSV)
    settings = manifest["settings"]
    figures = []
    for listed in manifest["figures"]:
        # Only the analysis' own figures folder: the manifest is a file of the folder, not a path to trust.
        source = root / FIGURES_DIR / plain_name(Path(listed).name, "figure", path=root / MANIFEST_JSON)
        if source.suffix.lstrip(".") in formats and source.exists():
            target = Path(figures_dir) / source.name
            with atomic_write(target, "wb") as handle:
                handle.write(source.read_bytes())
            figures.append(target)
    parts = [f"<p>Each model sampled R = {', '.join(map(str, settings['rollouts']))} joint rollouts per example "
             f"(one sample of the largest R, nested prefixes) on the same {settings['max_examples']} validation "
             f"examples, reduced to K = {settings['modes']} modes per agent (NMS + k-means); inference FLOPs per "
             f"example count the encoder once, the KV-cached decoder per rollout and the aggregation. WOMD metrics "
             f"at 8 s, averaged over the object types with predictions. From <code>motionscale study inference</code> "
             f"(<code>{html.escape(str(root / TABLE_CSV))}</code>).</p>"]
    parts.append(table_html(["model", "run", "N", "training C", "why"],
                            [[html.escape(r["label"]), html.escape(r["id"]), r["params"], r["compute"],
                              html.escape(r["reason"])] for r in manifest["runs"]]))
    shown = ["model", "rollouts", "inference_flops", *CROSSOVER_METRICS]
    parts.append(table_html(["model", "R", "inference FLOPs / example", *(LABELS[m] for m in CROSSOVER_METRICS)],
                            [[cell(table.raw[c][i]) for c in shown] for i in range(len(table))]))
    rows = []
    for metric, result in crossovers.items():
        if "error" in result:
            rows.append([LABELS[metric], "–", "–", "–", "–", html.escape(f"not fitted: {result['error']}")])
            continue
        if not result["consecutive"]:
            rows.append([LABELS[metric], "–", "–", "–", "–", "no crossing of consecutive sizes in their common range"])
        for c in result["consecutive"]:
            rows.append([LABELS[metric], html.escape(" × ".join(c["models"])), c["x"], c["x_sigma_ln"], c["value"],
                         html.escape(f"{c['better_after']} better beyond")])
    parts.append("<h3>Crossovers of consecutive sizes</h3><p>Each model's curve fitted as metric = a x^b + c "
                 "against inference FLOPs x (<code>motionscale fit crossover</code>); crossings inside the range both "
                 "models were measured on, σ(ln x*) to first order.</p>"
                 + table_html(["metric", "models", "inference FLOPs x*", "σ ln x*", "metric at x*", "note"], rows))
    captions = {f"crossovers_{m}": f"{LABELS[m]} against inference FLOPs per example (log x), one curve per model "
                                   f"size, fits a x^b + c (±3σ), crossings of consecutive sizes dotted."
                for m in CROSSOVER_METRICS}
    if manifest["qualitative"]:
        few, many = sorted(manifest["qualitative"]["images"], key=int)
        captions["qualitative_rollouts"] = (f"One validation scene's {settings['modes']} modes from {few} and from "
                                            f"{many} rollouts of the same model, {manifest['qualitative']['label']} "
                                            "(report Fig. 'qualitative rollouts').")
    fits = {"runs": [r["id"] for r in manifest["runs"]], "settings": settings,
            "crossovers": {m: r.get("consecutive", r) for m, r in crossovers.items()}}
    return ReportSection(key="inference", title="Inference-compute scaling (§6)", body_html="".join(parts),
                         figures=tuple(figures), captions=captions, fits=fits)
