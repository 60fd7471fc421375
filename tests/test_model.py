"""The motion model: causality, agent independence, padding invariance, KV cache, accounting."""

import dataclasses

import pytest
import torch

from motionscale.errors import ConfigError
from motionscale.model import ModalitySpec, ModelConfig, MotionLM, token_loss
from motionscale.model.accounting import (
    count_parameters, dummy_batch, forward_flops_formula, measure_forward_flops, model_info, params_formula,
    sample_flops_per_rollout,
)

SMALL = ModelConfig(layers=2, width=32, num_steps=6, num_agents=4, modalities={
    "agents": ModalitySpec(feature_dim=7, num_elements=5, num_steps=3),
    "roadgraph": ModalitySpec(feature_dim=5, num_elements=9),
})


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MotionLM(SMALL).eval()


@pytest.fixture()
def batch():
    return dummy_batch(SMALL, batch=3)


@pytest.mark.parametrize("t", range(SMALL.num_steps))
def test_no_future_leakage(model, batch, t):
    scene, agents, tokens = batch
    changed = tokens.clone()
    changed[:, :, t:] = torch.randint(0, SMALL.vocab_size, changed[:, :, t:].shape)
    with torch.no_grad():
        a, b = model(scene, agents, tokens), model(scene, agents, changed)
    torch.testing.assert_close(a[:, :, : t + 1], b[:, :, : t + 1], rtol=0, atol=1e-6)
    if t + 1 < SMALL.num_steps:
        assert (a[:, :, t + 1:] - b[:, :, t + 1:]).abs().max() > 1e-4  # later steps do see the change


def test_agents_independent_within_a_step(model, batch):
    scene, agents, tokens = batch
    t = 3
    for agent in range(SMALL.num_agents):
        changed = tokens.clone()
        changed[:, agent, t] = (changed[:, agent, t] + 1) % SMALL.vocab_size
        with torch.no_grad():
            a, b = model(scene, agents, tokens), model(scene, agents, changed)
        # agent's own action at t is an input only from step t+1 on, for every agent
        torch.testing.assert_close(a[:, :, : t + 1], b[:, :, : t + 1], rtol=0, atol=1e-6)
        assert (a[:, :, t + 1] - b[:, :, t + 1]).abs().max() > 1e-4


def test_scene_padding_invariance(model, batch):
    scene, agents, tokens = batch
    features, mask = scene["roadgraph"]
    mask = mask.clone()
    mask[:, 6:] = False
    noisy = features.clone()
    noisy[:, 6:] = torch.randn_like(noisy[:, 6:]) * 100
    with torch.no_grad():
        a = model({**scene, "roadgraph": (features, mask)}, agents, tokens)
        b = model({**scene, "roadgraph": (noisy, mask)}, agents, tokens)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


def test_padded_agents_do_not_influence_real_ones(model, batch):
    scene, agents, tokens = batch
    valid = agents.valid.clone()
    valid[:, 3] = False
    padded = dataclasses.replace(agents, valid=valid)
    changed = tokens.clone()
    changed[:, 3] = torch.randint(0, SMALL.vocab_size, changed[:, 3].shape)
    types2, state2 = agents.types.clone(), agents.state.clone()
    types2[:, 3] = 0
    state2[:, 3] = torch.randn_like(state2[:, 3]) * 10
    with torch.no_grad():
        a = model(scene, padded, tokens)
        b = model(scene, dataclasses.replace(padded, types=types2, state=state2), changed)
    torch.testing.assert_close(a[:, :3], b[:, :3], rtol=0, atol=1e-5)
    assert torch.isfinite(b).all()


@pytest.mark.parametrize("padded", [True, False])
@pytest.mark.parametrize("rollouts", [1, 3])
def test_kv_cache_matches_full_forward(model, batch, rollouts, padded):
    # Padded slots take the staircase mask; with every slot filled the decode skips the mask.
    scene, agents, tokens = batch
    valid = agents.valid.clone()
    if padded:
        valid[1, 2:] = False
    else:
        valid[:] = True
    agents = dataclasses.replace(agents, valid=valid)
    with torch.no_grad():
        full = model(scene, agents, tokens).repeat_interleave(rollouts, dim=0)
        state = model.start_decode(model.encode(scene), agents, rollouts)
        steps = [model.decode_step(state, None)]
        expanded = tokens.repeat_interleave(rollouts, dim=0)
        for t in range(1, SMALL.num_steps):
            steps.append(model.decode_step(state, expanded[:, :, t - 1]))
        with pytest.raises(ValueError):
            model.decode_step(state, expanded[:, :, -1])
    torch.testing.assert_close(torch.stack(steps, dim=2), full, rtol=0, atol=1e-5)


