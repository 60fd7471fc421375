"""Prepared shards: prepare (counts, skips, splits, resume, determinism), reads, config refusal, loader."""

from __future__ import annotations

import argparse
import dataclasses
import json
import mmap
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.data.scene import MapFeatures, MapFeatureType, Scene, Tracks
from motionscale.data.sources import read_scenes, write_scenes
from motionscale.errors import ConfigError, CorruptRecordError, DataError
from motionscale.examples import Example, build_examples, preset
from motionscale.settings import overrides
from motionscale.shards import SPLITS, PrepareSettings, config_hash, open_shards, prepare, prepare_shards, split_of
from motionscale.shards.commands import register_data_commands
from motionscale.shards.loader import ShardLoader, epoch_permutation, rank_batch_positions

from factories import straight_state

# Small context sizes keep building fast; the format does not care about the sizes.
SMALL = dict(max_agents=16, max_roadgraph_segments=32, max_traffic_lights=4)


def tiny_scene(k: int, steps: int = 91, defect: str | None = None, agents: int = 5) -> Scene:
    """Scene ``gen-k``: agents on straight lines from seeded random poses, one lane; ``defect``
    ``no_av`` (AV invalid at the current step) or ``nan`` (a NaN state of a valid agent)."""
    rng = np.random.default_rng(k)
    start = rng.uniform(-30, 30, (agents, 2))
    heading = rng.uniform(-np.pi, np.pi, agents)
    speed = rng.uniform(0, 12, agents)
    state = np.stack([straight_state(steps, 10, start[a], heading[a], speed[a]) for a in range(agents)])
    valid = np.ones((agents, steps), bool)
    if defect == "no_av":
        valid[0, 10] = False
    elif defect == "nan":
        state[1, 20, 0] = np.nan
    tracks = Tracks(state, valid, np.arange(agents) + 100, np.ones(agents, np.int8))
    lane = MapFeatures.from_polylines([1], [MapFeatureType.LANE], [np.array([[-40.0, 0, 0], [40.0, 0, 0]])])
    return Scene(scenario_id=f"gen-{k}", timestamps=np.arange(steps) * 0.1, current_index=10, tracks=tracks,
                 sdc_index=0, tracks_to_predict=np.array([1, 2]), map_features=lane)


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    """Three TFRecord files: 36 good scenes, plus one scene each without a valid AV, with a NaN
    state and too short for the womd preset."""
    root = tmp_path_factory.mktemp("scenes")
    write_scenes(root / "a.tfrecord", [tiny_scene(k) for k in range(12)] + [tiny_scene(90, defect="no_av")])
    write_scenes(root / "b.tfrecord", [tiny_scene(k) for k in range(12, 24)] + [tiny_scene(91, defect="nan")])
    write_scenes(root / "c.tfrecord", [tiny_scene(k) for k in range(24, 36)] + [tiny_scene(92, steps=40)])
    return root


@pytest.fixture(scope="module")
def prepared(generated, tmp_path_factory) -> Path:
    """The generated scenes prepared with small shards (5 examples) and a 25 % validation share."""
    out = tmp_path_factory.mktemp("prepared") / "shards"
    prepare_shards([generated], preset("womd", **SMALL), out, examples_per_shard=5, val_fraction=0.25,
                   progress=False)
    return out


def test_real_samples_prepare_and_read_back_equal_to_built_examples(data_dir, tmp_path):
    sources = [data_dir / "womd", data_dir / "av2"]
    config = preset("womd")
    manifest = prepare_shards(sources, config, tmp_path / "out", examples_per_shard=2, progress=False)
    # 3 WOMD scenes give one example each; the AV2 scene (current step 49 of 110) has no 8 s future.
    assert manifest["counts"]["examples"] == 3 and manifest["counts"]["scenes_read"] == 4
    assert manifest["skipped"] == {"too_few_steps": 1}
    assert manifest["config_hash"] == config_hash(config) and len(manifest["sources"]) == 4
    shards = open_shards(tmp_path / "out")
    assert shards.config == config and len(shards) == 3
    built = {e.scenario_id: e.arrays() for s in read_scenes(sources) for e in build_examples(s, config)
             if isinstance(e, Example)}
    for i in range(len(shards)):
        read = shards.get(i)
        expected = built[str(shards.index["scenario_id"][i])]
        assert list(read) == list(expected)
        for name, array in expected.items():
            assert _mapped(read[name]), name  # a view of the file's pages, not a copy
            assert read[name].dtype == array.dtype and read[name].shape == array.shape, name
            np.testing.assert_array_equal(read[name], array, err_msg=name)


