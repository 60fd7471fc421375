"""``motionscale fit ...``: JSON keys, readable output, plots, refusals."""

import argparse
import json

import numpy as np
import pytest

from motionscale.errors import SchemaError
from motionscale.scaling.commands import register
from motionscale.scaling.synthetic import ChinchillaLaw, isoflop_runs, random_runs
from motionscale.scaling.table import write_runs_csv

LAW = ChinchillaLaw()


def _run(argv, capsys):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(argv)
    assert args.func(args) == 0
    return capsys.readouterr().out


@pytest.fixture(scope="module")
def runs_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("runs") / "runs.csv"
    write_runs_csv(path, isoflop_runs(LAW, np.geomspace(1e14, 1e18, 5), rng=np.random.default_rng(2)))
    return path


def test_isoflop_json_keys_and_plots(runs_csv, tmp_path, capsys):
    out = json.loads(_run(["fit", "isoflop", str(runs_csv), "--json", "--plots", str(tmp_path)], capsys))
    assert len(out["bands"]) == 5
    for band in out["bands"]:
        assert {"compute", "x_opt", "x_opt_sigma_ln", "loss_opt", "loss_opt_sigma", "flags"} <= set(band)
    assert {"exponent", "exponent_sigma", "prefactor"} <= set(out["power_law"])
    assert abs(out["power_law"]["exponent"] - LAW.n_opt_exponent) < 3 * out["power_law"]["exponent_sigma"]
    assert {"with_constant", "without_constant"} <= set(out["loss_vs_compute"])
    assert out["compute_convention"] == "compute column"
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["bands_params.png", "loss_curves.png", "optimal_loss.png", "optimal_params.png"]
    assert all((tmp_path / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)


def test_isoflop_text_output_for_examples(runs_csv, capsys):
    text = _run(["fit", "isoflop", str(runs_csv), "--x", "examples"], capsys)
    assert "examples_opt = " in text and "preferred (AIC)" in text


def test_isoflop_derives_compute_and_says_so(tmp_path, capsys):
    cols = isoflop_runs(LAW, np.geomspace(1e14, 1e18, 4), rng=np.random.default_rng(4))
    del cols["compute"], cols["band"]
    path = tmp_path / "runs.csv"
    write_runs_csv(path, cols)
    out = json.loads(_run(["fit", "isoflop", str(path), "--json"], capsys))
    assert out["compute_convention"].startswith("C ~= 6 * params * examples")
    assert len(out["bands"]) == 4  # grouped by the compute tolerance


def test_parametric_json_keys(tmp_path, capsys):
    path = tmp_path / "runs.parquet"
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table(random_runs(LAW, 40, rng=np.random.default_rng(0))), path)
    out = json.loads(_run(["fit", "parametric", str(path), "--json"], capsys))
    assert {"E", "A", "B", "alpha", "beta", "n_opt_exponent", "d_opt_exponent"} <= set(out)
    assert out["converged"] is True
    assert out["n_opt_exponent"] == pytest.approx(out["beta"] / (out["alpha"] + out["beta"]))
    assert "alpha =" in _run(["fit", "parametric", str(path)], capsys)


def test_isoloss_and_crossover_cli(tmp_path, capsys):
    miles = np.geomspace(1e3, 1e6, 8)
    write_runs_csv(tmp_path / "a.csv", {"miles": miles, "loss": 1 + 5 * (miles / 1e3) ** -0.3})
    write_runs_csv(tmp_path / "b.csv", {"miles": miles, "loss": 1 + 5 * (3 * miles / 1e3) ** -0.3})
    out = json.loads(_run(["fit", "isoloss", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"),
                           "--x", "miles", "--json", "--plots", str(tmp_path)], capsys))
    assert all(row["ratio"] == pytest.approx(1 / 3, rel=1e-5) for row in out["levels"])
    assert (tmp_path / "isoloss.png").is_file()
    x = np.geomspace(1e9, 1e12, 6)
    write_runs_csv(tmp_path / "inf.csv", {
        "model": ["S"] * 6 + ["L"] * 6,
        "inference_flops": np.concatenate([x, 10 * x]),
        "min_ade": np.concatenate([1 + (x / 1e9) ** -0.5, 0.6 + 4 * (10 * x / 1e9) ** -0.5]),
    })
    out = json.loads(_run(["fit", "crossover", str(tmp_path / "inf.csv"), "--metric", "min_ade",
                           "--json", "--plots", str(tmp_path)], capsys))
    assert len(out["crossovers"]) == 1 and out["crossovers"][0]["better_after"] == "L"
    assert "better beyond" in _run(["fit", "crossover", str(tmp_path / "inf.csv"), "--metric",
                                    "min_ade"], capsys)


def test_bad_table_is_refused_with_column_and_row(tmp_path, capsys):
    path = tmp_path / "bad.csv"
    path.write_text("params,examples,compute,loss\n1e6,1e7,6e13,3.0\n2e6,1e7,6e13,nan\n")
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["fit", "isoflop", str(path)])
    with pytest.raises(SchemaError, match=r"column 'loss', row 2 \(line 3\): 'nan' is not finite"):
        args.func(args)


def test_parametric_refuses_too_few_runs_and_curves_plot(runs_csv, tmp_path, capsys):
    small = tmp_path / "small.csv"
    write_runs_csv(small, random_runs(LAW, 5, rng=np.random.default_rng(0)))
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["fit", "parametric", str(small)])
    with pytest.raises(SchemaError, match="5 runs; the parametric fit needs at least 6"):
        args.func(args)
    steps = np.geomspace(1e12, 1e14, 20)
    curves = tmp_path / "curves.csv"
    write_runs_csv(curves, {"run": ["r1"] * 20 + ["r2"] * 20,
                            "compute": np.concatenate([steps, 2 * steps]),
                            "loss": np.concatenate([3 + 1e3 / steps**0.2, 2.9 + 1e3 / steps**0.2])})
    text = _run(["fit", "isoflop", str(runs_csv), "--curves", str(curves), "--plots",
                 str(tmp_path / "p")], capsys)
    assert "loss_curves.png" in text and (tmp_path / "p" / "loss_curves.png").stat().st_size > 0
