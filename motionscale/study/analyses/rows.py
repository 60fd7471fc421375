"""An analysis' table as CSV: rows of column -> value written with
:func:`~motionscale.scaling.table.write_runs_csv` (so ``motionscale fit`` reads it as any runs
table), and read back as dicts for its report section."""

from __future__ import annotations

from pathlib import Path


def write_rows(path: Path, rows: list[dict]) -> None:
    """``rows`` as a CSV (atomically): the columns in the order they first appear, empty cells
    for missing values."""
    from motionscale.scaling.table import write_runs_csv

    names = list(dict.fromkeys(key for row in rows for key in row))
    write_runs_csv(path, {name: ["" if row.get(name) is None else row[name] for row in rows] for name in names})


def read_rows(path: Path) -> list[dict]:
    """The rows of a table written by :func:`write_rows` as dicts of column -> raw value; empty
    when the file does not exist."""
    from motionscale.scaling.table import read_runs

    if not Path(path).exists():
        return []
    table = read_runs(path)
    return [{name: table.raw[name][i] for name in table.raw} for i in range(len(table))]
