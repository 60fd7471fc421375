"""Alpha calibration by bisection: the search on synthetic more/less counts (no simulation), what
calibration.json records, and `sim calibrate`'s default search end to end on a baseline."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from motionscale.closedloop.calibration import (MAX_EVALUATIONS, AlphaSearch, CalibrationPoint, bisect_alpha,
                                                calibrate_alpha, choose_alpha)
from motionscale.errors import ConfigError
from motionscale.study.analyses.closedloop import ClosedLoopSettings


class Recorder:
    """``evaluate_at`` over ``counts(alpha) -> (more, less)``, remembering every alpha asked for."""

    def __init__(self, counts):
        self.counts = counts
        self.asked: list[float] = []

    def __call__(self, alpha: float) -> CalibrationPoint:
        self.asked.append(alpha)
        more, less = self.counts(alpha)
        return CalibrationPoint(alpha, more, less, more + less)


def _step(crossing: float):
    """A monotone step: 2 more / 6 less below ``crossing``, 12 / 6 from it on (ratio 0.38 -> 1.92)."""
    return lambda alpha: (12 if alpha >= crossing else 2, 6)


@pytest.mark.parametrize("evaluations", [3, 6, 10])
@pytest.mark.parametrize("crossing", [0.01, 0.3, 1.37, 2.0, 3.99])
def test_bisection_finds_a_known_crossing_within_its_resolution(crossing, evaluations):
    evaluate = Recorder(_step(crossing))
    alpha, points = bisect_alpha(evaluate, alpha_max=4.0, evaluations=evaluations)
    # 1.92 is nearer 1 than 0.38 in log space, so the answer is the first alpha past the crossing.
    resolution = 4.0 / 2 ** (evaluations - 2)
    assert crossing <= alpha <= crossing + resolution
    assert len(evaluate.asked) == len(set(evaluate.asked)) == evaluations
    assert [p.alpha for p in points] == evaluate.asked and evaluate.asked[:2] == [0.0, 4.0]


def test_the_target_moves_the_crossing_the_bisection_finds():
    # more grows 10 per unit alpha against 20 less: the ratio (more + 0.5) / 20.5 meets 0.5 near 10
    # more (alpha 1) and 2 at 40.5 more (alpha 4.05: past the range, so the range's end).
    evaluate = Recorder(lambda alpha: (round(10 * alpha), 20))
    half, _ = bisect_alpha(evaluate, alpha_max=8.0, evaluations=10, target=0.5)
    assert abs(half - 1.0) <= 8.0 / 2 ** 8 + 0.05
    double, _ = bisect_alpha(Recorder(lambda alpha: (round(10 * alpha), 20)), alpha_max=3.0, evaluations=6,
                             target=2.0)
    assert double == 3.0


def test_bisection_stops_at_a_range_end_without_a_crossing_and_on_an_exact_hit():
    bold = Recorder(lambda alpha: (5, 1))  # assertive enough with no bonus: alpha 0, one simulation
    assert bisect_alpha(bold, 4.0, 6)[0] == 0.0 and bold.asked == [0.0]
    # Never assertive enough (the ratio grows, but stays below 1): the largest alpha, two simulations.
    timid = Recorder(lambda alpha: (int(alpha), 9))
    assert bisect_alpha(timid, 2.5, 6)[0] == 2.5 and timid.asked == [0.0, 2.5]
    # 0, 3 then 6 more against 3 less: the midpoint meets the target.
    exact = Recorder(lambda alpha: (0, 3) if alpha < 2 else (3, 3) if alpha < 3 else (6, 3))
    assert bisect_alpha(exact, alpha_max=4.0, evaluations=6)[0] == 2.0 and exact.asked == [0.0, 4.0, 2.0]


@pytest.mark.parametrize("seed", range(20))
def test_bisection_on_noisy_counts_returns_the_best_point_it_evaluated(seed):
    rng = np.random.default_rng(seed)
    # Counts drawn afresh at every alpha: not monotone in alpha.
    evaluate = Recorder(lambda alpha: (int(rng.integers(0, 8)), int(rng.integers(0, 8))))
    alpha, points = bisect_alpha(evaluate, alpha_max=4.0, evaluations=7, target=1.5)
    assert len(evaluate.asked) == len(set(evaluate.asked)) <= 7
    assert all(0.0 <= a <= 4.0 for a in evaluate.asked)
    best = min(abs(p.log_ratio - math.log(1.5)) for p in points)
    nearest = [p.alpha for p in points if abs(p.log_ratio - math.log(1.5)) == best]
    assert alpha == min(nearest)


def _assertiveness(bias: float):
    """``evaluate_at`` for a policy whose progress on each of 40 scenarios is ``bias`` + 8 m per
    unit alpha + the scenario's own offset: beyond +-5 m it is a more / less failure."""
    offsets = np.random.default_rng(0).normal(0.0, 6.0, size=40)

    def counts(alpha: float):
        progress = bias + 8.0 * alpha + offsets
        return int((progress > 5).sum()), int((progress < -5).sum())
    return Recorder(counts)


