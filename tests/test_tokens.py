"""The Verlet delta tokenizer: grid round trip, greedy error bounds, masks, clipping, the CLI."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.errors import ConfigError
from motionscale.tokens import TokenizerConfig, VerletTokenizer, motion_targets, previous_displacement
from motionscale.tokens.check import check_scenes

TOK = VerletTokenizer()
BIN = TOK.config.bin_size


def rotate(vectors: np.ndarray, heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * vectors[..., 0] - s * vectors[..., 1], s * vectors[..., 0] + c * vectors[..., 1]], axis=-1)


def to_agent_frame(world: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    return rotate(world - origin, -heading)


def test_default_vocabulary_and_grid():
    cfg = TokenizerConfig()
    assert cfg.vocab_size == 169 and cfg.same_delta_token == 84
    values = cfg.bin_values()
    assert values.shape == (128,) and values[0] == -18.0 and values[cfg.zero_index] == 0.0
    np.testing.assert_allclose(np.diff(values), 36.0 / 128)
    offsets = TOK.token_offsets(np.arange(169))
    assert offsets.min() == -6 and offsets.max() == 6
    np.testing.assert_array_equal(TOK.token_offsets(84), [0, 0])
    np.testing.assert_array_equal(TOK.offsets_to_tokens(offsets), np.arange(169))
    with pytest.raises(ValueError):
        TOK.token_offsets(np.array([169]))


@pytest.mark.parametrize("changes", [{"num_bins": 1}, {"delta_range": -1.0}, {"max_offset": 128},
                                     {"steps_per_second": 0.0}, {"frame": "ego"}])
def test_bad_config_is_a_config_error(changes):
    with pytest.raises(ConfigError):
        TokenizerConfig(**changes)


@st.composite
def grid_trajectories(draw, frame: str = "agent"):
    """A trajectory exactly on the token grid: start index, offsets within reach, a pose."""
    steps = draw(st.integers(1, 22))
    start = np.array(draw(st.lists(st.integers(10, 117), min_size=2, max_size=2)))
    offsets = np.array(draw(st.lists(st.lists(st.integers(-6, 6), min_size=2, max_size=2), min_size=steps, max_size=steps)))
    index = start + np.cumsum(offsets, axis=0)
    if index.min() < 0 or index.max() > 127:
        offsets = np.zeros_like(offsets)
        index = start + np.zeros_like(offsets)
    origin = np.array(draw(st.lists(st.floats(-5e3, 5e3), min_size=2, max_size=2)))
    heading = draw(st.floats(-np.pi, np.pi)) if frame == "agent" else 0.0
    local = np.cumsum((index - 64) * BIN, axis=0)
    world = rotate(local, heading) + origin
    previous = rotate((start - 64) * BIN, heading)
    return world, origin, heading, previous, offsets, start


@settings(max_examples=150, deadline=None)
@given(grid_trajectories())
def test_grid_trajectories_round_trip_exactly(case):
    world, origin, heading, previous, offsets, start = case
    enc = TOK.encode(world, np.ones(len(world), bool), origin, np.float64(heading), previous)
    np.testing.assert_array_equal(enc.initial_index, start)
    np.testing.assert_array_equal(enc.tokens, TOK.offsets_to_tokens(offsets))
    assert not enc.clipped.any() and enc.valid.all()
    decoded = TOK.decode(enc.tokens, origin, np.float64(heading), enc.initial_index)
    np.testing.assert_allclose(decoded, world, atol=1e-6)
    np.testing.assert_array_equal(decoded, enc.reconstruction)


@settings(max_examples=60, deadline=None)
@given(grid_trajectories(frame="input"))
def test_input_frame_round_trip(case):
    world, origin, _, previous, offsets, _ = case
    tok = VerletTokenizer(TokenizerConfig(frame="input"))
    # The heading must be ignored in the input frame.
    enc = tok.encode(world, np.ones(len(world), bool), origin, np.float64(1.0), previous)
    np.testing.assert_array_equal(enc.tokens, tok.offsets_to_tokens(offsets))
    np.testing.assert_allclose(tok.decode(enc.tokens, origin, np.float64(2.0), enc.initial_index), world, atol=1e-6)


def smooth_batch(rng: np.random.Generator, shape: tuple[int, ...], steps: int = 16):
    """Trajectories at 2 Hz with speed <= 20 m/s, |accel| <= 3 m/s^2, |yaw rate| <= 0.2 rad/s:
    total acceleration stays under the 6.75 m/s^2 one token can follow (6 bins per 0.5 s^2)."""
    t = np.arange(1, steps + 1) * 0.5
    speed0 = rng.uniform(0, 20, shape)
    accel = rng.uniform(-3, 3, shape)
    yaw_rate = rng.uniform(-0.2, 0.2, shape)
    heading0 = rng.uniform(-np.pi, np.pi, shape)
    origin = rng.uniform(-1e3, 1e3, shape + (2,))
    heading = heading0[..., None] + yaw_rate[..., None] * t
    speed = np.clip(speed0[..., None] + accel[..., None] * t, 0, 20)
    step = 0.5 * speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    world = origin[..., None, :] + np.cumsum(step, axis=-2)
    previous = 0.5 * speed0[..., None] * np.stack([np.cos(heading0), np.sin(heading0)], axis=-1)
    return world, origin, heading0, previous


def test_greedy_error_is_bounded_by_half_a_bin_per_axis_and_does_not_accumulate():
    rng = np.random.default_rng(0)
    world, origin, heading, previous = smooth_batch(rng, (32, 8))
    enc = TOK.encode(world, np.ones(world.shape[:-1], bool), origin, heading, previous)
    assert not enc.clipped.any()
    # Measure per axis in each agent's frame, where the grid lives.
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    d = enc.reconstruction - world
    along, across = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    assert np.abs(along).max() <= BIN / 2 + 1e-9 and np.abs(across).max() <= BIN / 2 + 1e-9
    norm = np.linalg.norm(d, axis=-1)
    assert norm.max() <= BIN / np.sqrt(2) + 1e-9 and norm[..., -1].mean() < 0.12
    np.testing.assert_array_equal(TOK.decode(enc.tokens, origin, heading, enc.initial_index), enc.reconstruction)


def test_a_jump_is_clipped_and_the_reconstruction_catches_up():
    steps = 16
    local = np.stack([np.arange(1, steps + 1) * 5.0, np.zeros(steps)], axis=-1)
    local[6:, 1] += 6.0  # a 6 m sideways jump at step 7: more than one token's +-6 bins (1.7 m)
    enc = TOK.encode(local, np.ones(steps, bool), np.zeros(2), np.float64(0.0), np.array([5.0, 0.0]))
    assert enc.clipped[6] and not enc.clipped[:6].any()
    err = np.linalg.norm(enc.reconstruction - local, axis=-1)
    assert err[:6].max() <= BIN / np.sqrt(2) + 1e-9 and err[6] > 1.0
    assert err[-4:].max() <= BIN / np.sqrt(2) + 1e-9  # no lasting drift


def test_invalid_steps_are_masked_and_bridged():
    steps = 16
    local = np.stack([np.arange(1, steps + 1) * 4.0, np.zeros(steps)], axis=-1)
    valid = np.ones(steps, bool)
    valid[4:9] = False  # a gap
    valid[13:] = False  # trailing loss of track
    noisy = np.where(valid[:, None], local, np.nan)
    enc = TOK.encode(noisy, valid, np.zeros(2), np.float64(0.0), np.array([4.0, 0.0]))
    np.testing.assert_array_equal(enc.valid, valid)
    assert np.isfinite(enc.reconstruction).all()
    err = np.linalg.norm(enc.reconstruction - local, axis=-1)
    # The gap is bridged by interpolation, so steps right after it are as good as any.
    assert err[valid].max() <= BIN / np.sqrt(2) + 1e-9
    # After the last valid step the reconstruction coasts with "same delta".
    assert (enc.tokens[13:] == TOK.config.same_delta_token).all()
    assert not enc.clipped[~valid].any()


def test_agent_absent_at_the_current_step_is_fully_masked():
    world = np.full((2, 4, 2), np.nan)
    world[0] = [[1, 0], [2, 0], [3, 0], [4, 0]]
    current = np.array([[0.0, 0.0], [np.nan, np.nan]])
    enc = TOK.encode(world, np.ones((2, 4), bool), current, np.array([0.0, np.nan]),
                     np.array([[1.0, 0.0], [np.nan, np.nan]]), current_valid=np.array([True, False]))
    assert enc.valid[0].all() and not enc.valid[1].any()
    assert np.isfinite(enc.reconstruction).all()
    np.testing.assert_array_equal(enc.tokens[1], 84)


def test_previous_displacement_prefers_observed_then_velocity_then_zero():
    xy = np.zeros((3, 11, 2))
    xy[:, :, 0] = np.arange(11) * 1.0  # 10 m/s along x, observed positions
    velocity = np.tile([[[7.0, 1.0]]], (3, 11, 1))  # deliberately inconsistent with xy
    valid = np.ones((3, 11), bool)
    valid[1, :8] = False  # appeared 0.2 s ago: no position 0.5 s back
    valid[2, 10] = False  # gone at the current step
    delta = previous_displacement(xy, velocity, valid, 10, 5, 0.1)
    np.testing.assert_allclose(delta, [[5.0, 0.0], [3.5, 0.5], [0.0, 0.0]])


def test_motion_targets_sample_at_the_action_rate_and_mask_past_the_end():
    xy = np.zeros((1, 30, 2))
    xy[0, :, 0] = np.arange(30)
    heading = np.zeros((1, 30))
    targets = motion_targets(xy, heading, np.zeros((1, 30, 2)), np.ones((1, 30), bool), 10, 5, 5, 0.1)
    np.testing.assert_array_equal(targets.future_xy[0, :3, 0], [15, 20, 25])
    np.testing.assert_array_equal(targets.future_valid[0], [True, True, True, False, False])
    np.testing.assert_array_equal(targets.previous_delta[0], [5.0, 0.0])


def test_decode_clips_indices_into_the_grid():
    tokens = np.full(30, TOK.offsets_to_tokens(np.array([6, 0])))  # +6 bins every step
    out = TOK.decode(tokens, np.zeros(2), np.float64(0.0), np.array([64, 64]))
    steps = np.diff(np.concatenate([[[0.0, 0.0]], out]), axis=0)
    assert steps[:, 0].max() == pytest.approx(TOK.config.bin_values()[-1])


def test_torch_decode_matches_numpy():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    tokens = rng.integers(0, 169, (3, 8, 16))
    xy = rng.uniform(-100, 100, (3, 8, 2))
    heading = rng.uniform(-3, 3, (3, 8))
    index = rng.integers(20, 100, (3, 8, 2))
    expected = TOK.decode(tokens, xy, heading, index)
    got = TOK.decode_torch(torch.from_numpy(tokens), torch.from_numpy(xy), torch.from_numpy(heading), torch.from_numpy(index))
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-9)


def test_real_womd_scenes_meet_the_error_goal(womd_scenario_path, womd_scenario_input_path, womd_tf_example_path):
    from motionscale.data.sources import read_scenes

    paths = [womd_scenario_path, womd_scenario_input_path, womd_tf_example_path]
    report = check_scenes(read_scenes(paths), TokenizerConfig(), 16)
    assert report["scenes"] == 3 and report["agents"] > 150
    eight = report["horizons"]["8s"]
    assert eight["n"] > 50 and eight["mean"] < 0.1 and eight["p99"] < 0.25
    assert report["horizons"]["last"]["n"] == report["agents"]
    assert report["clipped_fraction"] < 0.01


def run_cli(argv: list[str]) -> int:
    from motionscale.tokens.commands import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_json_keys(womd_scenario_path, capsys):
    assert run_cli(["tokens", "check", str(womd_scenario_path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert {"agents", "horizons", "clipped_fraction"} <= set(report)
    assert set(report["horizons"]) == {"3s", "5s", "8s", "last"}
    for stats in report["horizons"].values():
        assert {"mean", "p99", "max"} <= set(stats)
        assert stats["mean"] <= stats["p99"] <= stats["max"] < 0.25
    assert report["agents"] > 0


def test_cli_table(womd_scenario_path, capsys):
    assert run_cli(["tokens", "check", str(womd_scenario_path), "--preset", "paper"]) == 0
    out = capsys.readouterr().out
    assert "22 tokens" in out and "8s" in out and "clipped steps" in out