def _mapped(array: np.ndarray) -> bool:
    """Whether ``array`` is a read-only view whose memory is a file mapping."""
    base = array
    while isinstance(base, np.ndarray) and base.base is not None:
        base = base.base
    return isinstance(base, mmap.mmap) and not array.flags.writeable


def test_generated_scenes_counts_and_skip_reasons(prepared):
    shards = open_shards(prepared)
    m = shards.manifest
    assert m["counts"]["examples"] == 36 == len(shards) and m["counts"]["scenes_read"] == 39
    assert m["skipped"] == {"no_valid_av": 1, "non_finite_state": 1, "too_few_steps": 1}
    assert any("gen-91" in d and "non-finite" in d for d in m["skip_details"])
    assert m["counts"]["train"] + m["counts"]["validation"] == 36
    # 3 files, 12 examples each, 5 per shard -> shards of 5, 5, 2 per file.
    assert [s["count"] for s in m["shards"]] == [5, 5, 2] * 3
    np.testing.assert_allclose(m["counts"]["future_distance_m"]["train"] + m["counts"]["future_distance_m"]["validation"],
                               sum(float(shards.get(i)["modeled/future_distance"].sum()) for i in range(36)), rtol=1e-6)


def test_split_is_by_scenario_hash_and_never_splits_a_scenario(generated, tmp_path):
    # The paper preset slides windows, so one long scenario gives several examples.
    scenes = [tiny_scene(k, steps=200) for k in range(10)]
    write_scenes(tmp_path / "long.tfrecord", scenes)
    config = preset("paper", **SMALL)
    prepare_shards([tmp_path / "long.tfrecord"], config, tmp_path / "out", val_fraction=0.5, progress=False)
    shards = open_shards(tmp_path / "out")
    ids = shards.index["scenario_id"]
    assert len(shards) == 30  # windows at steps 50, 65, 80 of each 200-step scene
    train, val = set(ids[shards.split("train")]), set(ids[shards.split("validation")])
    assert train and val and not train & val and train | val == {s.scenario_id for s in scenes}
    np.testing.assert_array_equal(shards.index["split"], split_of(list(ids), 0.5))
    assert np.array_equal(np.sort(np.concatenate([shards.split(s) for s in SPLITS])), np.arange(30))
    with pytest.raises(ConfigError, match="unknown split"):
        shards.split("test")


def test_split_rule_is_a_function_of_the_id_alone():
    ids = [f"scenario-{i}" for i in range(2000)]
    codes = split_of(ids, 0.1)
    assert 0.07 < codes.mean() < 0.13
    np.testing.assert_array_equal(split_of(ids[::-1], 0.1), codes[::-1])
    assert split_of(ids, 0.0).sum() == 0 and split_of(ids, 1.0).all()


def _files(root: Path) -> dict[str, tuple[int, bytes]]:
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted((root / "shards").iterdir())}


def test_resume_rewrites_only_the_missing_shard(generated, tmp_path):
    out = tmp_path / "out"
    args = dict(examples_per_shard=5, val_fraction=0.25, progress=False)
    config = preset("womd", **SMALL)
    first = prepare_shards([generated], config, out, **args)
    before = _files(out)
    (out / "shards" / "u00001-0001.npy").unlink()
    # An unfinished unit (record gone, shards partly there) is redone writing only what is missing.
    (out / "units" / "u00002.json").unlink()
    (out / "shards" / "u00002-0002.npy").unlink()
    again = prepare_shards([generated], config, out, **args)
    after = _files(out)
    assert again == first and set(after) == set(before)
    for name, (mtime, data) in before.items():
        assert after[name][1] == data, name
        if name not in ("u00001-0001.npy", "u00002-0002.npy"):
            assert after[name][0] == mtime, f"{name} was rewritten"
    # A finished directory: nothing to do, nothing written.
    manifest_mtime = (out / "manifest.json").stat().st_mtime_ns
    assert prepare_shards([generated], config, out, **args) == first
    assert (out / "manifest.json").stat().st_mtime_ns == manifest_mtime and _files(out) == after


def test_output_does_not_depend_on_worker_count(generated, tmp_path):
    config = preset("womd", **SMALL)
    for workers in (1, 2):
        prepare_shards([generated], config, tmp_path / f"w{workers}", workers=workers, examples_per_shard=5,
                       progress=False)
    one, two = tmp_path / "w1", tmp_path / "w2"
    assert {k: v[1] for k, v in _files(one).items()} == {k: v[1] for k, v in _files(two).items()}
    assert (one / "manifest.json").read_text() == (two / "manifest.json").read_text()
    assert (one / "index.npz").read_bytes() == (two / "index.npz").read_bytes()


