"""Runs tables: reading CSV/Parquet, the compute convention, refusals naming file, column and row."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from motionscale.errors import SchemaError
from motionscale.scaling.table import (
    COMPUTE_FROM_6ND,
    COMPUTE_FROM_FORWARD,
    read_runs,
    training_compute,
    write_runs_csv,
)


def _csv(tmp_path, text, name="runs.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_and_parquet_read_the_same(tmp_path):
    cols = {"params": [1e6, 2e6], "examples": [3e7, 4e7], "loss": [2.5, 2.25], "band": ["a", "b"]}
    write_runs_csv(tmp_path / "r.csv", cols)
    pq.write_table(pa.table(cols), tmp_path / "r.parquet")
    for name in ("r.csv", "r.parquet"):
        table = read_runs(tmp_path / name)
        np.testing.assert_array_equal(table.numeric("params"), [1e6, 2e6])
        assert table.labels("band").tolist() == ["a", "b"]


def test_compute_conventions(tmp_path):
    six = read_runs(_csv(tmp_path, "params,examples,loss\n10,100,1\n"))
    c, rule = training_compute(six)
    assert c.tolist() == [6000.0] and rule == COMPUTE_FROM_6ND
    fwd = read_runs(_csv(tmp_path, "params,examples,forward_flops,loss\n10,100,7,1\n", "f.csv"))
    c, rule = training_compute(fwd)
    assert c.tolist() == [2100.0] and rule == COMPUTE_FROM_FORWARD
    given = read_runs(_csv(tmp_path, "params,examples,compute,loss\n10,100,5,1\n", "g.csv"))
    assert training_compute(given)[0].tolist() == [5.0]


@pytest.mark.parametrize(
    "cell, reason",
    [("-1", "must be > 0"), ("0", "must be > 0"), ("nan", "not finite"), ("", "empty cell"),
     ("abc", "not a number"), ("inf", "not finite")],
)
def test_bad_cells_name_file_column_and_row(tmp_path, cell, reason):
    path = _csv(tmp_path, f"params,examples,loss\n1e6,1e7,2.0\n2e6,1e7,{cell}\n")
    with pytest.raises(SchemaError) as err:
        read_runs(path).numeric("loss")
    message = str(err.value)
    assert str(path) in message and "column 'loss'" in message and "row 2 (line 3)" in message
    assert reason in message


def test_missing_column_and_parquet_null(tmp_path):
    path = _csv(tmp_path, "params,loss\n1,2\n")
    with pytest.raises(SchemaError, match="missing column 'examples'"):
        training_compute(read_runs(path))
    pq.write_table(pa.table({"params": [1.0, None], "examples": [1.0, 2.0], "loss": [1.0, 1.0]}),
                   tmp_path / "n.parquet")
    with pytest.raises(SchemaError, match="column 'params', row 2: empty cell"):
        read_runs(tmp_path / "n.parquet").numeric("params")


def test_ragged_csv_and_unknown_format(tmp_path):
    with pytest.raises(SchemaError, match="line 3 has 2 cells"):
        read_runs(_csv(tmp_path, "params,examples,loss\n1,2,3\n1,2\n"))
    with pytest.raises(SchemaError, match="unsupported table format"):
        read_runs(_csv(tmp_path, "x", "runs.txt"))
