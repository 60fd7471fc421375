"""``study ablations``: how much a study's models rely on each part of the scene, against size and
compute.

For chosen finished runs (:mod:`~motionscale.study.analyses.selection`; by default the
compute-optimal run of each budget), the validation loss is measured with the full scene and with
each scene input hidden by its validity (:func:`motionscale.evaluate.loss.evaluate_loss` with
``ablations``): ``scene`` (all of it), ``other_agents`` (the context agents that are not modeled),
and every other input by name (``roadgraph``, ``traffic_lights``, ...). A model that uses an input
loses more when it is hidden. What it writes in the folder's ``ablations/``:

- ``losses/<run id>.json``: the run's losses, full and per ablation, overall and per agent group.
  A run already there is not evaluated again (finished runs do not change), so a rerun only
  evaluates what is missing;
- ``table.csv``: one row per (run, ablation) — run, label, layers, width, params N, training
  compute C, budget, ablation (``none`` for the full scene), ``loss`` and ``loss_<group>``, and
  ``delta`` / ``delta_<group>``, the increase over the full scene's loss (nats per token);
- ``ablations.json``: the chosen runs and why.

``study report`` reads them (:func:`report_section`) and draws the increase per ablation against N
and C.
"""

from __future__ import annotations

import html
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from motionscale.data.scene import AGENT_GROUPS
from motionscale.io import read_json, write_json
from motionscale.settings import setting
from motionscale.study.analyses.rows import read_rows, write_rows
from motionscale.study.analyses.selection import ChosenRun, RunSelection, select_runs
from motionscale.study.folder import StudyFolder
from motionscale.study.page import ReportSection, table_html

TABLE_CSV = "table.csv"
MANIFEST_JSON = "ablations.json"
LOSSES_DIR = "losses"
FULL = "none"
"""The ``ablation`` of the full-scene rows."""
LOSS_KEYS = {"loss": "val_loss", **{f"loss_{g}": f"val_loss_{g}" for g in AGENT_GROUPS}}
"""Table column -> key of :func:`~motionscale.evaluate.loss.evaluate_loss`'s losses."""


@dataclass(frozen=True)
class AblationSettings:
    """Which runs, and how their losses are evaluated."""

    batch: int = setting(32, "examples per batch")
    device: str = setting("auto", "auto, cpu or cuda")
    selection: RunSelection = setting(RunSelection(), "which finished runs", flag=False)


@dataclass(frozen=True)
class AblationResult:
    """What :func:`run` wrote and did."""

    table: Path
    manifest: Path
    runs: int
    evaluated: int
    """The runs evaluated now (the others were already)."""


def run(folder: StudyFolder, settings: AblationSettings = AblationSettings(), *,
        progress: bool = True) -> AblationResult:
    """Evaluate the chosen runs' losses with every ablation their model allows (skipping runs
    already evaluated) and write ``table.csv`` and ``ablations.json``."""
    from tqdm import tqdm

    from motionscale.evaluate.loss import ablation_names, evaluate_loss
    from motionscale.train.checkpoint import RunDirectory, model_config_from_saved
    from motionscale.train.runtime import pick_device

    root = folder.ablations
    chosen = select_runs(folder, settings.selection)
    device = str(pick_device(settings.device))
    evaluated = 0
    for chosen_run in tqdm(chosen, desc="ablations", unit="run", disable=not progress, file=sys.stderr):
        path = root / LOSSES_DIR / f"{chosen_run.id}.json"
        if path.exists():
            continue
        directory = RunDirectory(chosen_run.run_dir)
        names = ablation_names(model_config_from_saved(directory.saved_config(), directory.config))
        result = evaluate_loss(chosen_run.run_dir, chosen_run.data, ablations=names, batch_size=settings.batch,
                               device=device)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, {"run": chosen_run.id, "data": chosen_run.data, **result})
        evaluated += 1
    rows = [row for r in chosen for row in table_rows(r, read_json(root / LOSSES_DIR / f"{r.id}.json",
                                                                    "the run's ablation losses"))]
    write_rows(root / TABLE_CSV, rows)
    write_json(root / MANIFEST_JSON, {"runs": [{"id": r.id, "label": r.label, "params": r.params, "compute": r.compute,
                                                "reason": r.reason} for r in chosen]})
    return AblationResult(table=root / TABLE_CSV, manifest=root / MANIFEST_JSON, runs=len(chosen),
                          evaluated=evaluated)