def test_config_hash_mismatch_is_refused(prepared, generated):
    shards = open_shards(prepared)
    shards.check_config(preset("womd", **SMALL))
    other = preset("womd", **{**SMALL, "max_agents": 24})
    with pytest.raises(ConfigError) as error:
        shards.check_config(other)
    message = str(error.value)
    assert shards.config_hash in message and config_hash(other) in message and "max_agents: 16 -> 24" in message
    with pytest.raises(ConfigError, match="config_hash"):
        prepare_shards([generated], other, prepared, examples_per_shard=5, val_fraction=0.25, progress=False)


def test_unfinished_or_foreign_directories_are_refused(tmp_path, prepared):
    with pytest.raises(DataError, match="manifest.json"):
        open_shards(tmp_path)
    manifest = json.loads((prepared / "manifest.json").read_text())
    (tmp_path / "manifest.json").write_text(json.dumps({**manifest, "complete": False}))
    with pytest.raises(DataError, match="did not finish"):
        open_shards(tmp_path)


def test_corrupt_records_name_the_file_or_are_counted(tmp_path):
    path = tmp_path / "bad.tfrecord"
    write_scenes(path, [tiny_scene(k) for k in range(3)])
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    config = preset("womd", **SMALL)
    write_scenes(tmp_path / "good.tfrecord", [tiny_scene(3)])
    for workers in (1, 2):  # the error crosses the process pool intact
        with pytest.raises(CorruptRecordError, match="bad.tfrecord"):
            prepare_shards([path, tmp_path / "good.tfrecord"], config, tmp_path / f"strict{workers}",
                           workers=workers, progress=False)
    manifest = prepare_shards([path], config, tmp_path / "lenient", skip_corrupt=True, progress=False)
    assert manifest["skipped"] == {"corrupt_record": 1} and manifest["counts"]["examples"] == 2


