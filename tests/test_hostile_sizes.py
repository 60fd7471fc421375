"""Sizes are checked before they are allocated (issue 29): a length, a track count, a model shape,
a rollout count or a setting that claims more than is there is one line naming the file, record
or field, exit 2 — never a MemoryError, a traceback or the kernel's OOM killer.

Cases whose unchecked code would really allocate what they claim run in a child process whose
address space is capped (:func:`run_capped`), so the old behaviour fails there instead of
exhausting the machine.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import resource
import struct
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from motionscale.cli import main
from motionscale.data.tfrecord import masked_crc32c
from motionscale.errors import ConfigError
from motionscale.model import accounting
from motionscale.model.config import ModalitySpec, ModelConfig

DATA = Path(__file__).parent / "data"
WOMD = DATA / "womd" / "motion_data_one_scenario.tfrecord"
CAP_BYTES = 4 * 2**30


def run_capped(*args: str) -> subprocess.CompletedProcess:
    """``motionscale ARGS`` in a child process limited to :data:`CAP_BYTES` of address space."""
    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (CAP_BYTES, CAP_BYTES))

    code = "import sys; from motionscale.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                          preexec_fn=cap, timeout=300)


def one_line_error(text: str) -> str:
    """The single error line of a refused command's stderr."""
    lines = text.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("motionscale: error: "), text
    return lines[0]


def refused(capsys, *args) -> str:
    """Run ``motionscale ARGS`` in-process; it must exit 2 with one error line, which is returned."""
    assert main([str(a) for a in args]) == 2
    return one_line_error(capsys.readouterr().err)


# --------------------------------------------------------------------------- TFRecord frames

CLAIMED = 2**60


def hostile_file(path: Path, compression: str | None, claimed: int = CLAIMED) -> Path:
    """A real Scenario record, then a frame whose length field (its CRC valid) claims ``claimed``
    bytes where 64 follow."""
    header = struct.pack("<Q", claimed)
    content = WOMD.read_bytes() + header + struct.pack("<I", masked_crc32c(header)) + b"\0" * 64
    path.write_bytes(gzip.compress(content) if compression == "gzip" else content)
    return path


@pytest.mark.parametrize("compression", [None, "gzip"])
@pytest.mark.parametrize("command", [["data", "inspect"], ["tokens", "check"]])
def test_a_frame_claiming_more_than_the_file_is_a_truncated_record(tmp_path, capsys, compression, command):
    path = hostile_file(tmp_path / "hostile.tfrecord", compression)
    line = refused(capsys, *command, path)
    assert str(path) in line and "record 1" in line and f"claims {CLAIMED} bytes" in line


@pytest.mark.parametrize("compression", [None, "gzip"])
@pytest.mark.parametrize("command", [["data", "inspect"], ["tokens", "check"]])
def test_skip_corrupt_skips_the_frame_with_its_reason(tmp_path, capsys, compression, command):
    path = hostile_file(tmp_path / "hostile.tfrecord", compression)
    assert main([*command, str(path), "--skip-corrupt"]) == 0
    err = capsys.readouterr().err
    assert "skipped 1 corrupt record(s)" in err and f"claims {CLAIMED} bytes" in err


def test_a_gzip_frame_is_read_in_bounded_pieces(tmp_path, capsys):
    # 256 MB claimed in a stream of 64 bytes: what is allocated stays far below the claim.
    path = hostile_file(tmp_path / "hostile.tfrecord.gz", "gzip", claimed=2**28)
    tracemalloc.start()
    try:
        code = main(["data", "inspect", str(path)])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert code == 2 and "claims 268435456 bytes" in one_line_error(capsys.readouterr().err)
    assert peak < 64 * 2**20


# --------------------------------------------------------------------------- AV2 parquet


def test_av2_tracks_times_steps_are_checked_before_the_state_is_allocated(tmp_path):
    # 2001 rows claiming 2000 tracks x 100000 steps: 14 GB of state if allocated.
    tracks = 2000
    ids = [str(i) for i in range(tracks)] + ["0"]
    rows = len(ids)
    table = pa.table({
        "observed": [True] * tracks + [False], "track_id": ids, "object_type": ["vehicle"] * rows,
        "object_category": [1] * rows, "timestep": [0] * tracks + [99_999],
        **{name: [0.0] * rows for name in ("position_x", "position_y", "heading", "velocity_x", "velocity_y")},
    })
    path = tmp_path / "scenario_hostile.parquet"
    pq.write_table(table, path)
    done = run_capped("data", "inspect", path)
    line = one_line_error(done.stderr)
    assert done.returncode == 2
    assert str(path) in line and "2000 tracks x 100000 steps" in line and "field 'timestep'" in line


# --------------------------------------------------------------------------- model shapes

