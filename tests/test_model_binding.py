"""Decoder slot m is bound to scene-agent row m: the model knows which agent it forecasts.

Permuting the modeled agents together with everything that belongs to them permutes the outputs;
swapping only their scene rows changes their outputs; reordering the context changes nothing; and
a small model learns a future that only the agent's own scene row reveals.
"""

import dataclasses
import math

import pytest
import torch

from motionscale.model import ModalitySpec, ModelConfig, ModeledInputs, MotionLM, token_loss
from motionscale.model.accounting import dummy_batch


def config(**overrides) -> ModelConfig:
    base = dict(layers=2, width=32, num_steps=4, num_agents=4, modalities={
        "agents": ModalitySpec(feature_dim=7, num_elements=8, num_steps=3),
        "roadgraph": ModalitySpec(feature_dim=5, num_elements=9),
    })
    return ModelConfig(**{**base, **overrides})


CONFIGS = {
    "per_element": config(),
    "per_step": config(scene_encoding="per_step"),
    "latent": config(latent_queries=6),
}


def _trained_like(cfg: ModelConfig) -> MotionLM:
    """A model whose state projection is not zero (as after training), so that it matters."""
    torch.manual_seed(0)
    model = MotionLM(cfg).eval()
    with torch.no_grad():
        model.bind_state.weight.normal_(std=0.5)
    return model


def _permute_modeled(scene, agents: ModeledInputs, tokens, order):
    features, valid = scene["agents"]
    rows = torch.cat([order, torch.arange(len(order), features.shape[1])])
    scene = {**scene, "agents": (features[:, rows], valid[:, rows])}
    agents = ModeledInputs(*(x[:, order] for x in (agents.types, agents.valid, agents.is_av, agents.state)))
    return scene, agents, tokens[:, order]


