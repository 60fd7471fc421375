"""``study inference``: inference-compute scaling of a study's models (the report's §6).

For chosen finished runs of a study folder, every rollout count R of a sweep (8, 16, ..., 1024 by
default) is evaluated on the same validation examples by ``motionscale evaluate --rollouts
8,16,...`` (one sample of the largest R per example, nested prefixes for the others), with K = 6
modes for every metric as in the report. What it writes under ``DIR/inference/``:

- ``evaluations/<run id>-<settings key>.json``: each run's evaluate JSON (and ``.txt``, its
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
  from the largest R rollouts of the smallest chosen model, drawn by ``evaluate --plots``);
- ``inference.json``: the settings, the chosen runs and why, the qualitative images.

Which runs: by default the compute-optimal model of each budget, the finished run whose N is
nearest (in ln N) the band's iso-FLOP vertex of the validation loss (the lowest-loss run where the
band has no vertex: fewer than 3 runs); or ``runs`` (ids, or ``all``) or ``sizes`` (``LxW``
shapes) given on the command line.
"""

from __future__ import annotations

import hashlib
import html
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from motionscale.errors import ConfigError, MotionscaleError
from motionscale.io import atomic_write, read_json, write_json

INFERENCE_DIR = "inference"
TABLE_CSV = "table.csv"
CROSSOVERS_JSON = "crossovers.json"
MANIFEST_JSON = "inference.json"
DEFAULT_ROLLOUTS = (8, 16, 32, 64, 128, 256, 512, 1024)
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
    """How each chosen run is evaluated (``motionscale evaluate`` options of the same names)."""

    rollouts: tuple[int, ...] = DEFAULT_ROLLOUTS
    modes: int = 6
    """K for minADE / minFDE / wADE and for the WOMD metrics (at most 6)."""
    max_examples: int = 32
    seed: int = 0
    batch: int = 8
    memory_mb: float = 1024.0
    threads: int = 0
    device: str = "auto"

    def __post_init__(self) -> None:
        if not self.rollouts or min(self.rollouts) < 1 or list(self.rollouts) != sorted(set(self.rollouts)):
            raise ConfigError(f"--rollouts must be increasing counts >= 1, got {list(self.rollouts)}")
        if not 1 <= self.modes <= 6:
            raise ConfigError(f"--modes must be in 1..6 (the WOMD metrics score at most 6), got {self.modes}")
        if self.max_examples < 1:
            raise ConfigError(f"--max-examples must be >= 1, got {self.max_examples}")

    def key(self) -> str:
        """A short hash of the settings that change the numbers (not batch, memory, threads:
        the sampler is deterministic whatever they are)."""
        values = {"rollouts": list(self.rollouts), "modes": self.modes, "max_examples": self.max_examples,
                  "seed": self.seed, "device": self.device}
        return hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()[:10]


@dataclass(frozen=True)
class ChosenRun:
    """One finished run of the study chosen for the inference sweep."""

    id: str
    label: str
    layers: int
    width: int
    params: int
    compute: float
    budget: float
    run_dir: str
    data: str
    """The shards it was trained on; evaluated on their validation split."""
    reason: str


def _finished(study_dir: Path) -> list[dict]:
    from motionscale.study.collect import study_rows
    from motionscale.study.folder import StudyFolder

    done = [row for row in study_rows(StudyFolder(study_dir)) if row["status"] == "done"]
    if not done:
        raise ConfigError(f"{study_dir}: no finished run (run `motionscale study run` first)")
    return done