def test_empty_scene_gives_finite_logits(model, batch):
    scene, agents, tokens = batch
    empty = {k: (f, torch.zeros_like(m)) for k, (f, m) in scene.items()}
    with torch.no_grad():
        assert torch.isfinite(model(empty, agents, tokens)).all()


def test_loss_goes_down_when_fitting_one_batch(batch):
    torch.manual_seed(1)
    model = MotionLM(SMALL)
    scene, agents, tokens = batch
    target_valid = torch.ones_like(tokens, dtype=torch.bool)
    target_valid[0, 0, 2:] = False
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = token_loss(model(scene, agents, tokens), tokens, target_valid)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[0] == pytest.approx(torch.log(torch.tensor(169.0)).item(), abs=0.3)
    assert losses[-1] < 0.5 * losses[0]


@pytest.mark.parametrize("layers, width", [(1, 16), (2, 32), (5, 80), (3, 48)])
def test_counted_parameters_equal_formula(layers, width):
    cfg = ModelConfig(layers=layers, width=width)
    counted = count_parameters(MotionLM(cfg))
    # Bias-free attention/FFN matrices: exact. LayerNorms (2d each: 2 per encoder block, 3 per
    # decoder block, 2 final) are the only "norm" difference the formula ignores.
    assert counted["non_embedding"] == params_formula(layers, layers, width)
    assert counted["norms"] == 2 * width * (2 * layers + 3 * layers + 2)


def test_report_smallest_model_size():
    assert params_formula(5, 5, 80) == 896_000  # the report's ~0.9M


@pytest.mark.parametrize("cfg", [SMALL, ModelConfig(layers=2, width=64), ModelConfig(layers=2, width=32, latent_queries=16)])
def test_measured_flops_agree_with_formula(cfg):
    measured = measure_forward_flops(cfg)
    formula = forward_flops_formula(cfg.layers, cfg.layers, cfg.width, cfg.scene_tokens, cfg.decoder_tokens)
    assert measured.comparable == pytest.approx(formula, rel=1e-3)
    assert measured.total > measured.comparable  # projections and head exist and are counted separately


def test_sample_flops_share_the_encoder():
    cfg = ModelConfig(layers=2, width=64)
    one, many = sample_flops_per_rollout(cfg, 1), sample_flops_per_rollout(cfg, 64)
    assert many < one
    encoder = 2 * (24 * cfg.scene_tokens * 64**2 + 4 * 64 * cfg.scene_tokens**2) + 2 * 4 * cfg.scene_tokens * 64**2
    assert one - many == encoder - encoder // 64


def test_model_info_keys():
    info = model_info(ModelConfig(layers=1, width=16))
    for key in ("params_formula", "params_counted_non_embedding", "params_total", "forward_flops_formula",
                "forward_flops_measured", "train_flops_per_example", "sample_flops_per_rollout"):
        assert key in info
    assert info["train_flops_per_example"] == 3 * info["forward_flops_formula"]


@pytest.mark.parametrize("kwargs", [dict(layers=0), dict(width=30, heads=4), dict(dropout=1.0), dict(modalities={})])
def test_bad_configs_refused(kwargs):
    with pytest.raises(ConfigError):
        ModelConfig(**kwargs)


def test_default_inputs_match_the_womd_example_preset(womd_scenario_path):
    from motionscale.data.sources import read_scenes
    from motionscale.examples import preset
    from motionscale.examples.builder import build_examples
    from motionscale.model.inputs import model_config_for

    example = next(build_examples(next(read_scenes(womd_scenario_path)), preset("womd"))).arrays()
    built = model_config_for(example, vocab_size=169)
    assert built.modalities == ModelConfig().modalities
    assert (built.num_agents, built.num_steps) == (ModelConfig().num_agents, ModelConfig().num_steps)


@pytest.mark.parametrize("rollouts", [1, 5])
def test_inference_flops_formula_equals_the_measured_count(rollouts):
    from motionscale.model.accounting import inference_flops
    from motionscale.predict.sampling import measure_sampling_flops

    cfg = ModelConfig(layers=2, width=32, num_steps=4, num_agents=3, modalities=SMALL.modalities)
    flops = inference_flops(cfg, rollouts)
    assert measure_sampling_flops(cfg, rollouts) == flops.model
    # Encoder and scene keys/values once, the decoder per rollout.
    assert inference_flops(cfg, 2 * rollouts).model - flops.model == rollouts * flops.decoder_per_rollout
