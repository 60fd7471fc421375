"""Nucleus sampling and cached joint rollouts."""

import dataclasses

import numpy as np
import pytest
import torch

from motionscale.errors import ConfigError
from motionscale.model import ModelConfig, MotionLM
from motionscale.model.accounting import dummy_batch
from motionscale.predict.sampling import SamplingConfig, _nucleus_token_cpu, sample_rollouts, top_p_sample


def test_top_p_keeps_the_nucleus_only():
    logits = torch.log(torch.tensor([[0.5, 0.3, 0.15, 0.05]])).repeat(4000, 1)
    g = torch.Generator().manual_seed(0)
    tokens = top_p_sample(logits, SamplingConfig(top_p=0.8), g)
    counts = torch.bincount(tokens, minlength=4).float() / tokens.numel()
    # nucleus {0, 1} (mass 0.8), renormalised to 0.625 / 0.375
    assert counts[2] == 0 and counts[3] == 0
    assert counts[0] == pytest.approx(0.625, abs=0.03)


def test_top_p_one_follows_the_softmax():
    probs = torch.tensor([0.1, 0.2, 0.3, 0.4])
    tokens = top_p_sample(torch.log(probs).repeat(20000, 1), SamplingConfig(top_p=1.0), torch.Generator().manual_seed(1))
    freq = torch.bincount(tokens, minlength=4).float() / tokens.numel()
    torch.testing.assert_close(freq, probs, atol=0.015, rtol=0)


def test_tiny_top_p_or_temperature_is_greedy():
    logits = torch.randn(50, 169, generator=torch.Generator().manual_seed(2))
    assert torch.equal(top_p_sample(logits, SamplingConfig(top_p=1e-6)), logits.argmax(-1))
    assert torch.equal(top_p_sample(logits, SamplingConfig(temperature=1e-4)), logits.argmax(-1))


def _full_sort_top_p(logits, top_p, uniform):
    """The nucleus rule by the book: sort every row, keep tokens whose preceding mass < top_p,
    invert the CDF of the kept tokens in that order."""
    probs, order = torch.softmax(logits.float(), dim=-1).sort(dim=-1, descending=True)
    probs = probs * ((probs.cumsum(dim=-1) - probs) < top_p)
    cdf = probs.cumsum(dim=-1)
    index = torch.searchsorted(cdf, uniform[:, None] * cdf[:, -1:], right=True).clamp_max(cdf.shape[-1] - 1)
    return order.gather(-1, index)[:, 0]


@pytest.mark.parametrize("top_p", [0.5, 0.95])
def test_top_p_on_cpu_gives_the_tokens_of_the_full_sort(top_p):
    # Peaked rows (a nucleus of a few tokens), flat rows (most of the vocabulary) and both mixed;
    # the CPU path sorts probabilities without their permutation and must land on the same token.
    g = torch.Generator().manual_seed(3)
    scale = torch.cat([torch.full((300,), 12.0), torch.full((300,), 0.3), torch.rand(400, generator=g) * 12])
    for rows in (slice(0, 300), slice(300, 600), slice(0, 1000)):
        logits = (torch.randn(1000, 169, generator=g) * scale[:, None])[rows]
        uniform = torch.rand(logits.shape[0], generator=g)
        assert torch.equal(top_p_sample(logits, SamplingConfig(top_p=top_p), uniform=uniform),
                           _full_sort_top_p(logits, top_p, uniform))


def test_rollouts_are_deterministic_and_shaped():
    cfg = ModelConfig(layers=1, width=32, num_steps=5)
    model = MotionLM(cfg)
    scene, agents, _ = dummy_batch(cfg, batch=2)
    run = lambda seed: sample_rollouts(model, scene, agents, 6, generator=torch.Generator().manual_seed(seed))
    a, b, c = run(0), run(0), run(1)
    assert a.shape == (2, 6, cfg.num_agents, 5)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert int(a.min()) >= 0 and int(a.max()) < cfg.vocab_size


@pytest.mark.parametrize("kwargs", [dict(top_p=0.0), dict(top_p=1.5), dict(temperature=0.0)])
def test_bad_sampling_config(kwargs):
    with pytest.raises(ConfigError):
        SamplingConfig(**kwargs)


def test_rollouts_are_nested_whatever_r_and_chunks():
    cfg = ModelConfig(layers=1, width=32, num_steps=5)
    torch.manual_seed(0)
    model = MotionLM(cfg)
    scene, agents, _ = dummy_batch(cfg, batch=2)
    run = lambda n, g: sample_rollouts(model, scene, agents, n, generator=g)  # noqa: E731
    whole = run(7, torch.Generator().manual_seed(3))
    assert torch.equal(run(3, torch.Generator().manual_seed(3)), whole[:, :3])
    g = torch.Generator().manual_seed(3)
    assert torch.equal(torch.cat([run(3, g), run(4, g)], dim=1), whole)  # as the predictor chunks them