@pytest.mark.parametrize("name", CONFIGS)
def test_permuting_modeled_agents_permutes_the_logits(name):
    cfg = CONFIGS[name]
    model = _trained_like(cfg)
    scene, agents, tokens = dummy_batch(cfg, batch=2)
    order = torch.tensor([2, 0, 3, 1])
    with torch.no_grad():
        base = model(scene, agents, tokens)
        permuted = model(*_permute_modeled(scene, agents, tokens, order))
    torch.testing.assert_close(permuted, base[:, order], rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", CONFIGS)
def test_swapping_only_scene_rows_changes_those_slots(name):
    cfg = CONFIGS[name]
    model = _trained_like(cfg)
    scene, agents, tokens = dummy_batch(cfg, batch=2)
    features, valid = scene["agents"]
    rows = torch.tensor([0, 2, 1, 3, 4, 5, 6, 7])
    swapped = {**scene, "agents": (features[:, rows], valid[:, rows])}
    with torch.no_grad():
        base, after = model(scene, agents, tokens), model(swapped, agents, tokens)
    change = (after - base).abs().amax(dim=(0, 2, 3))  # per slot
    assert change[1] > 1e-3 and change[2] > 1e-3


@pytest.mark.parametrize("name", CONFIGS)
def test_reordering_context_rows_changes_nothing(name):
    cfg = CONFIGS[name]
    model = _trained_like(cfg)
    scene, agents, tokens = dummy_batch(cfg, batch=2)
    features, valid = scene["agents"]
    rows = torch.tensor([0, 1, 2, 3, 7, 5, 4, 6])  # only the non-modeled rows move
    road, road_valid = scene["roadgraph"]
    shuffled = torch.randperm(road.shape[1], generator=torch.Generator().manual_seed(3))
    reordered = {"agents": (features[:, rows], valid[:, rows]), "roadgraph": (road[:, shuffled], road_valid[:, shuffled])}
    with torch.no_grad():
        torch.testing.assert_close(model(reordered, agents, tokens), model(scene, agents, tokens), rtol=0, atol=1e-5)


def _own_velocity_task(batch: int, generator: torch.Generator, cfg: ModelConfig):
    """Examples whose target token of each modeled agent is a function of that agent's own
    current speed bucket and heading sign, read from its scene row only: the state vectors are
    zero, the agent types are random and tell nothing."""
    agents_spec = cfg.modalities["agents"]
    rows, steps = agents_spec.num_elements, agents_spec.num_steps
    speed = torch.rand(batch, rows, generator=generator) * 4.0  # buckets of 1 m/s: 0..3
    heading = (torch.rand(batch, rows, generator=generator) - 0.5) * 2 * math.pi
    features = torch.zeros(batch, rows, steps, agents_spec.feature_dim)
    features[..., 0] = (speed * torch.cos(heading))[:, :, None]
    features[..., 1] = (speed * torch.sin(heading))[:, :, None]
    features[..., 2] = torch.cos(heading)[:, :, None]
    features[..., 3] = torch.sin(heading)[:, :, None]
    features[..., 4] = torch.randn(batch, rows, 1, generator=generator)  # noise feature
    scene = {"agents": (features, torch.ones(batch, rows, steps, dtype=torch.bool)),
             "roadgraph": (torch.randn(batch, 9, 1, 5, generator=generator), torch.ones(batch, 9, 1, dtype=torch.bool))}
    m = cfg.num_agents
    classes = 2 * speed[:, :m].long().clamp_max(3) + (heading[:, :m] > 0).long()  # 8 classes
    tokens = classes[:, :, None].expand(-1, -1, cfg.num_steps).contiguous()
    agents = ModeledInputs(types=torch.randint(1, 4, (batch, m), generator=generator),
                           valid=torch.ones(batch, m, dtype=torch.bool), is_av=torch.zeros(batch, m, dtype=torch.bool),
                           state=torch.zeros(batch, m, 6))
    return scene, agents, tokens


def _type_only_bound(agents: ModeledInputs, tokens: torch.Tensor, vocab: int) -> float:
    """Cross-entropy of the best predictor that knows only the agent's type: the conditional
    entropy H(token | type) measured on the data itself."""
    total = 0.0
    for t in agents.types.unique():
        picked = tokens[:, :, 0][agents.types == t]
        p = torch.bincount(picked, minlength=vocab).float() / picked.numel()
        total += picked.numel() * float(-(p[p > 0] * p[p > 0].log()).sum())
    return total / tokens[:, :, 0].numel()


@pytest.fixture()
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small matrices: threads only add contention
    yield
    torch.set_num_threads(threads)


def test_a_model_learns_a_future_only_its_own_scene_row_reveals(one_thread):
    # One step: no earlier token of the agent to copy, the scene row is the only source.
    cfg = config(num_steps=1, vocab_size=8, layers=1)
    torch.manual_seed(0)
    model = MotionLM(cfg)
    gen = torch.Generator().manual_seed(0)
    opt = torch.optim.AdamW(model.parameter_groups(0.0), lr=3e-3)
    for _ in range(150):
        scene, agents, tokens = _own_velocity_task(64, gen, cfg)
        loss = token_loss(model(scene, agents, tokens), tokens, torch.ones_like(tokens, dtype=torch.bool))
        opt.zero_grad()
        loss.backward()
        opt.step()
    scene, agents, tokens = _own_velocity_task(512, torch.Generator().manual_seed(99), cfg)
    with torch.no_grad():
        held_out = float(token_loss(model.eval()(scene, agents, tokens), tokens, torch.ones_like(tokens, dtype=torch.bool)))
    bound = _type_only_bound(agents, tokens, cfg.vocab_size)
    assert bound > 1.9  # ~log 8: the type says nothing
    # Measured: 0.35 nats bound vs 2.02 with the binding projection frozen at zero (bound 2.08).
    assert held_out < 0.35 * bound, (held_out, bound)


def test_state_vector_reaches_its_slot():
    cfg = config()
    model = _trained_like(cfg)
    scene, agents, tokens = dummy_batch(cfg, batch=2)
    state = agents.state.clone()
    state[:, 2] += 1.0
    with torch.no_grad():
        change = model(scene, dataclasses.replace(agents, state=state), tokens) - model(scene, agents, tokens)
    per_slot = change.abs().amax(dim=(0, 2, 3))
    assert per_slot[2] > 1e-3
    assert per_slot[2] > per_slot[[0, 1, 3]].max()  # its own slot moves most