def _optimal(done: list[dict]) -> list[tuple[dict, str]]:
    """Per budget, the run nearest the iso-FLOP vertex of the validation loss in ln N, or the
    band's lowest-loss run where the vertex is no minimum inside its sizes."""
    from motionscale.scaling.isoflop import NON_POSITIVE_CURVATURE, VERTEX_OUTSIDE_RANGE, isoflop_from_table
    from motionscale.scaling.table import RunsTable

    rows = [r for r in done if r.get("loss") is not None and math.isfinite(float(r["loss"]))]
    if not rows:
        raise ConfigError("no finished run has a validation loss: cannot find the compute-optimal models")
    table = RunsTable("study runs", {k: [r[k] for r in rows] for k in ("params", "examples", "compute", "loss", "band")})
    picks = []
    for band in isoflop_from_table(table).bands:
        members = [rows[i] for i in band.rows]
        # A vertex picks a run only when it is a minimum inside the sizes run: a concave band's
        # vertex is its worst point, and one beyond the range says the optimum was not bracketed.
        unbracketed = {NON_POSITIVE_CURVATURE, VERTEX_OUTSIDE_RANGE} & set(band.flags)
        if band.x_opt is None or unbracketed:
            best = min(members, key=lambda r: float(r["loss"]))
            why = "no iso-FLOP vertex" if band.x_opt is None else "no minimum bracketed"
            picks.append((best, f"lowest validation loss of band C = {band.compute:.3g} ({why}: "
                                f"{', '.join(band.flags)})"))
            continue
        best = min(members, key=lambda r: abs(math.log(float(r["params"]) / band.x_opt)))
        flags = f"; band flags: {', '.join(band.flags)}" if band.flags else ""
        picks.append((best, f"nearest the iso-FLOP vertex N_opt = {band.x_opt:.3g} of band C = {band.compute:.3g}"
                            f"{flags}"))
    return picks


def _shape(text: str) -> tuple[int, int]:
    try:
        layers, width = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--sizes: {text!r} is not LAYERSxWIDTH (e.g. 1x24)") from None
    return layers, width


def select_runs(study_dir: Path, runs: list[str] | None = None, sizes: list[str] | None = None) -> list[ChosenRun]:
    """The chosen finished runs in increasing N: ``runs`` (ids or unique id prefixes, or
    ``["all"]``), else ``sizes`` (``LxW``, every finished run of that shape), else the
    compute-optimal run of each budget (module docstring)."""
    if runs and sizes:
        raise ConfigError("give --runs or --sizes, not both")
    done = _finished(study_dir)
    if runs == ["all"]:
        picks = [(row, "every finished run (--runs all)") for row in done]
    elif runs:
        picks = []
        for wanted in runs:
            match = [row for row in done if row["id"].startswith(wanted)]
            if len(match) != 1:
                known = ", ".join(row["id"] for row in done)
                raise ConfigError(f"--runs {wanted}: {'no' if not match else 'more than one'} finished run of "
                                  f"{study_dir} has that id (finished: {known})")
            picks.append((match[0], "named with --runs"))
    elif sizes:
        picks = []
        for text in sizes:
            layers, width = _shape(text)
            match = [row for row in done if (row["layers"], row["width"]) == (layers, width)]
            if not match:
                known = ", ".join(sorted({f"{row['layers']}x{row['width']}" for row in done}))
                raise ConfigError(f"--sizes {text}: no finished run of {study_dir} has that shape (finished: {known})")
            picks += [(row, "named with --sizes") for row in match]
    else:
        picks = _optimal(done)
    unique = {row["id"]: (row, reason) for row, reason in picks}
    chosen = sorted(unique.values(), key=lambda pick: (float(pick[0]["params"]), float(pick[0]["compute"])))
    shapes = [(row["layers"], row["width"]) for row, _ in chosen]
    out = []
    for row, reason in chosen:
        job = read_json(Path(row["run_dir"]) / "job.json", "the run's job")
        label = f"L{row['layers']} d{row['width']}"
        if shapes.count((row["layers"], row["width"])) > 1:
            label += f" C={float(row['budget_flops']):.2g}"
        out.append(ChosenRun(id=row["id"], label=label, layers=int(row["layers"]), width=int(row["width"]),
                             params=int(row["params"]), compute=float(row["compute"]),
                             budget=float(row["budget_flops"]), run_dir=str(row["run_dir"]),
                             data=str(job["train"]["data"]), reason=reason))
    return out