def _two_pass_top_p(probs, top_p, uniform):
    """The nucleus rule in float32 as first written: sort, keep the tokens whose preceding mass is
    below top_p, a second cumulative sum over the kept ones, invert it."""
    ranked = np.sort(probs, axis=-1)[:, ::-1]
    kept = np.where(np.cumsum(ranked, axis=-1) - ranked < top_p, ranked, np.float32(0))
    cdf = np.cumsum(kept, axis=-1)
    index = np.minimum((cdf <= uniform[:, None] * cdf[:, -1:]).sum(axis=-1), probs.shape[-1] - 1)
    return np.argmax(probs == ranked[np.arange(probs.shape[0]), index][:, None], axis=-1)


@pytest.mark.parametrize("top_p", [1e-6, 0.3, 0.9, 0.95, 0.999])
def test_one_pass_nucleus_is_the_two_pass_rule_bit_for_bit(top_p):
    # The fast path reads the nucleus' CDF off the one cumulative sum: the same float32 sums, so
    # the same token even where the uniform falls exactly on a boundary of the CDF.
    g = torch.Generator().manual_seed(4)
    logits = torch.randn(3000, 169, generator=g) * torch.rand(3000, 1, generator=g) * 12
    logits[::3, 1::7] = logits[::3, :1]  # exact ties
    logits[1::3, 10:40] = 0.0
    probs = torch.softmax(logits, dim=-1).numpy()
    ranked = np.sort(probs, axis=-1)[:, ::-1]
    kept = np.where(np.cumsum(ranked, axis=-1) - ranked < top_p, ranked, np.float32(0))
    cdf = np.cumsum(kept, axis=-1)
    rows = np.arange(probs.shape[0])
    at = torch.randint(0, 8, (probs.shape[0],), generator=g).numpy()
    on_boundary = np.minimum(cdf[rows, at] / cdf[:, -1], np.float32(1 - 2**-24)).astype(np.float32)
    for uniform in (torch.rand(probs.shape[0], generator=g).numpy(), on_boundary):
        assert np.array_equal(_nucleus_token_cpu(probs, top_p, uniform), _two_pass_top_p(probs, top_p, uniform))


def _decode(model, state, uniform):
    """Logits and top-p tokens of every step of ``state``, the uniforms ``[B', T, M]`` given."""
    logits, tokens, previous = [], [], None
    for t in range(model.cfg.num_steps):
        logits.append(model.decode_step(state, previous))
        previous = top_p_sample(logits[-1], SamplingConfig(), uniform=uniform[:, t])
        tokens.append(previous)
    return torch.stack(logits), torch.stack(tokens)


def _small_model():
    torch.manual_seed(0)
    return MotionLM(ModelConfig(layers=2, width=32, num_steps=5)).eval()


def test_an_all_valid_scene_decodes_without_the_cross_mask_to_the_masked_logits():
    model = _small_model()
    scene, agents, _ = dummy_batch(model.cfg, batch=2)
    rollouts = 16
    uniform = torch.rand(2 * rollouts, model.cfg.num_steps, model.cfg.num_agents, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        encoding = model.encode(scene)
        unmasked = model.start_decode(encoding, agents, rollouts)
        assert unmasked.cross_mask is None
        masked = dataclasses.replace(model.start_decode(encoding, agents, rollouts),
                                     cross_mask=encoding.valid[:, None, None, :])
        logits, tokens = _decode(model, unmasked, uniform)
        masked_logits, masked_tokens = _decode(model, masked, uniform)
    assert torch.equal(logits, masked_logits) and torch.equal(tokens, masked_tokens)


def test_invalid_scene_tokens_stay_masked_in_the_sampler():
    model = _small_model()
    scene, agents, _ = dummy_batch(model.cfg, batch=2)
    features, valid = scene["roadgraph"]
    valid = valid.clone()
    valid[0, 3:9] = False
    changed = features.clone()
    changed[0, 3:9] = torch.randn(changed[0, 3:9].shape, generator=torch.Generator().manual_seed(6)) * 100
    run = lambda rows: sample_rollouts(model, {**scene, "roadgraph": (rows, valid)}, agents, 16,  # noqa: E731
                                       generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        assert model.start_decode(model.encode({**scene, "roadgraph": (features, valid)}), agents, 2).cross_mask is not None
    assert torch.equal(run(features), run(changed))
    # the same change to valid rows moves the samples: the check above can see the scene
    valid[:] = True
    assert not torch.equal(run(features), run(changed))


def test_sampling_runs_without_dropout_and_leaves_the_modes_as_they_were():
    torch.manual_seed(0)
    model = MotionLM(ModelConfig(layers=1, width=32, num_steps=5, dropout=0.5))
    scene, agents, _ = dummy_batch(model.cfg)
    run = lambda: sample_rollouts(model, scene, agents, 8, generator=torch.Generator().manual_seed(0))  # noqa: E731
    model.eval()
    evaluated = run()
    assert not any(module.training for module in model.modules())
    model.train()
    assert torch.equal(run(), evaluated)
    assert all(module.training for module in model.modules())
