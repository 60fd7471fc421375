"""Dropout of the AV's own past motion in training (``train.av_history_dropout``): what the model
is shown, which examples, and that validation sees every input."""

import dataclasses
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from motionscale.cli import main
from motionscale.errors import ConfigError
from motionscale.model.inputs import drop_av_history, modality_names, to_model_batch
from motionscale.shards import open_shards
from motionscale.shards.loader import ShardLoader
from motionscale.train import trainer
from motionscale.train.checkpoint import load_trained_model
from motionscale.train.config import TrainConfig
from motionscale.train.runtime import Distributed
from motionscale.train.step import history_drops, validation_loss
from motionscale.train.trainer import Preempted, train

STEPS, BATCH = 12, 4


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """One set of SUMO scenes prepared as planner examples (M = 1) and as multi-agent ones (M = 8)."""
    root = tmp_path_factory.mktemp("history_dropout")
    assert main(["data", "synth", "--out", str(root / "sumo"), "--scenarios", "12", "--seed", "7",
                 "--segment-seconds", "9.1"]) == 0
    for name, extra in (("planner", ["--planner"]), ("multi", [])):
        assert main(["data", "prepare", str(root / "sumo"), "--preset", "womd", "--out", str(root / name),
                     "--val-fraction", "0.25", *extra]) == 0
    return root


def first_batch(shards: Path):
    raw = next(iter(ShardLoader(open_shards(shards), split="train", batch_size=BATCH, seed=0)))
    return to_model_batch(raw, modality_names(raw))


def tiny(root, out, **changes) -> TrainConfig:
    base = dict(data=str(root / "planner"), out=str(out), layers=1, width=16, batch=BATCH, budget_flops=1e15,
                max_steps=STEPS, peak_lr=3e-3, min_lr=3e-4, warmup_steps=2, log_every=1, eval_every=6,
                checkpoint_every=3, threads=1)
    return TrainConfig(**{**base, **changes})


def perturbed(raw: dict, step: int) -> dict:
    """``raw`` with the AV's history before the current step replaced by noise (features and
    validity), drawn from a generator of its own so that no stream of the run moves."""
    noise = np.random.default_rng(step)
    features, valid = raw["agents/features"].clone(), raw["agents/valid"].clone()
    av = raw["modeled/is_av"][:, 0]  # planner examples: the AV is slot 0, agents row 0
    shape = features[av, 0, :-1].shape
    features[av, 0, :-1] = torch.from_numpy(noise.normal(0, 3, shape).astype(np.float32))
    valid[av, 0, :-1] = torch.from_numpy(noise.random(shape[:-1]) < 0.5)
    return {**raw, "agents/features": features, "agents/valid": valid}


def record_run(config: TrainConfig, *, perturb: bool = False, signal_at: int = 0, resume: bool = False) -> list[dict]:
    """Train (or ``resume``) ``config`` to its end, or until SIGUSR2 during step ``signal_at``
    preempts it; per training step, the loader's agents input (``raw_features``, ``raw_valid``), the one the model
    got (``features``, ``valid``) and whether every other input reached the model as loaded
    (``others_kept``)."""
    seen = []
    real_pieces, real_step = trainer.micro_batches, trainer.train_step

    def micro_batches(raw, size):
        raw = perturbed(raw, len(seen)) if perturb else raw
        seen.append({"raw": raw})
        return real_pieces(raw, size)

    def train_step(net, pieces, *args, **kwargs):
        if signal_at and len(seen) == signal_at:
            os.kill(os.getpid(), signal.SIGUSR2)  # the next step carries it to its sync point, which checkpoints
        (piece,) = pieces
        raw = seen[-1].pop("raw")
        features, valid = piece.scene["agents"]
        seen[-1].update(raw_features=raw["agents/features"].clone(), raw_valid=raw["agents/valid"].clone(),
                        features=features.clone(), valid=valid.clone(),
                        others_kept=all(torch.equal(piece.scene[name][0], raw[f"{name}/features"])
                                        and torch.equal(piece.scene[name][1], raw[f"{name}/valid"])
                                        for name in piece.scene if name != "agents"))
        return real_step(net, pieces, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(trainer, "micro_batches", micro_batches)
        patch.setattr(trainer, "train_step", train_step)
        try:
            train(config, resume=resume, progress=False)
        except Preempted:
            pass
    return seen


def metrics(run: Path) -> list[dict]:
    """metrics.jsonl without the wall-clock throughput."""
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in line.items() if k != "examples_per_s"} for line in lines]