def test_bisection_gives_a_timid_policy_a_larger_alpha_and_balances_its_failures():
    timid, timid_points = bisect_alpha(_assertiveness(-15.0), alpha_max=4.0, evaluations=8)
    bold, _ = bisect_alpha(_assertiveness(-3.0), alpha_max=4.0, evaluations=8)
    assert timid > bold
    # The crossing of this policy sits where the progress offset is 0 (alpha 15 / 8): within 2 steps of 4 / 64.
    assert abs(timid - 15.0 / 8.0) <= 2 * 4.0 / 64
    chosen = next(p for p in timid_points if p.alpha == timid)
    assert abs(chosen.more - chosen.less) <= 3


def test_the_grid_evaluates_each_alpha_once_in_order():
    evaluate = Recorder(_step(0.7))
    alpha, points = choose_alpha(evaluate, [2.0, 0.5, 1, 2, 0.0])
    assert evaluate.asked == [0.0, 0.5, 1.0, 2.0] and alpha == 1.0 and len(points) == 4


def test_the_search_is_the_grid_when_alphas_are_given_and_the_bisection_otherwise():
    grid = Recorder(_step(0.7))
    assert AlphaSearch(alphas=(0.0, 1.0, 3.0)).run(grid)[0] == 1.0 and grid.asked == [0.0, 1.0, 3.0]
    bisection = Recorder(_step(0.7))
    AlphaSearch(alpha_max=2.0, alpha_evaluations=4).run(bisection)
    assert bisection.asked == [0.0, 2.0, 1.0, 0.5]
    # One default for `sim calibrate` and `study closedloop`: the bisection.
    assert ClosedLoopSettings().search == AlphaSearch() and not AlphaSearch().alphas


@pytest.mark.parametrize("fields", [{"alpha_max": 0.0}, {"alpha_max": math.inf}, {"alpha_evaluations": 1},
                                    {"alpha_evaluations": MAX_EVALUATIONS + 1}, {"target": 0.0},
                                    {"alphas": (-1.0,)}])
def test_a_search_it_cannot_run_is_refused_by_its_flag(fields):
    flag = "--" + next(iter(fields)).replace("_", "-")
    with pytest.raises(ConfigError, match=flag):
        AlphaSearch(**fields)
    with pytest.raises(ConfigError, match=flag):  # before the study fine-tunes anything
        ClosedLoopSettings(**fields)


def test_the_largest_bisection_keeps_every_folder_name_distinct():
    evaluate = Recorder(_step(math.pi))
    bisect_alpha(evaluate, alpha_max=4.0, evaluations=MAX_EVALUATIONS)
    assert len({f"alpha_{a:g}" for a in evaluate.asked}) == MAX_EVALUATIONS


def test_calibration_json_records_the_ratio_reached_at_the_chosen_alpha(tmp_path, womd_scenario_path):
    from motionscale.closedloop.settings import SimSettings
    from motionscale.cli import main

    out = tmp_path / "cal"
    argv = ["sim", "calibrate", "--planner", "constant-velocity", "--data", str(womd_scenario_path), "--out",
            str(out), "--seconds", "1", "--no-progress", "--alpha-max", "3", "--target", "2"]
    assert main(argv) == 0
    saved = json.loads((out / "calibration.json").read_text())
    assert (saved["alphas"], saved["alpha_max"], saved["alpha_evaluations"], saved["target"]) == ([], 3.0, 6, 2.0)
    entry = saved["planners"]["constant-velocity"]
    for point in entry["points"]:
        summary = json.loads((out / "constant-velocity" / f"alpha_{point['alpha']:g}" / "summary.json").read_text())
        assert (point["more"], point["less"]) == (summary["failures"]["more_progress"],
                                                  summary["failures"]["less_progress"])
        assert point["ratio"] == pytest.approx((point["more"] + 0.5) / (point["less"] + 0.5))
    assert {k: entry[k] for k in ("alpha", "more", "less", "scenarios", "ratio")} in entry["points"]
    # The function is the command, and a rerun into the folder reads the simulations back.
    result = calibrate_alpha(["constant-velocity"], [str(womd_scenario_path)], out, SimSettings(seconds=1.0),
                             load_model=lambda run: pytest.fail("a baseline loads no model"), search=AlphaSearch(alpha_max=3.0, target=2.0), progress=False)
    assert result.to_dict() == saved