def test_cli_prepare(generated, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    register_data_commands(parser.add_subparsers())
    args = parser.parse_args(["prepare", str(generated / "a.tfrecord"), "--preset", "womd", "--out",
                              str(tmp_path / "out"), "--json", "--no-progress", "--workers", "2"])
    assert args.func(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["examples"] == 12 and summary["skipped"] == {"no_valid_av": 1}
    assert open_shards(tmp_path / "out").config == preset("womd")
    miles = summary["miles"]["train"]
    assert miles["demonstrated"] > 0 and miles["total"] == pytest.approx(miles["demonstrated"] + miles["observed"])


def _prepare_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser()
    register_data_commands(parser.add_subparsers())
    return parser


def test_prepare_gives_the_shards_of_the_command_line_and_of_prepare_shards(generated, tmp_path, capsys):
    settings = PrepareSettings(sources=(generated / "a.tfrecord", str(generated / "b.tfrecord")), preset="womd",
                               window_stride=0.5, **SMALL, val_fraction=0.25, examples_per_shard=5)
    result = prepare(settings, tmp_path / "function")
    args = _prepare_parser().parse_args(
        ["prepare", str(generated / "a.tfrecord"), str(generated / "b.tfrecord"), "--preset", "womd",
         "--window-stride", "0.5", "--max-agents", "16", "--max-roadgraph-segments", "32", "--max-traffic-lights",
         "4", "--val-fraction", "0.25", "--examples-per-shard", "5", "--out", str(tmp_path / "cli"), "--json",
         "--no-progress"])
    assert args.func(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert {**summary, "out": ""} == {**dataclasses.asdict(result), "out": ""}
    config = preset("womd", window_stride_s=0.5, **SMALL)
    manifest = prepare_shards(settings.sources, config, tmp_path / "library", val_fraction=0.25, examples_per_shard=5,
                              progress=False)
    assert result.config_hash == config_hash(config) == manifest["config_hash"]
    assert (result.examples, result.train, result.validation) == (manifest["counts"]["examples"],
                                                                  manifest["counts"]["train"],
                                                                  manifest["counts"]["validation"])
    assert result.examples == 24 and result.skipped == {"no_valid_av": 1, "non_finite_state": 1}
    assert result.shards == len(manifest["shards"])
    for folder in ("cli", "library"):
        assert _files(tmp_path / folder).keys() == _files(tmp_path / "function").keys()
        assert {k: v[1] for k, v in _files(tmp_path / folder).items()} == \
            {k: v[1] for k, v in _files(tmp_path / "function").items()}
        assert (tmp_path / folder / "index.npz").read_bytes() == (tmp_path / "function" / "index.npz").read_bytes()
    assert result.describe().splitlines()[0].startswith(f"wrote {result.examples} examples ({result.train} train")


def test_prepare_flags_default_to_the_settings_defaults(capsys):
    parser = _prepare_parser()
    args = parser.parse_args(["prepare", "x.tfrecord", "--preset", "womd", "--out", "o"])
    settings = PrepareSettings(**overrides(PrepareSettings, vars(args)))
    assert settings == PrepareSettings(sources=("x.tfrecord",), preset="womd")
    assert settings.example_config() == preset("womd") and settings.workers == 1 and settings.val_fraction == 0.1
    args = parser.parse_args(["prepare", "x.tfrecord", "y", "--preset", "paper", "--out", "o", "--planner",
                              "--skip-corrupt", "--workers", "3", "--window-stride", "2", "--max-agents", "40"])
    settings = PrepareSettings(**overrides(PrepareSettings, vars(args)))
    assert settings == PrepareSettings(sources=("x.tfrecord", "y"), preset="paper", planner=True, skip_corrupt=True,
                                       workers=3, window_stride=2.0, max_agents=40)
    assert settings.example_config() == preset("paper", window_stride_s=2.0, max_agents=40).planner()
    with pytest.raises(SystemExit):
        parser.parse_args(["prepare", "--help"])
    shown = " ".join(capsys.readouterr().out.split())
    for name in ("val_fraction", "examples_per_shard", "workers"):
        default = next(f.default for f in dataclasses.fields(PrepareSettings) if f.name == name)
        assert f"(default {default})" in shown, name


@pytest.mark.parametrize("change, message", [
    ({"workers": 0}, "prepare.workers must be a positive integer"),
    ({"examples_per_shard": 2.5}, "prepare.examples_per_shard must be a positive integer"),
    ({"val_fraction": 1.5}, "prepare.val_fraction must be within 0..1"),
    ({"sources": ()}, "prepare.sources must be a non-empty list"),
    ({"sources": "a.tfrecord"}, "prepare.sources must be a non-empty list"),
    ({"preset": "moon"}, "unknown examples preset 'moon'"),
    ({"max_agents": 0}, "examples.max_agents must be a positive integer"),
    ({"window_stride": -1.0}, "examples.window_stride_s must be positive"),
])
def test_prepare_settings_refuse_bad_values_by_field(change, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        PrepareSettings(**{"sources": ("a.tfrecord",), "preset": "womd", **change})


def _run(loader: ShardLoader, batches: int | None = None) -> list[dict]:
    out = []
    for batch in loader:
        out.append(batch)
        if batches is not None and len(out) == batches:
            break
    return out


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 200), batch=st.integers(1, 9), world=st.integers(1, 4), epoch=st.integers(0, 3))
def test_rank_batches_partition_the_permutation(n, batch, world, epoch):
    permutation = epoch_permutation(n, 7, epoch)
    per_epoch = n // (batch * world)
    seen = [rank_batch_positions(permutation, j, r, world, batch)[0] for j in range(per_epoch) for r in range(world)]
    used = np.concatenate(seen) if seen else np.zeros(0, int)
    np.testing.assert_array_equal(np.sort(used), np.sort(permutation[: per_epoch * batch * world]))
    padded = [rank_batch_positions(permutation, j, r, world, batch) for j in range(-(-n // (batch * world)))
              for r in range(world)]
    real = np.concatenate([p[~pad] for p, pad in padded])
    np.testing.assert_array_equal(np.sort(real), np.arange(n))


def test_loader_partitions_across_2_ranks_x_2_workers(prepared):
    shards = open_shards(prepared)
    train = shards.split("train")
    for remainder in ("drop", "pad"):
        got = []
        counts = []
        for rank in range(2):
            loader = ShardLoader(shards, "train", 3, seed=5, rank=rank, world_size=2, num_workers=2,
                                 remainder=remainder)
            batches = _run(loader)
            counts.append(len(batches))
            assert len(batches) == len(loader)
            got.extend(i for b in batches for i in b["example_index"].tolist())
        assert counts[0] == counts[1]
        real = [i for i in got if i >= 0]
        assert len(real) == len(set(real))
        if remainder == "pad":
            assert sorted(real) == train.tolist()
        else:
            assert len(real) == len(train) // 6 * 6 and set(real) <= set(train.tolist())


def test_loader_batches_hold_the_stored_examples(prepared):
    shards = open_shards(prepared)
    batch = next(iter(ShardLoader(shards, "validation", 2, seed=1)))
    assert set(batch) == set(shards.names) | {"example_index"}
    for slot, i in enumerate(batch["example_index"].tolist()):
        for name, array in shards.get(i).items():
            assert batch[name].dtype == torch.from_numpy(np.array(array)).dtype
            np.testing.assert_array_equal(batch[name][slot].numpy(), array, err_msg=name)


def test_loader_order_depends_on_seed_and_epoch_not_on_workers(prepared):
    shards = open_shards(prepared)
    runs = [_run(ShardLoader(shards, "train", 4, seed=3, num_workers=k, infinite=True), 12) for k in (0, 1, 2)]
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            assert a.keys() == b.keys()
            for key in a:
                assert torch.equal(a[key], b[key]), key
    order = [b["example_index"].tolist() for b in runs[0]]
    per_epoch = len(ShardLoader(shards, "train", 4))
    assert order[:per_epoch] != order[per_epoch: 2 * per_epoch]  # a new permutation each epoch
    other_seed = _run(ShardLoader(shards, "train", 4, seed=4), per_epoch)
    assert [b["example_index"].tolist() for b in other_seed] != order[:per_epoch]


def test_loader_resume_mid_epoch_equals_an_uninterrupted_run(prepared):
    shards = open_shards(prepared)
    uninterrupted = _run(ShardLoader(shards, "train", 2, seed=9, world_size=2, rank=1, infinite=True), 20)
    first = ShardLoader(shards, "train", 2, seed=9, world_size=2, rank=1, num_workers=2, infinite=True)
    _run(first, 7)
    state = json.loads(json.dumps(first.state_dict()))
    per_epoch = len(first)
    assert (state["epoch"], state["position"]) == divmod(7, per_epoch)
    resumed = ShardLoader(shards, "train", 2, seed=9, world_size=2, rank=1, num_workers=1, infinite=True)
    resumed.load_state_dict(state)
    for a, b in zip(uninterrupted[7:], _run(resumed, 13)):
        for key in a:
            assert torch.equal(a[key], b[key]), key


def test_epoch_mode_ends_each_epoch_and_moves_on(prepared):
    shards = open_shards(prepared)
    loader = ShardLoader(shards, "train", 4, seed=2)
    first, second = _run(loader), _run(loader)
    assert len(first) == len(second) == len(loader) and loader.state_dict()["epoch"] == 2
    forever = _run(ShardLoader(shards, "train", 4, seed=2, infinite=True), 2 * len(loader))
    assert [b["example_index"].tolist() for b in first + second] == [b["example_index"].tolist() for b in forever]


def test_loader_refuses_bad_settings_and_foreign_state(prepared):
    shards = open_shards(prepared)
    loader = ShardLoader(shards, "train", 4, seed=2)
    with pytest.raises(ConfigError, match="seed: saved 3, here 2"):
        loader.load_state_dict({**loader.state_dict(), "seed": 3})
    with pytest.raises(ConfigError, match="invalid position"):
        loader.load_state_dict({**loader.state_dict(), "position": len(loader)})
    with pytest.raises(ConfigError, match="fewer than one global batch"):
        ShardLoader(shards, "validation", 64, world_size=2)
    with pytest.raises(ConfigError, match="rank"):
        ShardLoader(shards, "train", 4, rank=2, world_size=2)


def test_a_second_prepare_on_the_same_folder_is_refused(generated, tmp_path):
    from motionscale.errors import LockedError
    from motionscale.io import exclusive_lock

    out = tmp_path / "shards"
    with exclusive_lock(out, "shards folder"), pytest.raises(LockedError, match="in use by pid"):
        prepare_shards([generated], preset("womd", **SMALL), out, progress=False)
    assert not (out / "manifest.json").exists()


def test_config_hashes_of_the_presets_are_stable():
    """Golden hashes from before the route input existed: shards prepared then keep their hash (a
    resumed prepare, train --resume and evaluate accept them); the route's sizes count only in a
    config with the route."""
    assert config_hash(preset("womd")) == "a2bcbc2f9a24f601"
    assert config_hash(preset("paper")) == "44424bab6ba4fa1f"
    planner = preset("womd").planner()
    assert config_hash(planner) != config_hash(planner.replace(max_route_segments=16))
    assert config_hash(preset("womd")) == config_hash(preset("womd", max_route_segments=16))