def dropped(step: dict) -> np.ndarray:
    """Which examples of a recorded step reached the model with the AV's history hidden."""
    past = step["valid"][:, 0, :-1]
    return (~past.any(dim=1) & step["raw_valid"][:, 0, :-1].any(dim=1)).numpy()


@pytest.fixture(scope="module")
def runs(data, tmp_path_factory):
    """Tiny planner fine-tune-sized runs: P = 0, 1e-12 (the dropout machinery on, nothing drawn),
    0.5, 1; and P = 1 and P = 0 on batches whose AV history is noise."""
    root = tmp_path_factory.mktemp("runs")
    settings = {"p0": {}, "p_tiny": {"av_history_dropout": 1e-12}, "p_half": {"av_history_dropout": 0.5},
                "p1": {"av_history_dropout": 1.0}}
    out = {name: (root / name, record_run(tiny(data, root / name, **changes))) for name, changes in settings.items()}
    for name, p in (("p1_noise", 1.0), ("p0_noise", 0.0)):
        out[name] = (root / name, record_run(tiny(data, root / name, av_history_dropout=p), perturb=True))
    return out


def test_p1_hides_every_av_history_step_before_the_current_one_and_nothing_else(runs):
    run, steps = runs["p1"]
    assert len(steps) == STEPS
    for step in steps:
        av_past = step["features"][:, 0, :-1]
        assert torch.count_nonzero(av_past) == 0 and not step["valid"][:, 0, :-1].any()  # the valid column too
        assert step["raw_valid"][:, 0, :-1].any()  # there was a history to hide
        # The current step (its velocity anchors the Verlet targets), the other agents and inputs: as loaded.
        assert torch.equal(step["features"][:, 0, -1], step["raw_features"][:, 0, -1])
        assert torch.equal(step["valid"][:, 0, -1], step["raw_valid"][:, 0, -1])
        assert torch.equal(step["features"][:, 1:], step["raw_features"][:, 1:])
        assert torch.equal(step["valid"][:, 1:], step["raw_valid"][:, 1:])
        assert step["others_kept"]
    assert json.loads((run / "config.json").read_text())["train"]["av_history_dropout"] == 1.0


def test_p0_changes_nothing_and_the_machinery_alone_changes_no_byte(runs):
    for name in ("p0", "p_tiny"):
        for step in runs[name][1]:
            assert torch.equal(step["features"], step["raw_features"]) and torch.equal(step["valid"], step["raw_valid"])
    assert metrics(runs["p_tiny"][0]) == metrics(runs["p0"][0])
    assert metrics(runs["p1"][0]) != metrics(runs["p0"][0])


def test_with_p1_the_model_cannot_use_the_av_history(runs):
    # Noise in the AV's past changes a run without dropout, and not one bit of a run with P = 1.
    assert metrics(runs["p0_noise"][0]) != metrics(runs["p0"][0])
    assert metrics(runs["p1_noise"][0]) == metrics(runs["p1"][0])
    for noisy, clean in zip(runs["p1_noise"][1], runs["p1"][1], strict=True):
        assert not torch.equal(noisy["raw_features"][:, 0, :-1], clean["raw_features"][:, 0, :-1])
        assert torch.equal(noisy["raw_features"][:, :, -1], clean["raw_features"][:, :, -1])


def test_p_half_drops_about_half_the_examples_the_same_for_the_same_seed():
    draws = np.stack([history_drops(0, step, 512, 0.5) for step in range(200)])
    n = draws.size
    assert abs(draws.mean() - 0.5) < 4 * np.sqrt(0.25 / n)  # binomial, 4 sigma
    assert np.array_equal(draws, np.stack([history_drops(0, step, 512, 0.5) for step in range(200)]))
    assert not np.array_equal(draws[0], history_drops(1, 0, 512, 0.5))  # another seed, other masks
    assert not np.array_equal(draws[0], draws[1])  # every step draws afresh
    # A larger probability drops a superset: the draws are uniforms compared with P.
    assert np.all(history_drops(0, 0, 512, 0.7) >= draws[0])


