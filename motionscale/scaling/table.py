"""Runs tables: one row per training run, read from CSV or Parquet and validated column by column.

Columns the analyses use (any other column is kept and may be named as a metric):

- ``params``: non-embedding parameters N; ``examples``: training examples seen D;
- ``compute``: training FLOPs C. When absent it is derived (see :func:`training_compute`);
- ``loss`` (or any metric column such as ``min_ade``, ``wade``, ``loss_av``);
- ``band``: optional compute-budget label used to group iso-FLOP bands;
- ``model``, ``inference_flops``: for inference-compute crossovers.

Values are validated only when a column is asked for, so a table may carry unrelated columns with
gaps. Every refusal is a :class:`~motionscale.errors.SchemaError` naming the file, the column and
the 1-based data row (the header is not counted; in a CSV file row k is on line k + 1).
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionscale.errors import SchemaError

# The project's convention (docs/scaling.md, Compute convention): training compute = 3 x forward FLOPs per example x examples.
COMPUTE_FROM_COLUMN = "compute column"
COMPUTE_FROM_FORWARD = "C = 3 * forward_flops * examples (3 x forward FLOPs per example x examples seen)"
COMPUTE_FROM_TOKENS = (
    "C ~= 6 * params * tokens_per_example * examples (2N FLOPs per token forward, x3 for training): "
    "an approximation that omits attention products, whose share of the forward FLOPs varies with size"
)
COMPUTE_FROM_6ND = (
    "C ~= 6 * params * examples (no compute, forward_flops or tokens_per_example column): "
    "a per-token rule applied per example; forward FLOPs / 2N vary several-fold across model sizes "
    "(attention products and E), so fitted exponents and prefactors can both be off"
)
APPROXIMATE_COMPUTE_RULES = (COMPUTE_FROM_TOKENS, COMPUTE_FROM_6ND)
"""Rules that are not the Appendix A count: the fit commands warn when they are used."""


@dataclass(frozen=True)
class RunsTable:
    """A table of runs as read from ``path``: raw cell values per column, in file order."""

    path: str
    raw: dict[str, list]

    def __len__(self) -> int:
        return len(next(iter(self.raw.values()))) if self.raw else 0

    @property
    def columns(self) -> list[str]:
        """Column names in file order."""
        return list(self.raw)

    def has(self, name: str) -> bool:
        """Whether the table has a column ``name``."""
        return name in self.raw

    def _cells(self, name: str) -> list:
        if name not in self.raw:
            raise SchemaError(
                f"missing column {name!r} (columns: {', '.join(self.raw) or 'none'})", path=self.path
            )
        if len(self) == 0:
            raise SchemaError("the table has no rows", path=self.path)
        return self.raw[name]

    def _where(self, name: str, row: int) -> str:
        line = f" (line {row + 1})" if self.path.lower().endswith(".csv") else ""
        return f"column {name!r}, row {row}{line}"

    def numeric(self, name: str, *, positive: bool = True) -> np.ndarray:
        """Column ``name`` as float64; every cell must be a finite number (and > 0 if ``positive``)."""
        out = np.empty(len(self), dtype=np.float64)
        for i, cell in enumerate(self._cells(name)):
            row = i + 1
            if cell is None or (isinstance(cell, str) and not cell.strip()):
                raise SchemaError(f"{self._where(name, row)}: empty cell", path=self.path)
            try:
                value = float(cell)
            except (TypeError, ValueError):
                raise SchemaError(
                    f"{self._where(name, row)}: {cell!r} is not a number", path=self.path
                ) from None
            if not math.isfinite(value):
                raise SchemaError(f"{self._where(name, row)}: {cell!r} is not finite", path=self.path)
            if positive and value <= 0:
                raise SchemaError(
                    f"{self._where(name, row)}: {value!r} must be > 0", path=self.path
                )
            out[i] = value
        return out

    def labels(self, name: str) -> np.ndarray:
        """Column ``name`` as strings (numbers are formatted as written); empty cells are refused."""
        out = []
        for i, cell in enumerate(self._cells(name)):
            text = "" if cell is None else str(cell).strip()
            if not text or text.lower() == "nan":
                raise SchemaError(f"{self._where(name, i + 1)}: empty label", path=self.path)
            out.append(text)
        return np.asarray(out, dtype=object)


def read_runs(path: str | os.PathLike) -> RunsTable:
    """Read a runs table from a ``.csv`` (header row, comma separated) or ``.parquet`` file.
    A row equal to an earlier one in every cell is refused (:func:`refuse_repeated_rows`)."""
    path = Path(path)
    if not path.is_file():
        raise SchemaError("no such file", path=path)
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(path)
        except Exception as exc:  # pyarrow raises several unrelated types for a bad file
            raise SchemaError(f"not a readable Parquet file: {exc}", path=path) from None
        return refuse_repeated_rows(RunsTable(str(path), table.to_pydict()))
    if suffix == ".csv":
        try:
            return refuse_repeated_rows(_read_csv(path))
        except UnicodeDecodeError:
            raise SchemaError(_decode_problem(path.read_bytes()), path=path) from None
        except csv.Error as exc:
            raise SchemaError(f"not a readable CSV file: {exc}", path=path) from None
    raise SchemaError(f"unsupported table format {suffix!r} (use .csv or .parquet)", path=path)


RUN_ID_COLUMNS = ("run", "id")
"""Columns that name a row's run (``fit collect`` writes ``run``, a study's runs.csv ``id``)."""


def refuse_repeated_rows(table: RunsTable) -> RunsTable:
    """``table``, unless a row repeats an earlier one in every cell: a run listed twice would be
    fitted twice and shrink every error bar while keeping the estimate, so it is a
    :class:`~motionscale.errors.SchemaError` naming both rows and the run."""
    first: dict[tuple, int] = {}
    for row, cells in enumerate(zip(*table.raw.values()), start=1):
        earlier = first.setdefault(tuple(map(str, cells)), row)
        if earlier != row:
            ids = [table.raw[name][row - 1] for name in RUN_ID_COLUMNS if table.has(name)]
            run = f" (run {ids[0]!r})" if ids else ""
            lines = f" (lines {earlier + 1} and {row + 1})" if table.path.lower().endswith(".csv") else ""
            raise SchemaError(f"rows {earlier} and {row}{lines} are the same run{run}: a run listed twice would be "
                              "counted twice; list each run once", path=table.path)
    return table


def _decode_problem(data: bytes) -> str:
    """Where ``data`` stops being UTF-8 (the decoder of a text file only knows its chunk)."""
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        return (f"line {line}: not UTF-8 text (byte 0x{data[exc.start]:02x} at byte offset {exc.start}); "
                "save the table as UTF-8")
    return "not UTF-8 text; save the table as UTF-8"


def _read_csv(path: Path) -> RunsTable:
    with open(path, newline="", encoding="utf-8") as handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if not header:
            raise SchemaError("empty CSV file (no header row)", path=path)
        header = [name.strip() for name in header]
        if len(set(header)) != len(header):
            raise SchemaError(f"duplicate column names in header {header}", path=path)
        raw: dict[str, list] = {name: [] for name in header}
        for line, cells in enumerate(reader, start=2):
            if not cells:
                continue
            if len(cells) != len(header):
                raise SchemaError(
                    f"line {line} has {len(cells)} cells, the header has {len(header)}", path=path
                )
            for name, cell in zip(header, cells):
                raw[name].append(cell)
    return RunsTable(str(path), raw)


def training_compute(table: RunsTable) -> tuple[np.ndarray, str]:
    """Training FLOPs per run and the rule used to get them.

    In order of preference: the ``compute`` column; ``3 * forward_flops * examples`` (the project
    convention of docs/scaling.md, with ``forward_flops`` the report's Appendix A FLOPs per example);
    ``6 * params * tokens_per_example * examples``; and, last, ``6 * params * examples``, which
    treats an example as one token. The last two are approximations
    (:data:`APPROXIMATE_COMPUTE_RULES`): the ratio of forward FLOPs to 2N changes with the model
    size, so they can move exponents as well as prefactors. Runs collected by
    :func:`collect_runs` carry the Appendix A count in ``compute``.
    """
    if table.has("compute"):
        return table.numeric("compute"), COMPUTE_FROM_COLUMN
    examples = table.numeric("examples")
    if table.has("forward_flops"):
        return 3.0 * table.numeric("forward_flops") * examples, COMPUTE_FROM_FORWARD
    params = table.numeric("params")
    if table.has("tokens_per_example"):
        return 6.0 * params * table.numeric("tokens_per_example") * examples, COMPUTE_FROM_TOKENS
    return 6.0 * params * examples, COMPUTE_FROM_6ND


def write_runs_csv(path: str | os.PathLike, columns: dict[str, np.ndarray | list]) -> None:
    """Write columns of equal length as a runs CSV (atomically); floats keep full precision."""
    from motionscale.io import atomic_write

    names = list(columns)
    lengths = {len(columns[name]) for name in names}
    if len(lengths) != 1:
        raise ValueError(f"columns have different lengths: {sorted(lengths)}")
    with atomic_write(path, "w") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(names)
        for row in zip(*(columns[name] for name in names)):
            writer.writerow([repr(float(v)) if isinstance(v, (float, np.floating)) else v for v in row])


RUN_COLUMNS = {
    "params": "params", "examples": "examples_seen", "compute": "flops_spent",
    "forward_flops": "forward_flops_per_example", "band": "budget_flops", "loss": "val_loss",
    "loss_av": "val_loss_av", "loss_vehicle": "val_loss_vehicle", "loss_pedestrian": "val_loss_pedestrian",
    "loss_cyclist": "val_loss_cyclist", "unique_examples": "unique_train_examples", "epochs": "epochs",
    "layers": "layers", "width": "width", "batch": "batch", "steps": "steps", "warmup_steps": "warmup_steps",
    "scene_tokens": "scene_tokens",
    "miles_demonstrated": "miles_demonstrated_seen", "miles_observed": "miles_observed_seen",
}
"""Runs-table column -> ``summary.json`` field, as :func:`collect_runs` fills them."""


def collect_runs(run_dirs: list[str | os.PathLike]) -> dict[str, list]:
    """A runs table (columns of :data:`RUN_COLUMNS` plus ``run``) from finished run directories:
    compute is each run's Appendix A count, ``band`` its budget. A directory without a readable
    ``summary.json``, a summary without a column's field, or a directory given twice (under any
    spelling: a run counted twice shrinks every error bar) is refused by name."""
    import json

    columns: dict[str, list] = {"run": [], **{name: [] for name in RUN_COLUMNS}}
    given: dict[Path, str] = {}
    for run in run_dirs:
        resolved = Path(run).resolve()
        if resolved in given:
            raise SchemaError(f"run directory given twice ({given[resolved]} and {run}); list each run once", path=run)
        given[resolved] = str(run)
        path = Path(run) / "summary.json"
        try:
            summary = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise SchemaError(f"not a finished run (no readable summary.json: {exc})", path=path) from None
        columns["run"].append(str(run))
        for name, key in RUN_COLUMNS.items():
            if key not in summary:
                raise SchemaError(f"summary has no {key!r} (made by an older motionscale?)", path=path, field=key)
            columns[name].append(summary[key])
    return columns
