"""Diagnostics of what the models learn (docs/diagnostics.md): the input normalisation is the one
multiply the training forward and the sampler share, and old configs read raw inputs; the study's
ablation table and report section; the mode-score options of the aggregation."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest
import torch

from motionscale.cli import main
from motionscale.examples.modalities import MODALITIES
from motionscale.model import MotionLM
from motionscale.model.inputs import model_config_for, modality_names, to_model_batch
from motionscale.predict.aggregate import AggregationConfig, aggregate, aggregate_rollouts, mode_probabilities
from motionscale.predict.sampling import sample_rollouts


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """Six short SUMO scenes as small-input womd-preset shards (half of them validation)."""
    root = tmp_path_factory.mktemp("diagnostics")
    assert main(["data", "synth", "--out", str(root / "sumo"), "--scenarios", "6", "--seed", "1",
                 "--segment-seconds", "11", "--quiet"]) == 0
    assert main(["data", "prepare", str(root / "sumo"), "--preset", "womd", "--window-stride", "0.5", "--max-agents", "16",
                 "--max-roadgraph-segments", "32", "--max-traffic-lights", "4", "--val-fraction", "0.34",
                 "--out", str(root / "shards"), "--no-progress"]) == 0
    return root / "shards"


@pytest.fixture(scope="module")
def batch(shards):
    """Two real examples as a loader batch and the model config that reads them, raw and scaled."""
    from motionscale.shards import open_shards

    store = open_shards(shards)
    examples = [store.get(i) for i in range(2)]
    stacked = {k: torch.from_numpy(np.stack([np.asarray(e[k]) for e in examples])) for k in examples[0]}
    raw = model_config_for(examples[0], vocab_size=store.config.tokens.vocab_size, layers=1, width=32)
    scaled = model_config_for(examples[0], vocab_size=store.config.tokens.vocab_size, layers=1, width=32,
                              input_scaling=True)
    return to_model_batch(stacked, modality_names(stacked)), raw, scaled


def _model(cfg, seed: int = 0) -> MotionLM:
    torch.manual_seed(seed)
    model = MotionLM(cfg).eval()
    with torch.no_grad():  # as after training: the state projection starts at zero
        model.bind_state.weight.normal_(std=0.5)
    return model


def test_scaled_config_carries_every_modalitys_declared_scales(batch):
    _, raw, scaled = batch
    for name, spec in scaled.modalities.items():
        assert spec.scales == MODALITIES[name].scales and len(spec.scales) == spec.feature_dim
        assert raw.modalities[name].scales is None
    agents = dict(zip(MODALITIES["agents"].feature_names, scaled.modalities["agents"].scales))
    assert (agents["x"], agents["vx"], agents["length"], agents["is_vehicle"], agents["cos_heading"]) == (50, 10, 5, 1, 1)


def test_scaling_divides_the_features_and_nothing_else(batch):
    """A scaled model equals the raw model whose input projections take the features / scale:
    the normalisation is exactly one elementwise division before the projection."""
    data, raw, scaled = batch
    model = _model(scaled)
    reference = _model(raw)
    reference.load_state_dict(model.state_dict())
    with torch.no_grad():
        for name, spec in scaled.modalities.items():
            per_column = torch.tensor(spec.scales).repeat(spec.num_steps)  # flattened [T * F] rows
            reference.input_proj[name].weight /= per_column
        expected = reference(data.scene, data.agents, data.tokens)
        got = model(data.scene, data.agents, data.tokens)
        unscaled = _model(raw)
        unscaled.load_state_dict(model.state_dict())
        plain = unscaled(data.scene, data.agents, data.tokens)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)
    assert (got - plain).abs().max() > 1e-2  # the scales do change what the model reads


def test_sampler_and_teacher_forcing_read_the_same_normalised_inputs(batch):
    """The sampler's per-agent log-likelihood of its own rollouts equals the teacher-forced
    log-probabilities of those tokens through the training path (to_model_batch -> forward)."""
    data, _, scaled = batch
    model = _model(scaled)
    tokens, log_likelihood = sample_rollouts(model, data.scene, data.agents, 3,
                                             generator=torch.Generator().manual_seed(0), log_likelihood=True)
    b, r, m, t = tokens.shape
    repeat = lambda x: x.repeat_interleave(r, dim=0)  # noqa: E731
    scene = {name: (repeat(f), repeat(v)) for name, (f, v) in data.scene.items()}
    with torch.no_grad():
        logits = model(scene, data.agents.repeat(r), tokens.reshape(b * r, m, t))
    teacher = torch.log_softmax(logits, -1).gather(-1, tokens.reshape(b * r, m, t, 1))[..., 0].sum(-1)
    torch.testing.assert_close(log_likelihood.reshape(b * r, m), teacher, rtol=1e-4, atol=1e-3)


def test_config_saved_before_the_scales_existed_loads_unnormalised(batch):
    from motionscale.train.checkpoint import model_config_from_saved

    data, raw, scaled = batch
    saved = {"model": dataclasses.asdict(scaled)}
    for spec in saved["model"]["modalities"].values():
        del spec["scales"]  # as config.json was written before the field
    old = model_config_from_saved(saved, "config.json")
    assert old == raw and all(spec.scales is None for spec in old.modalities.values())
    new = _model(scaled)
    assert new.state_dict().keys() == _model(old).state_dict().keys()  # the scales are not weights
    loaded = MotionLM(old).eval()
    loaded.load_state_dict(new.state_dict())
    reference = MotionLM(raw).eval()
    reference.load_state_dict(new.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(loaded(data.scene, data.agents, data.tokens),
                                   reference(data.scene, data.agents, data.tokens))


# -- ablations ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def ablation_study(shards, tmp_path_factory):
    """A study folder with one tiny finished run (input scaling on), chosen for the ablations."""
    from motionscale.study.analyses.selection import ChosenRun
    from motionscale.train.config import TrainConfig
    from motionscale.train.trainer import train

    root = tmp_path_factory.mktemp("ablation_study")
    run_dir = root / "runs" / "r1"
    summary = train(TrainConfig(data=str(shards), out=str(run_dir), layers=1, width=16, batch=4, budget_flops=1e15,
                                max_steps=6, warmup_steps=2, log_every=3, eval_every=6, checkpoint_every=6,
                                threads=1, input_scaling=True), progress=False)
    chosen = ChosenRun(id="r1", label="L1 d16", layers=1, width=16, params=summary["params"],
                       compute=float(summary["flops_spent"]), budget=1e15, run_dir=str(run_dir), data=str(shards),
                       reason="the test's run")
    return root, chosen, summary


def test_ablation_table_is_idempotent_and_its_deltas_are_increases_over_the_full_scene(ablation_study, monkeypatch):
    from motionscale.study.analyses import ablations
    from motionscale.study.folder import StudyFolder

    root, chosen, summary = ablation_study
    monkeypatch.setattr(ablations, "select_runs", lambda folder, selection: [chosen])
    first = ablations.run(StudyFolder(root), progress=False)
    table = StudyFolder(root).ablations / ablations.TABLE_CSV
    text = table.read_text()
    again = ablations.run(StudyFolder(root), progress=False)
    assert (first.evaluated, again.evaluated) == (1, 0) and table.read_text() == text

    rows = list(csv.DictReader(text.splitlines()))
    assert [r["ablation"] for r in rows] == ["none", "scene", "other_agents", "roadgraph", "traffic_lights"]
    full = rows[0]
    # The full-scene loss is the trainer's own validation loss of the same checkpoint.
    assert float(full["loss"]) == pytest.approx(summary["val_loss"], rel=1e-5)
    assert float(full["delta"]) == 0.0
    for row in rows[1:]:
        assert float(row["delta"]) == pytest.approx(float(row["loss"]) - float(full["loss"]), abs=1e-9)
        assert float(row["params"]) == summary["params"]
    assert any(abs(float(r["delta"])) > 0 for r in rows[1:])  # hiding inputs changes the loss


def test_ablation_report_section_has_the_table_and_figure_and_is_absent_without_results(ablation_study, tmp_path,
                                                                                       monkeypatch):
    from motionscale.study.analyses import ANALYSES, ablations
    from motionscale.study.folder import StudyFolder
    from motionscale.study.page import section_html

    root, chosen, _ = ablation_study
    monkeypatch.setattr(ablations, "select_runs", lambda folder, selection: [chosen])
    ablations.run(StudyFolder(root), progress=False)
    assert ablations.report_section(StudyFolder(tmp_path), tmp_path / "figures", ("png",)) is None
    assert ablations in ANALYSES
    section = ablations.report_section(StudyFolder(root), tmp_path / "figures", ("png", "svg"))
    assert section.key == "ablations" and "traffic_lights" in section.body_html
    assert [p.name for p in section.figures] == ["ablations.png", "ablations.svg"]
    assert all(p.stat().st_size > 0 for p in section.figures)
    assert set(section.fits) == {"scene", "other_agents", "roadgraph", "traffic_lights"}
    assert "<h2>Scene reliance" in section_html(section)


# -- mode scores -------------------------------------------------------------------------------

def _mixture(rng, examples: int, rollouts: int, weights, steps: int = 4):
    """Rollouts ``[B, R, 1, T, 2]`` of one agent whose endpoint is one of len(weights) places
    30 m apart (chosen with ``weights``) plus 0.3 m noise, and one true future drawn the same way."""
    places = np.array([[30.0 * k, 0.0] for k in range(len(weights))])
    choice = rng.choice(len(weights), size=(examples, rollouts + 1), p=weights)
    ramp = np.linspace(0.25, 1.0, steps)[:, None]
    paths = places[choice][:, :, None, :] * ramp + rng.normal(0.0, 0.3, (examples, rollouts + 1, steps, 2))
    return paths[:, :rollouts, None], paths[:, rollouts]


def test_temperature_one_is_the_shares_and_scores_rerank_without_changing_the_modes():
    rng = np.random.default_rng(0)
    rollouts, _ = _mixture(rng, 20, 32, [0.5, 0.3, 0.2])
    log_likelihood = rng.normal(0.0, 3.0, (20, 32, 1))
    shares = aggregate(rollouts, num_modes=3)
    plain = aggregate(rollouts, num_modes=3, aggregation=AggregationConfig(score_temperature=1.0))
    assert np.array_equal(plain.probabilities, shares.probabilities)
    one_hot = np.eye(3)[rng.integers(0, 3, (5, 32))]
    np.testing.assert_allclose(mode_probabilities(one_hot), one_hot.mean(axis=1))

    def mode_set(modes):
        return sorted(map(tuple, modes.trajectories[:, 0].reshape(60, -1).round(6).tolist()))

    options = {name: aggregate(rollouts, num_modes=3, aggregation=aggregation, log_likelihood=log_likelihood)
               for name, aggregation in (("shares, T = 3", AggregationConfig(score_temperature=3.0)),
                                         ("likelihood", AggregationConfig(mode_scores="likelihood")),
                                         ("likelihood, T = 4", AggregationConfig(mode_scores="likelihood",
                                                                                 score_temperature=4.0)))}
    for name, modes in options.items():
        assert mode_set(modes) == mode_set(shares), name
        np.testing.assert_allclose(modes.probabilities.sum(axis=-1), 1.0)
        assert not np.allclose(modes.probabilities, shares.probabilities), name
    hot = options["shares, T = 3"]
    # A temperature keeps every agent's ranking and only flattens; likelihoods may reorder.
    assert np.array_equal(hot.trajectories, shares.trajectories)
    assert (hot.probabilities.max(axis=-1) <= shares.probabilities.max(axis=-1) + 1e-12).all()
    assert not np.array_equal(options["likelihood"].trajectories, shares.trajectories)


def test_likelihood_scores_favour_the_mode_of_the_likely_rollouts():
    rng = np.random.default_rng(1)
    rollouts, _ = _mixture(rng, 1, 12, [0.75, 0.25])
    far = rollouts[0, :, 0, -1, 0] > 15.0
    log_likelihood = np.where(far, 0.0, -5.0)[None, :, None]  # the rare mode's rollouts are the likely ones
    modes = aggregate(rollouts, num_modes=2, aggregation=AggregationConfig(mode_scores="likelihood"),
                      log_likelihood=log_likelihood)
    assert modes.trajectories[0, 0, 0, -1, 0] > 15.0 and modes.probabilities[0, 0, 0] > 0.9


def _calibration_error(modes, truth, radius: float = 3.0) -> float:
    """Bin-weighted |hit rate - mean probability| of every mode (hit: endpoint within ``radius``)."""
    hit = np.hypot(*np.moveaxis(modes.trajectories[:, :, 0, -1] - truth[:, None, -1], -1, 0)) < radius
    p, hit = modes.probabilities.ravel(), hit.ravel()
    bins = np.digitize(p, [0.1, 0.2, 0.35, 0.5, 0.65, 0.8])
    return sum(abs(hit[bins == b].mean() - p[bins == b].mean()) * np.mean(bins == b) for b in np.unique(bins))


def test_shares_are_calibrated_when_the_rollouts_are_samples_of_the_truth():
    """With rollouts drawn from the distribution the truth comes from, a mode of probability p
    holds the truth a fraction p of the time; a temperature away from 1 breaks that."""
    rng = np.random.default_rng(2)
    rollouts, truth = _mixture(rng, 600, 64, [0.6, 0.3, 0.1])
    modes = aggregate_rollouts(rollouts, num_modes=3)
    assert _calibration_error(modes, truth) < 0.04
    for temperature in (1 / 3, 3.0):  # over- and under-confident
        sharpened = aggregate_rollouts(rollouts, num_modes=3,
                                       aggregation=AggregationConfig(score_temperature=temperature))
        assert _calibration_error(sharpened, truth) > 0.08
