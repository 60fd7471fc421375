"""Rollout aggregation: NMS + k-means to K weighted modes, per agent (marginal) or joint."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motionscale.predict.aggregate import AggregationConfig, aggregate, aggregate_marginal, aggregate_rollouts
from motionscale.errors import ConfigError, SchemaError

T = 16


def _line(end_x, end_y, agents=1):
    """[M, T, 2] straight lines from the origin to (end_x, end_y)."""
    s = np.linspace(1.0 / T, 1.0, T)[:, None]
    return np.repeat((s * [end_x, end_y])[None], agents, axis=0)


def test_shapes_and_probabilities():
    rng = np.random.default_rng(0)
    rollouts = rng.normal(scale=5.0, size=(3, 64, 2, T, 2)).cumsum(axis=3)
    modes = aggregate_rollouts(rollouts, num_modes=6)
    assert modes.trajectories.shape == (3, 6, 2, T, 2) and modes.probabilities.shape == (3, 6)
    np.testing.assert_allclose(modes.probabilities.sum(axis=1), 1.0)
    assert np.all(np.diff(modes.probabilities, axis=1) <= 0) and modes.valid.all()


def test_identical_rollouts_give_one_dominant_mode():
    rollouts = np.broadcast_to(_line(30, 2, agents=3), (1, 50, 3, T, 2))
    modes = aggregate_rollouts(rollouts, num_modes=6)
    np.testing.assert_allclose(modes.probabilities[0], [1, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(modes.trajectories[0, 0], _line(30, 2, agents=3))


def test_two_clusters_are_found_with_their_shares():
    rng = np.random.default_rng(1)
    straight = _line(40, 0) + rng.normal(scale=0.2, size=(70, 1, T, 2))
    left = _line(25, 25) + rng.normal(scale=0.2, size=(30, 1, T, 2))
    rollouts = np.concatenate([left, straight])[None]
    modes = aggregate_rollouts(rollouts, num_modes=2)
    np.testing.assert_allclose(modes.probabilities[0], [0.7, 0.3])
    np.testing.assert_allclose(modes.trajectories[0, 0], straight.mean(axis=0), atol=1e-9)
    np.testing.assert_allclose(modes.trajectories[0, 1], left.mean(axis=0), atol=1e-9)


def test_nms_picks_the_densest_rollout_first():
    # Endpoints at x = 0, 2, 4, 10: with a 2.3 m threshold only the rollout at 2 covers three.
    rollouts = np.stack([_line(x, 0) for x in (0.0, 2.0, 4.0, 10.0)])[None]
    modes = aggregate_rollouts(rollouts, num_modes=2, aggregation=AggregationConfig(iterations=0))
    np.testing.assert_allclose(modes.trajectories[0, :, 0, -1], [[2.0, 0.0], [10.0, 0.0]])
    np.testing.assert_allclose(modes.probabilities[0], [0.75, 0.25])


def test_joint_coverage_needs_every_agent_within_the_threshold():
    # Agent 0 agrees in all rollouts; agent 1 splits 5 m apart: two joint modes, not one.
    a = np.concatenate([_line(20, 0), _line(0, 20)])
    b = np.concatenate([_line(20, 0), _line(5, 20)])
    rollouts = np.stack([a] * 6 + [b] * 4)[None]
    modes = aggregate_rollouts(rollouts, num_modes=3)
    np.testing.assert_allclose(modes.probabilities[0], [0.6, 0.4, 0.0])
    wide = aggregate_rollouts(rollouts, num_modes=3,
                              aggregation=AggregationConfig(threshold=6.0, iterations=0))
    # One centre covers all; the next one goes to the farthest rollout, so the split survives.
    np.testing.assert_allclose(wide.probabilities[0], [0.6, 0.4, 0.0])
    np.testing.assert_allclose(wide.trajectories[0, 0], a)


def test_fewer_rollouts_than_modes_are_padded():
    rollouts = np.stack([_line(10, 0), _line(0, 10), _line(10, 0)])[None]
    modes = aggregate_rollouts(rollouts, num_modes=6)
    np.testing.assert_array_equal(modes.valid[0], [True, True, True, False, False, False])
    np.testing.assert_allclose(modes.probabilities[0], [2 / 3, 1 / 3, 0, 0, 0, 0])
    np.testing.assert_allclose(modes.trajectories[0, 3:], np.repeat(modes.trajectories[0, :1], 3, axis=0))


def test_invalid_agents_are_ignored():
    rng = np.random.default_rng(2)
    rollouts = np.concatenate([np.stack([_line(30, 0)] * 8), np.stack([_line(0, 30)] * 2)])[None]
    rollouts = np.concatenate([rollouts, rng.normal(scale=100, size=(1, 10, 1, T, 2))], axis=2)
    rollouts[0, 3, 1] = np.nan
    modes = aggregate_rollouts(rollouts, agent_valid=np.array([[True, False]]), num_modes=2)
    np.testing.assert_allclose(modes.probabilities[0], [0.8, 0.2])
    assert np.all(modes.trajectories[0, :, 1] == 0.0)


def test_bad_arguments():
    with pytest.raises(SchemaError, match="rollouts"):
        aggregate_rollouts(np.zeros((2, 3, T, 2)))
    with pytest.raises(SchemaError, match="agent_valid"):
        aggregate_rollouts(np.zeros((1, 3, 2, T, 2)), agent_valid=np.ones((1, 3), bool))
    with pytest.raises(ConfigError, match="aggregation.threshold"):
        AggregationConfig(threshold=0.0)
    with pytest.raises(ConfigError, match="aggregation.iterations"):
        AggregationConfig(iterations=-1)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 40), st.integers(1, 8), st.integers(0, 3), st.integers(0, 2**31 - 1))
def test_probabilities_are_shares_of_the_rollouts(num_rollouts, num_modes, iterations, seed):
    rng = np.random.default_rng(seed)
    rollouts = rng.normal(scale=3.0, size=(2, num_rollouts, 2, T, 2)).cumsum(axis=3)
    modes = aggregate_rollouts(rollouts, num_modes=num_modes, aggregation=AggregationConfig(iterations=iterations))
    assert modes.trajectories.shape == (2, num_modes, 2, T, 2)
    np.testing.assert_allclose(modes.probabilities.sum(axis=1), 1.0)
    counts = modes.probabilities * num_rollouts
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    assert modes.valid.sum(axis=1).tolist() == [min(num_modes, num_rollouts)] * 2
    assert np.all(modes.probabilities[~modes.valid] == 0)


@settings(max_examples=20, deadline=None)
@given(st.floats(-2e4, 2e4), st.floats(-2e4, 2e4), st.integers(0, 2**31 - 1))
def test_world_position_does_not_matter(ox, oy, seed):
    """WOMD coordinates are kilometres from the origin; float32 rollouts there aggregate as at 0.

    Two well-separated clusters and two modes: asking for a third mode would split one cluster
    at an arbitrary point, which float32 rounding of the input may legitimately move."""
    rng = np.random.default_rng(seed)
    local = np.concatenate([_line(30, 0) + rng.normal(scale=0.3, size=(40, 1, T, 2)),
                            _line(20, 15) + rng.normal(scale=0.3, size=(24, 1, T, 2))])[None]
    at_origin = aggregate_rollouts(local.astype(np.float32), num_modes=2)
    far = aggregate_rollouts((local + [ox, oy]).astype(np.float32), num_modes=2)
    np.testing.assert_allclose(far.probabilities, at_origin.probabilities)
    np.testing.assert_allclose(far.trajectories - [ox, oy], at_origin.trajectories, atol=0.05)


def _independent_agents(seed: int = 0):
    """100 rollouts of two agents whose futures are independent: agent 0 turns left (60 rollouts)
    or right (40), agent 1 goes on (50, every even rollout) or stops (50); 0.1 m noise."""
    rng = np.random.default_rng(seed)
    left, right, on, stop = _line(20, 15)[0], _line(20, -15)[0], _line(30, 0)[0], _line(2, 0)[0]
    agent0 = np.stack([left if r < 60 else right for r in range(100)])
    agent1 = np.stack([on if r % 2 == 0 else stop for r in range(100)])
    rollouts = np.stack([agent0, agent1], axis=1)[None] + rng.normal(0, 0.1, (1, 100, 2, T, 2))
    return rollouts, {0: (left, right), 1: (on, stop)}


def test_marginal_modes_recover_each_agents_own_clusters():
    rollouts, clusters = _independent_agents()
    modes = aggregate_marginal(rollouts, num_modes=2)
    assert modes.trajectories.shape == (1, 2, 2, T, 2) and not modes.joint
    np.testing.assert_allclose(modes.probabilities[0, 0], [0.6, 0.4])
    np.testing.assert_allclose(modes.probabilities[0, 1], [0.5, 0.5])
    for agent, (first, second) in clusters.items():
        found = modes.trajectories[0, agent]
        # Each mode is its cluster's mean: within the noise of 50 samples of 0.1 m.
        assert {tuple(np.round(found[k, -1])) for k in range(2)} == {tuple(first[-1]), tuple(second[-1])}
        assert min(np.abs(found - first).max(axis=(1, 2))) < 0.1 and min(np.abs(found - second).max(axis=(1, 2))) < 0.1


def test_joint_modes_cannot_separate_independent_agents():
    # Two joint modes for four equally real joint outcomes: some agent's cluster gets lost or merged,
    # which is why per-agent metrics use marginal modes.
    rollouts, _ = _independent_agents()
    joint = aggregate(rollouts, num_modes=2, aggregation=AggregationConfig(kind="joint"))
    assert joint.joint and joint.trajectories.shape == (1, 2, 2, T, 2)
    np.testing.assert_allclose(joint.probabilities[0, 0], joint.probabilities[0, 1])  # one p per joint mode
    marginal = aggregate(rollouts, num_modes=2)
    assert not np.allclose(joint.probabilities, marginal.probabilities)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 30), st.integers(1, 8), st.integers(0, 3), st.integers(0, 2**31 - 1))
def test_joint_and_marginal_agree_for_one_agent(num_rollouts, num_modes, iterations, seed):
    rollouts = np.random.default_rng(seed).normal(0, 5, (3, num_rollouts, 1, T, 2))
    marginal = aggregate(rollouts, num_modes=num_modes, aggregation=AggregationConfig(iterations=iterations))
    joint = aggregate(rollouts, num_modes=num_modes, aggregation=AggregationConfig(iterations=iterations, kind="joint"))
    np.testing.assert_array_equal(marginal.trajectories, joint.trajectories)
    np.testing.assert_array_equal(marginal.probabilities, joint.probabilities)
    np.testing.assert_array_equal(marginal.valid, joint.valid)


def test_marginal_leaves_invalid_agents_out():
    rollouts, _ = _independent_agents()
    rollouts[:, :, 1] = np.nan  # an absent agent need not be finite
    modes = aggregate_marginal(rollouts, agent_valid=np.array([[True, False]]), num_modes=2)
    np.testing.assert_allclose(modes.probabilities[0, 0], [0.6, 0.4])
    assert np.all(modes.trajectories[0, 1] == 0.0)


def test_unknown_aggregation_is_refused():
    with pytest.raises(ConfigError, match="aggregation.kind"):
        AggregationConfig(kind="pairs")


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 40), st.integers(1, 3), st.integers(1, 8), st.floats(0.5, 6.0), st.integers(0, 2**31 - 1))
def test_batched_and_incremental_nms_pick_the_same_rollouts(num_rollouts, num_agents, num_modes, threshold, seed):
    from motionscale.predict.aggregate import _nms_batched, _nms_incremental

    # Coarse grid endpoints make exact ties and exactly-at-threshold distances common.
    endpoints = np.random.default_rng(seed).integers(-4, 5, (3, num_rollouts, num_agents, 2)).astype(np.float64)
    k = min(num_modes, num_rollouts)
    np.testing.assert_array_equal(_nms_batched(endpoints, threshold, k), _nms_incremental(endpoints, threshold, k))