def _evaluate(run: ChosenRun, settings: InferenceSettings, rollouts: tuple[int, ...], max_examples: int,
              out: Path, *, plots: Path | None = None, progress: bool = True) -> Path:
    """The evaluation of ``run`` into ``out`` (its terminal table beside it), unless ``out``
    exists."""
    from motionscale.evaluate.report import format_report
    from motionscale.evaluate.run import evaluate
    from motionscale.evaluate.settings import EvaluationSettings

    if out.exists():
        return out
    report = evaluate(EvaluationSettings(
        checkpoint=run.run_dir, data=(run.data,), rollouts=rollouts, modes=settings.modes, womd_modes=settings.modes,
        max_examples=max_examples, seed=settings.seed, batch=settings.batch, memory_mb=settings.memory_mb,
        threads=settings.threads, device=settings.device, out=str(out), plots=None if plots is None else str(plots),
        plot_examples=1), progress=progress)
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
    """The (run, R) rows of one sweep's evaluate JSON, in increasing R."""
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


def find_crossovers(rows: list[dict], order: list[str]) -> tuple[dict, dict]:
    """Per metric of :data:`CROSSOVER_METRICS`, the crossovers of the models' curves
    (``crossovers_from_table``), with the crossings of consecutive models of ``order`` (labels in
    increasing N) under ``consecutive``: ``(JSON-ready results, fit objects)``; a metric that
    cannot be fitted gets ``{"error": why}``."""
    from motionscale.scaling.isoloss import crossovers_from_table
    from motionscale.scaling.table import RunsTable

    pairs = {frozenset(pair) for pair in zip(order, order[1:])}
    out, results = {}, {}
    for metric, higher in CROSSOVER_METRICS.items():
        if len(order) < 2:
            out[metric] = {"error": "one model: crossovers need at least two sizes"}
            continue
        table = RunsTable(f"{INFERENCE_DIR}/{TABLE_CSV}", {k: [row.get(k) for row in rows]
                                                           for k in ("model", "inference_flops", metric)})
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

    paths = []
    for metric, result in results.items():
        models = [row["model"] for row in rows]
        paths += plot_crossovers(result, directory, models=models, x=[row["inference_flops"] for row in rows],
                                 y=[row[metric] for row in rows])
    if qualitative:
        paths += [_qualitative(qualitative, directory / f"qualitative_rollouts.{fmt}") for fmt in formats]
    return paths


def _qualitative(qualitative: dict, path: Path) -> Path:
    """The two mode pictures (few and many rollouts, same scene, same model) side by side."""
    from motionscale.viz.figures import pyplot as _pyplot, save_plot as _save

    plt = _pyplot()
    images = qualitative["images"]
    fig, axes = plt.subplots(1, len(images), figsize=(5.5 * len(images), 5.8), squeeze=False)
    for ax, (rollouts, image) in zip(axes[0], sorted(images.items(), key=lambda item: int(item[0]))):
        ax.imshow(plt.imread(image))
        ax.set_title(f"{rollouts} rollouts -> {qualitative['modes']} modes", fontsize=10)
        ax.axis("off")
    fig.suptitle(f"Modes of one validation scene from few and many rollouts of the same model "
                 f"({qualitative['label']}, N = {qualitative['params']:,}); modes blue-green, ground truth red",
                 fontsize=9)
    return _save(fig, path)