SMALL_CONFIGS = [
    ModelConfig(layers=1, width=16),
    ModelConfig(layers=2, width=64, heads=2),
    ModelConfig(layers=2, width=32, latent_queries=16),
    ModelConfig(layers=2, width=32, scene_encoding="per_step"),
    ModelConfig(layers=3, width=48, heads=3, global_tokens=0, vocab_size=33, num_steps=5, num_agents=3),
    ModelConfig(layers=1, width=16, num_agents=4,
                modalities={"agents": ModalitySpec(15, 8, 11, scales=(1.0,) * 15),
                            "roadgraph": ModalitySpec(30, 20)}),
]


@pytest.mark.parametrize("cfg", SMALL_CONFIGS)
def test_parameters_counted_from_the_config_equal_a_built_model(cfg):
    from motionscale.model.motionlm import MotionLM

    assert accounting.parameter_counts(cfg) == accounting.count_parameters(MotionLM(cfg))


def test_model_info_counts_a_large_size_without_building_it():
    done = run_capped("model", "info", "--layers", 40, "--width", 2048, "--json")
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    cfg = ModelConfig(layers=40, width=2048)
    assert info["params_total"] == accounting.parameter_counts(cfg)["total"]
    assert info["params_counted_non_embedding"] == info["params_formula"] == 28 * 40 * 2048**2
    assert info["forward_flops_measured"] == pytest.approx(info["forward_flops_formula"], rel=1e-3)


@pytest.mark.parametrize("args, field", [(["--layers", 2, "--width", 65536], "model.width"),
                                         (["--layers", 100000, "--width", 64], "model.layers")])
def test_absurd_model_sizes_are_refused(args, field):
    done = run_capped("model", "info", *args)
    assert done.returncode == 2 and field in one_line_error(done.stderr)


@pytest.mark.parametrize("args, field", [
    (["--layers", 2, "--width", 100, "--heads", 3], "model.heads"),
    (["--layers", 0, "--width", 64], "model.layers"),
    (["--layers", 2, "--width", -64], "model.width"),
    (["--layers", 2, "--width", 64, "--agents", 0, "--decoder-tokens", 8], "--agents"),
    (["--layers", 2, "--width", 64, "--scene-tokens", 10**8], "scene tokens"),
])
def test_invalid_model_shapes_are_one_line_errors(capsys, args, field):
    assert field in refused(capsys, "model", "info", "--no-measure", *args)


def test_the_memory_estimate_refuses_what_is_not_available(monkeypatch):
    cfg = ModelConfig(layers=1, width=16)
    estimate = accounting.memory_estimate(cfg, 4, training=True)
    weights = 4 * accounting.parameter_counts(cfg)["total"]
    assert (estimate.weights, estimate.gradients, estimate.optimizer) == (weights, weights, 2 * weights)
    assert accounting.memory_estimate(cfg, 8, training=True).activations == 2 * estimate.activations
    assert accounting.memory_estimate(cfg, 4, training=False).total == 2 * weights
    assert accounting.available_memory() > 0
    monkeypatch.setattr(accounting, "available_memory", lambda device="cpu": estimate.total - 1)
    with pytest.raises(ConfigError, match="needs an estimated .* available on cpu"):
        accounting.check_memory(cfg, batch=4, training=True)
    assert accounting.check_memory(cfg, batch=2, training=True).total < estimate.total


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    """Shards of the two real WOMD samples: one training and one validation example."""
    out = tmp_path_factory.mktemp("hostile") / "shards"
    assert main(["data", "prepare", str(WOMD), str(DATA / "womd" / "womd_scenario_input.tfrecord"), "--preset",
                 "womd", "--out", str(out), "--val-fraction", "0.95", "--no-progress"]) == 0
    return out


TRAIN = ["--layers", 1, "--width", 16, "--batch", 1, "--budget-flops", 1e12, "--max-steps", 1, "--threads", 1,
         "--quiet"]


def test_train_refuses_a_model_that_does_not_fit_before_building_it(shards, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(accounting, "available_memory", lambda device="cpu": 2**20)
    line = refused(capsys, "train", "--data", shards, "--out", tmp_path / "run", *TRAIN)
    assert "train: a model of 1 layers x width 16 needs an estimated" in line and "AdamW state" in line
    assert "available on cpu" in line and not (tmp_path / "run" / "config.json").exists()


def test_train_refuses_an_absurd_width(shards, tmp_path):
    # A budget that plans steps of that width, so only the width can refuse it.
    done = run_capped("train", "--data", shards, "--out", tmp_path / "run", *TRAIN, "--width", 65536,
                      "--budget-flops", 1e18)
    assert done.returncode == 2 and "model.width 65536" in one_line_error(done.stderr)


def fake_run(folder: Path, cfg: ModelConfig) -> Path:
    """A run folder holding only the config.json of a model of ``cfg`` (no checkpoint)."""
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"model": dataclasses.asdict(cfg)}))
    return folder


