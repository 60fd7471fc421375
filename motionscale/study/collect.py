"""``study collect``: the runs table of a study folder, one row per planned run, as CSV and Parquet.

Columns: the run's ``id``, ``status`` (done / failed / partial / pending) and ``error``; its
config (``layers``, ``width``, ``seed``, ``precision``, ``batch``, ``steps``, ``warmup_steps``,
``widening``); ``params`` N, ``examples`` D, ``unique_examples``, ``epochs``, ``compute`` C (the
Appendix A count the trainer spent), ``forward_flops`` per example, ``band`` (the budget);
``miles_demonstrated`` / ``miles_observed`` (the modeled targets' miles seen in training, the AV's and
everyone else's); ``loss`` (final validation loss) and ``loss_<group>`` per agent group; ``train_loss``; open-loop
``min_ade``, ``min_fde``, ``wade`` (all agents) and ``min_ade_<group>`` / ``wade_<group>``
where evaluated, with the ``score_temperature`` their mode probabilities were scored with (1: the
plain shares; wADE depends on it, minADE and minFDE do not); ``wall_time_s`` (training) and
``eval_wall_s``. Cells a run lacks are empty.
"""

from __future__ import annotations

from motionscale.data.scene import AGENT_GROUPS
from motionscale.io import atomic_write
from motionscale.scaling.table import write_runs_csv
from motionscale.study.folder import StudyFolder, read_record

SUMMARY_COLUMNS = {
    "params": "params", "examples": "examples_seen", "unique_examples": "unique_train_examples", "epochs": "epochs",
    "compute": "flops_spent", "forward_flops": "forward_flops_per_example", "steps": "steps",
    "warmup_steps": "warmup_steps", "loss": "val_loss", **{f"loss_{g}": f"val_loss_{g}" for g in AGENT_GROUPS},
    "train_loss": "train_loss", "wall_time_s": "wall_time_s", "examples_per_s": "examples_per_s",
    "miles_demonstrated": "miles_demonstrated_seen", "miles_observed": "miles_observed_seen",
}
"""Runs-table column -> ``summary.json`` field."""

OPEN_LOOP = ("min_ade", "min_fde", "wade")


def _open_loop(evaluation: dict) -> dict:
    out = {"score_temperature": evaluation["settings"].get("score_temperature")}
    groups = evaluation["metrics"]["displacement"]
    for metric in OPEN_LOOP:
        out[metric] = groups["all"].get(metric)
        for g in AGENT_GROUPS:
            if g in groups:
                out[f"{metric}_{g}"] = groups[g].get(metric)
    return out


def study_rows(folder: StudyFolder) -> list[dict]:
    """One dict per planned run of the study (the folder's ``plan.json``)."""
    rows = []
    for run in folder.plan():
        paths = folder.run(run.id)
        job = read_record(paths.job, {})
        row = {"id": run.id, "status": folder.run_state(run), "error": "", "band": run.budget_flops,
               "budget_flops": run.budget_flops, "layers": run.layers, "width": run.width, "seed": run.seed,
               "batch": run.train["batch"], "widening": run.widening,
               "precision": job.get("train", {}).get("precision", ""), "params": run.params,
               "examples": run.examples, "forward_flops": run.forward_flops_per_example,
               "compute": run.examples * run.train_flops_per_example, "steps": run.steps,
               "warmup_steps": run.warmup_steps, "run_dir": str(paths.root)}
        error = read_record(paths.error, None)
        if error:
            row["error"] = error["error"]
        summary = read_record(paths.summary, None)
        if summary:
            row.update({col: summary.get(key) for col, key in SUMMARY_COLUMNS.items()})
        evaluation = read_record(paths.evaluation, None)
        if evaluation:
            row.update(_open_loop(evaluation))
            row["eval_wall_s"] = float(paths.evaluation_wall.read_text()) if paths.evaluation_wall.exists() else None
        rows.append(row)
    return rows


def _columns(rows: list[dict]) -> dict[str, list]:
    names: dict[str, None] = {}
    for row in rows:
        names.update(dict.fromkeys(row))
    return {name: [row.get(name) for row in rows] for name in names}


def collect_study(folder: StudyFolder) -> dict:
    """Write ``runs.csv`` and ``runs.parquet`` in the study folder; returns their paths and counts."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = study_rows(folder)
    columns = _columns(rows)
    csv_columns = {k: ["" if v is None else v for v in values] for k, values in columns.items()}
    write_runs_csv(folder.runs_csv, csv_columns)
    table = pa.Table.from_pydict({k: _arrow(values) for k, values in columns.items()})
    with atomic_write(folder.runs_parquet, "wb") as handle:
        pq.write_table(table, handle)
    return {"csv": str(folder.runs_csv), "parquet": str(folder.runs_parquet), "rows": len(rows)}


def _arrow(values: list):
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        kind = pa.int64() if all(isinstance(v, int) for v in present) else pa.float64()
        return pa.array([None if v is None else (float(v) if kind == pa.float64() else v) for v in values], kind)
    return pa.array([None if v is None else str(v) for v in values], pa.string())