def table_rows(chosen_run: ChosenRun, result: dict) -> list[dict]:
    """The table rows of one run from its :func:`~motionscale.evaluate.loss.evaluate_loss`
    result: the full scene first."""
    def losses(values: dict) -> dict:
        return {column: values.get(key) for column, key in LOSS_KEYS.items()}

    full = losses(result["loss"])
    base = {"run": chosen_run.id, "label": chosen_run.label, "layers": chosen_run.layers, "width": chosen_run.width,
            "params": chosen_run.params, "compute": chosen_run.compute, "budget": chosen_run.budget,
            "examples": result["examples"]}
    rows = []
    for name, values in [(FULL, result["loss"]), *result["ablations"].items()]:
        row = {**base, "ablation": name, **losses(values)}
        for column in LOSS_KEYS:
            delta = column.replace("loss", "delta", 1)
            row[delta] = None if row[column] is None or full[column] is None else row[column] - full[column]
        rows.append(row)
    return rows


def _figure(rows: list[dict], path: Path) -> Path:
    """Loss increase per ablation against N (left) and training compute C (right), log x."""
    from motionscale.viz.figures import colors, pyplot, save_plot

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    names = list(dict.fromkeys(r["ablation"] for r in rows if r["ablation"] != FULL))
    for name, color in zip(names, colors(len(names))):
        mine = sorted((r for r in rows if r["ablation"] == name), key=lambda r: (float(r["params"]), float(r["compute"])))
        for ax, x in zip(axes, ("params", "compute")):
            points = sorted((float(r[x]), float(r["delta"])) for r in mine if r["delta"] not in ("", None))
            ax.plot(*zip(*points), "o-", color=color, label=f"without {name}")
    for ax, label in zip(axes, ("parameters N", "training compute C [FLOPs]")):
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.axhline(0.0, color="grey", lw=0.8)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("validation loss increase [nats / token]")
    axes[1].legend(fontsize=8)
    return save_plot(fig, path)


def report_section(folder: StudyFolder, figures_dir: Path, formats: tuple[str, ...]) -> ReportSection | None:
    """The scene-reliance section of the study report from the folder's ``ablations/`` (None when
    ``study ablations`` has not been run): the loss per ablation and run, and the figure."""
    root = folder.ablations
    rows = read_rows(root / TABLE_CSV)
    if not rows:
        return None
    figures_dir = Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    figures = tuple(_figure(rows, figures_dir / f"ablations.{fmt}") for fmt in formats)
    header = ["model", "run", "N", "C", "ablation", "loss", *(f"loss {g}" for g in AGENT_GROUPS), "increase"]
    body = [[html.escape(r["label"]), html.escape(r["run"]), _number(r["params"]), _number(r["compute"]),
             html.escape(r["ablation"]),
             _number(r["loss"]), *(_number(r[f"loss_{g}"]) for g in AGENT_GROUPS), _number(r["delta"])] for r in rows]
    text = ("<p>Validation loss (nats per token) of each chosen model with the full scene and with parts of it "
            "hidden by their validity (never zeroed): <i>scene</i> hides everything but the modeled agents' own "
            "rows, <i>other_agents</i> the context agents that are not modeled. The increase measures how much the "
            "model uses that input. From <code>motionscale study ablations</code> "
            f"(<code>{html.escape(str(root / TABLE_CSV))}</code>); docs/diagnostics.md.</p>")
    fits = {name: {r["run"]: _number(r["delta"]) for r in rows if r["ablation"] == name}
            for name in dict.fromkeys(r["ablation"] for r in rows) if name != FULL}
    return ReportSection(key="ablations", title="Scene reliance (ablations)", body_html=text + table_html(header, body),
                         figures=figures, captions={"ablations": "validation loss increase when an input is hidden, "
                                                                 "against model size N and training compute C"},
                         fits=fits)


def _number(value) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None