def test_the_trainer_drops_the_drawn_examples_of_each_global_batch(runs):
    steps = runs["p_half"][1]
    assert [dropped(step).tolist() for step in steps] == [
        history_drops(TrainConfig.seed, i, BATCH, 0.5).tolist() for i in range(STEPS)]
    total = sum(int(dropped(step).sum()) for step in steps)
    assert 0 < total < STEPS * BATCH


def test_a_resumed_run_draws_the_same_masks(data, runs, tmp_path):
    run = tmp_path / "run"
    config = tiny(data, run, av_history_dropout=0.5)
    first = record_run(config, signal_at=5)
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == len(first) == 6
    rest = record_run(config, resume=True)
    assert len(rest) == STEPS - 6
    reference = runs["p_half"][1]
    assert [dropped(s).tolist() for s in first + rest] == [dropped(s).tolist() for s in reference]
    assert metrics(run) == metrics(runs["p_half"][0])


def test_validation_loss_is_computed_without_dropout(data, runs):
    run, _ = runs["p1"]
    model, _ = load_trained_model(run)
    shards = open_shards(data / "planner")
    loader = ShardLoader(shards, split="validation", batch_size=BATCH, seed=0, shuffle=False, remainder="pad")
    alone = Distributed(rank=0, world_size=1, device=torch.device("cpu"))
    names = list(model.cfg.modalities)
    summary = json.loads((run / "summary.json").read_text())
    plain = validation_loss(model, loader, names, precision="fp32", max_batches=0, dist_info=alone)
    hidden = validation_loss(model, loader, names, precision="fp32", max_batches=0, dist_info=alone,
                             transform=lambda b: drop_av_history(b, torch.ones(b.size, dtype=torch.bool)))
    assert summary["val_loss"] == plain["val_loss"]
    assert abs(hidden["val_loss"] - plain["val_loss"]) > 1e-4


def test_in_multi_agent_examples_only_the_av_row_is_hidden_wherever_its_slot_is(data):
    batch = first_batch(data / "multi")
    features, valid = batch.scene["agents"]
    assert batch.agents.is_av[:, 0].all() and not batch.agents.is_av[:, 1:].any()
    # The AV moved to modeled slot 3, and its agents row with it (row m is slot m).
    order = torch.tensor([3, 1, 2, 0, *range(4, features.shape[1])])
    slot_order = order[:batch.agents.is_av.shape[1]]
    moved = dataclasses.replace(batch, scene={**batch.scene, "agents": (features[:, order], valid[:, order])},
                                agents=dataclasses.replace(batch.agents, is_av=batch.agents.is_av[:, slot_order]))
    drop = torch.tensor([True, False, True, True])
    out_features, out_valid = drop_av_history(moved, drop).scene["agents"]
    hidden = torch.zeros_like(valid)
    hidden[drop, 3, :-1] = True
    assert not out_valid[hidden].any() and torch.count_nonzero(out_features[hidden]) == 0
    assert torch.equal(out_valid[~hidden], valid[:, order][~hidden])
    assert torch.equal(out_features[~hidden], features[:, order][~hidden])
    assert valid[:, order][hidden].any()  # the hidden steps held a history
    assert torch.equal(moved.scene["agents"][0], features[:, order])  # the input batch is not written to


def test_the_setting_is_a_probability_a_flag_and_needs_the_av_modeled(data, tmp_path, capsys):
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="train.av_history_dropout"):
            TrainConfig(av_history_dropout=bad)
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    assert "--av-history-dropout" in capsys.readouterr().out
    from motionscale.shards.prepare import prepare_again

    prepare_again(data / "multi", tmp_path / "no_av", lambda c: dataclasses.replace(c, include_av=False),
                  progress=False)
    with pytest.raises(ConfigError, match="av_history_dropout 0.5: .* do not model the AV"):
        train(tiny(data, tmp_path / "run", data=str(tmp_path / "no_av"), av_history_dropout=0.5), progress=False)
