"""Which finished runs of a study an analysis works on (``study inference``, ``ablations``,
``closedloop``).

By default the compute-optimal model of each budget: the finished run whose N is nearest (in
ln N) the band's iso-FLOP vertex of the validation loss, or the band's lowest-loss run where the
band has no vertex (fewer than 3 runs) or the vertex is no minimum inside its sizes; otherwise
the runs named by id (or ``all``) or by shape (:class:`RunSelection`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from motionscale.errors import ConfigError
from motionscale.io import read_json
from motionscale.settings import setting
from motionscale.study.collect import study_rows
from motionscale.study.folder import StudyFolder


@dataclass(frozen=True)
class RunSelection:
    """The runs an analysis works on: ``runs`` (ids or unique id prefixes, or ``all``), else
    ``sizes`` (``LxW`` shapes: every finished run of each), else the compute-optimal run of each
    budget."""

    runs: tuple[str, ...] = setting((), "run ids (or unique prefixes), or all: every finished run (default: the "
                                        "compute-optimal run of each budget)")
    sizes: tuple[str, ...] = setting((), "every finished run of these shapes, LAYERSxWIDTH (e.g. 1x24,2x32)")

    def __post_init__(self) -> None:
        if self.runs and self.sizes:
            raise ConfigError("give --runs or --sizes, not both")


@dataclass(frozen=True)
class ChosenRun:
    """One finished run of the study chosen for an analysis."""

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


def _finished(folder: StudyFolder) -> list[dict]:
    done = [row for row in study_rows(folder) if row["status"] == "done"]
    if not done:
        raise ConfigError(f"{folder.root}: no finished run (run `motionscale study run` first)")
    return done


AT_VERTEX = "nearest the iso-FLOP vertex"
"""How :func:`compute_optimal`'s reason starts for a run picked at a bracketed vertex (a band whose
optimum lies inside its sizes; otherwise the band's lowest-loss run, at or near its edge)."""


def compute_optimal(done: list[dict]) -> list[tuple[dict, str]]:
    """Per budget, ``(row, why)`` of the runs-table row nearest the iso-FLOP vertex of the
    validation loss in ln N, or the band's lowest-loss row where the vertex is no minimum inside
    its sizes."""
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
        picks.append((best, f"{AT_VERTEX} N_opt = {band.x_opt:.3g} of band C = {band.compute:.3g}"
                            f"{flags}"))
    return picks


def _shape(text: str) -> tuple[int, int]:
    try:
        layers, width = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--sizes: {text!r} is not LAYERSxWIDTH (e.g. 1x24)") from None
    return layers, width


def select_runs(folder: StudyFolder, selection: RunSelection = RunSelection()) -> list[ChosenRun]:
    """The finished runs of the study in ``folder`` that ``selection`` chooses, in increasing N."""
    done = _finished(folder)
    if selection.runs == ("all",):
        picks = [(row, "every finished run (--runs all)") for row in done]
    elif selection.runs:
        picks = []
        for wanted in selection.runs:
            match = [row for row in done if row["id"].startswith(wanted)]
            if len(match) != 1:
                known = ", ".join(row["id"] for row in done)
                raise ConfigError(f"--runs {wanted}: {'no' if not match else 'more than one'} finished run of "
                                  f"{folder.root} has that id (finished: {known})")
            picks.append((match[0], "named with --runs"))
    elif selection.sizes:
        picks = []
        for text in selection.sizes:
            layers, width = _shape(text)
            match = [row for row in done if (row["layers"], row["width"]) == (layers, width)]
            if not match:
                known = ", ".join(sorted({f"{row['layers']}x{row['width']}" for row in done}))
                raise ConfigError(f"--sizes {text}: no finished run of {folder.root} has that shape (finished: "
                                  f"{known})")
            picks += [(row, "named with --sizes") for row in match]
    else:
        picks = compute_optimal(done)
    unique = {row["id"]: (row, reason) for row, reason in picks}
    chosen = sorted(unique.values(), key=lambda pick: (float(pick[0]["params"]), float(pick[0]["compute"])))
    shapes = [(row["layers"], row["width"]) for row, _ in chosen]
    out = []
    for row, reason in chosen:
        paths = folder.run(row["id"])
        job = read_json(paths.job, "the run's job")
        label = f"L{row['layers']} d{row['width']}"
        if shapes.count((row["layers"], row["width"])) > 1:
            label += f" C={float(row['budget_flops']):.2g}"
        out.append(ChosenRun(id=row["id"], label=label, layers=int(row["layers"]), width=int(row["width"]),
                             params=int(row["params"]), compute=float(row["compute"]),
                             budget=float(row["budget_flops"]), run_dir=str(paths.root),
                             data=str(job["train"]["data"]), reason=reason))
    return out
