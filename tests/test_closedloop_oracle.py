"""The execution-path oracle (``--planner log-tokens``) and the executed heading's kinematic limit.

The oracle plans the logged AV future through the learned planner's path (tokens, frames,
replanning, the 0.1 s spline execution): where it tracks the log, a learned planner's failure is
the model's, not the plumbing's.
"""

from __future__ import annotations

import numpy as np
import pytest

from motionscale.closedloop.evaluation import make_planner
from motionscale.closedloop.settings import SimSettings
from motionscale.closedloop.simulator import (MAX_CURVATURE, LogAgents, LogTokensPlanner, TokenPlanner,
                                              ModelPlanner, run_scenario, state_from)
from motionscale.data.scene import State

EIGHT_SECONDS = 80


def _deviation(world) -> np.ndarray:
    steps = slice(world.start, world.step + 1)
    return np.hypot(*(world.state[world.ego, steps, :2] - world.log.tracks.state[world.ego, steps, :2]).T)


def test_the_oracle_tracks_a_real_womd_log_within_30_cm(womd_scenario_path):
    from motionscale.data.sources import read_scenes

    scene = next(iter(read_scenes([womd_scenario_path])))
    oracle, pad = make_planner("log-tokens", SimSettings(), 0.0, load_model=None)
    outcome, world = run_scenario(scene, oracle, LogAgents(), SimSettings(), pad=pad)
    assert outcome.end == "completed" and not outcome.failed
    assert world.step - world.start == EIGHT_SECONDS
    assert _deviation(world).max() < 0.3
    assert outcome.progress == pytest.approx(outcome.logged_progress, abs=0.3)


def test_the_oracle_tracks_sumo_logs_within_30_cm_over_8_s(tmp_path):
    pytest.importorskip("libsumo")
    from motionscale.data.sources import read_scenes
    from motionscale.synth.engine import SynthConfig, generate_dataset

    generate_dataset(SynthConfig(scenarios=4, seed=5, segment_seconds=10.0, shard_size=4), tmp_path,
                     show_progress=False)
    settings = SimSettings(seconds=8.0)
    oracle, pad = make_planner("log-tokens", settings, 0.0, load_model=None)
    moved = 0.0
    for scene in read_scenes([tmp_path]):
        outcome, world = run_scenario(scene, oracle, LogAgents(), settings, pad=pad)
        assert _deviation(world)[:EIGHT_SECONDS + 1].max() < 0.3, scene.scenario_id
        moved += outcome.logged_progress
    assert moved > 10.0  # the scenes hold motion to track, not only standing AVs


def test_the_oracle_runs_the_learned_planners_path():
    """One execution path: the oracle and the model planner differ only in where tokens come from."""
    assert issubclass(LogTokensPlanner, TokenPlanner) and issubclass(ModelPlanner, TokenPlanner)
    assert LogTokensPlanner.act is ModelPlanner.act is TokenPlanner.act


def test_the_executed_heading_turns_at_most_the_curvature_limit_times_the_distance():
    previous = np.zeros(9)
    previous[State.HEADING] = 0.3
    # A creeping plan whose velocity points sideways (quantized tokens at walking pace).
    state = state_from(previous, np.array([0.05, 0.0]), np.array([0.0, 0.6]))
    assert abs(state[State.HEADING] - 0.3) == pytest.approx(MAX_CURVATURE * 0.05)
    # Standing still: the heading stays whatever the velocity's direction.
    assert state_from(previous, np.zeros(2), np.array([-0.3, 0.2]))[State.HEADING] == pytest.approx(0.3)
    # Reversing: a velocity against the heading keeps the heading (no half turn on the spot).
    back = np.array([-np.cos(0.3), -np.sin(0.3)])
    assert state_from(previous, 2.0 * back, 20.0 * back)[State.HEADING] == pytest.approx(0.3)
    # Far enough along, the heading follows the velocity.
    ahead = np.array([np.cos(1.0), np.sin(1.0)])
    assert state_from(previous, 10.0 * ahead, 10.0 * ahead)[State.HEADING] == pytest.approx(1.0)