def test_evaluate_refuses_a_model_that_does_not_fit_before_loading_it(tmp_path, capsys, monkeypatch):
    run = fake_run(tmp_path / "run", ModelConfig(layers=1, width=16))
    monkeypatch.setattr(accounting, "available_memory", lambda device="cpu": 2**20)
    line = refused(capsys, "evaluate", "--checkpoint", run, "--data", tmp_path, "--device", "cpu")
    assert f"evaluate --checkpoint {run}" in line and "needs an estimated" in line and "memory budget 1 GiB" in line


# --------------------------------------------------------------------------- aggregation at any R

def test_aggregation_at_large_r_stays_within_the_budget():
    from motionscale.predict.aggregate import AggregationConfig, aggregate

    # R = 6000: the R x R distance buffers alone would take 450 MB.
    rollouts = np.random.default_rng(0).normal(0, 10, (1, 6000, 1, 2, 2)).astype(np.float32)
    tracemalloc.start()
    try:
        modes = aggregate(rollouts, None, 6, aggregation=AggregationConfig(memory_mb=16))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 32 * 2**20
    assert modes.probabilities.shape == (1, 1, 6)


PICKS_BEFORE = {  # _nms_picks of the fixed inputs below, as the code computed them before chunking
    (2, 40, 3): [[0, 18, 4, 22, 1, 32], [15, 30, 3, 34, 7, 36]],  # batched
    (2, 1600, 2): [[1325, 688, 720, 694, 1348, 151], [1166, 1572, 236, 479, 86, 1180]],  # incremental
}


@pytest.mark.parametrize("shape", list(PICKS_BEFORE))
@pytest.mark.parametrize("memory_mb", [0.05, 1, 1024])
def test_nms_picks_are_unchanged_at_any_budget(shape, memory_mb):
    from motionscale.predict.aggregate import _nms_picks

    endpoints = np.random.default_rng(29).integers(-6, 7, (*shape, 2)).astype(np.float32)
    assert _nms_picks(endpoints, 2.3, 6, memory_mb * 2**20).tolist() == PICKS_BEFORE[shape]


@pytest.mark.parametrize("kind", ["marginal", "joint"])
def test_modes_are_bit_identical_whatever_the_budget(kind):
    from motionscale.predict.aggregate import AggregationConfig, aggregate

    rng = np.random.default_rng(7)
    ends = rng.normal(0, 4, (3, 700, 2, 1, 2))
    rollouts = (ends * np.linspace(0, 1, 3)[None, None, None, :, None] + 1000.0).astype(np.float32)
    valid = np.array([[True, False], [True, True], [True, True]])
    big, small = (aggregate(rollouts, valid, 6, aggregation=AggregationConfig(kind=kind, memory_mb=mb))
                  for mb in (1024, 0.05))
    for name in ("trajectories", "probabilities", "valid"):
        assert np.array_equal(getattr(big, name), getattr(small, name)), name


def test_rollouts_without_a_bounded_aggregation_are_refused_before_sampling(tmp_path, capsys):
    run = fake_run(tmp_path / "run", ModelConfig(layers=1, width=16))
    line = refused(capsys, "evaluate", "--checkpoint", run, "--data", tmp_path, "--rollouts", 10**8,
                   "--memory-mb", 1)
    assert "R = 100000000 rollouts" in line and "memory budget of 1 MB" in line


# --------------------------------------------------------------------------- NaN and absurd settings

def test_show_refuses_a_radius_beyond_any_map(tmp_path, capsys):
    line = refused(capsys, "data", "show", WOMD, "--out", tmp_path / "view.png", "--radius", 1e308)
    assert "--radius" in line and not (tmp_path / "view.png").exists()


@pytest.mark.parametrize("args, field", [
    (["--segment-seconds", "nan"], "segment_seconds"),
    (["--segment-seconds", "inf"], "segment_seconds"),
    (["--segment-seconds", "1e308"], "segment_seconds"),
    (["--segment-seconds", "-5"], "segment_seconds"),
    (["--set", "curvature=nan"], "lever curvature"),
    (["--set", "curvature=inf"], "lever curvature"),
    (["--set", "parking_occupancy=nan,0.5"], "lever parking_occupancy"),
    (["--set", "parking_occupancy=0.8,0.2"], "parking_occupancy"),
    (["--set", "block_length=80,inf"], "lever block_length"),
])
def test_synth_refuses_nan_and_absurd_settings_by_field(tmp_path, capsys, args, field):
    out = tmp_path / "synth"
    assert field in refused(capsys, "data", "synth", "--out", out, "--scenarios", 1, "--quiet", *args)
    assert not (out / "manifest.json").exists()


@pytest.mark.parametrize("lever", [("curvature", float("nan")), ("parking_occupancy", (float("nan"), 0.5)),
                                   ("parking_occupancy", (0.6, 0.2)), ("via_edges", 1.5), ("uturns", 1),
                                   ("block_length", (80.0,))])
def test_synth_config_refuses_bad_lever_values(lever):
    from motionscale.synth.engine import SynthConfig

    with pytest.raises(ConfigError, match=f"lever {lever[0]}"):
        SynthConfig(scenarios=1, levers=(lever,))