def run_inference(study_dir: str | Path, settings: InferenceSettings = InferenceSettings(), *,
                  runs: list[str] | None = None, sizes: list[str] | None = None,
                  formats: tuple[str, ...] = ("png", "svg"), progress: bool = True) -> dict:
    """Evaluate the chosen runs at every R (resumable) and write ``DIR/inference/`` (module
    docstring); returns ``{"table", "crossovers", "figures", "evaluated", "skipped", "wall_s"}``."""
    from motionscale.scaling.table import write_runs_csv

    study_dir = Path(study_dir)
    if "png" not in formats or any(f not in ("png", "svg", "pdf") for f in formats):
        raise ConfigError(f"--formats must include png and only png, svg, pdf; got {','.join(formats)}")
    chosen = select_runs(study_dir, runs, sizes)
    root = study_dir / INFERENCE_DIR
    key = settings.key()
    started = time.perf_counter()
    evaluated, skipped, rows = [], [], []
    for n, run in enumerate(chosen, 1):
        out = root / "evaluations" / f"{run.id}-{key}.json"
        if out.exists():
            skipped.append(run.id)
        else:
            if progress:
                print(f"[{n}/{len(chosen)}] {run.label} (run {run.id}, N = {run.params:,}): R = "
                      f"{','.join(map(str, settings.rollouts))} on {settings.max_examples} examples", file=sys.stderr)
            _evaluate(run, settings, settings.rollouts, settings.max_examples, out, progress=progress)
            evaluated.append(run.id)
        rows += table_rows(run, out)
    qualitative = None
    many = settings.rollouts[-1]
    few = QUALITATIVE_ROLLOUTS if QUALITATIVE_ROLLOUTS < many else settings.rollouts[0]
    if few < many:
        run = chosen[0]
        folder = root / "qualitative" / f"{run.id}-{key}"
        images = {}
        for r in (few, many):
            if progress and not (folder / f"R{r}.json").exists():
                print(f"qualitative figure: {run.label}, first validation example, R = {r}", file=sys.stderr)
            _evaluate(run, settings, (r,), 1, folder / f"R{r}.json", plots=folder / f"R{r}", progress=progress)
            images[str(r)] = str(sorted((folder / f"R{r}").glob("*.png"))[0])
        qualitative = {"run": run.id, "label": run.label, "params": run.params, "modes": settings.modes,
                       "images": images}
    columns = list(dict.fromkeys(k for row in rows for k in row))
    write_runs_csv(root / TABLE_CSV, {k: ["" if row.get(k) is None else row[k] for row in rows] for k in columns})
    crossovers, results = find_crossovers(rows, [run.label for run in chosen])
    write_json(root / CROSSOVERS_JSON, {"x": "inference_flops (per example, model + aggregation)",
                                        "metrics": crossovers})
    figures = write_figures(results, rows, qualitative, root / "figures", formats)
    write_json(root / MANIFEST_JSON, {
        "settings": {**asdict(settings), "rollouts": list(settings.rollouts), "key": key},
        "runs": [{**asdict(run), "evaluation": str(root / "evaluations" / f"{run.id}-{key}.json")} for run in chosen],
        "qualitative": qualitative, "figures": [str(p) for p in figures]})
    return {"table": str(root / TABLE_CSV), "crossovers": str(root / CROSSOVERS_JSON), "figures": [str(p) for p in figures],
            "evaluated": evaluated, "skipped": skipped, "rows": len(rows), "wall_s": time.perf_counter() - started,
            "summary": crossovers}


def report_section(study_dir: Path, figures_dir: Path, formats: tuple[str, ...]):
    """The inference-scaling section of the study report from ``DIR/inference/`` (None when
    ``study inference`` has not been run): the chosen runs, the table (the four headline
    metrics), the crossovers of consecutive sizes and the figures, copied into ``figures_dir``."""
    from motionscale.scaling.table import read_runs
    from motionscale.study.page import cell as _cell, table_html as _table
    from motionscale.study.sections import ReportSection

    root = Path(study_dir) / INFERENCE_DIR
    if not (root / MANIFEST_JSON).exists():
        return None
    manifest = read_json(root / MANIFEST_JSON, "the inference study's manifest")
    crossovers = read_json(root / CROSSOVERS_JSON, "the inference study's crossovers")["metrics"]
    table = read_runs(root / TABLE_CSV)
    settings = manifest["settings"]
    figures = []
    for source in map(Path, manifest["figures"]):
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
    parts.append(_table(["model", "run", "N", "training C", "why"],
                        [[html.escape(r["label"]), html.escape(r["id"]), r["params"], r["compute"],
                          html.escape(r["reason"])] for r in manifest["runs"]]))
    shown = ["model", "rollouts", "inference_flops", *CROSSOVER_METRICS]
    parts.append(_table(["model", "R", "inference FLOPs / example", *(LABELS[m] for m in CROSSOVER_METRICS)],
                        [[_cell(table.raw[c][i]) for c in shown] for i in range(len(table))]))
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
                 + _table(["metric", "models", "inference FLOPs x*", "σ ln x*", "metric at x*", "note"], rows))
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

