"""Alpha calibration (``sim calibrate``): per planner, the progress bonus whose ratio of
more-progress to less-progress failures on a calibration set is nearest a common target, so that
every planner is equally assertive (docs/closedloop.md#calibration).

:class:`AlphaSearch` says which alphas are simulated: by default a bisection on ``[0,
alpha_max]`` (:func:`bisect_alpha`; a larger bonus plans more assertively, so the ratio grows with
alpha), or a plain grid (:func:`choose_alpha`). Both take ``evaluate_at(alpha) ->
CalibrationPoint`` and return the evaluated alpha nearest the target. :func:`calibrate_alpha`
evaluates an alpha by simulating the calibration scenes (one ordinary ``sim run`` folder each,
``OUT/<planner>/alpha_<a>/``, resumable) and writes ``OUT/calibration.json``
(:meth:`CalibrationResult.to_dict`). The simulation is imported only there, so the settings load
without torch.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from motionscale.closedloop.settings import SimSettings
from motionscale.errors import ConfigError
from motionscale.settings import setting

if TYPE_CHECKING:
    from motionscale.closedloop.evaluation import ModelLoader

CALIBRATION_NAME = "calibration.json"
SECTION = "calibration"
SECTIONS = {SECTION: "which alphas are simulated and the more/less-progress ratio they are calibrated to"}
"""The flag group of :class:`AlphaSearch` in ``--help``."""
MAX_EVALUATIONS = 16
"""At most this many bisection evaluations: 14 halvings of ``[0, alpha_max]`` keep every alpha
distinct in the 6 significant digits of its folder name ``alpha_<a:g>``."""


@dataclasses.dataclass(frozen=True)
class AlphaSearch:
    """Which alphas a calibration simulates and the ratio it aims at: the grid ``alphas`` when
    given, otherwise a bisection on ``[0, alpha_max]`` in ``alpha_evaluations`` simulations."""

    alphas: tuple[float, ...] = setting((), "alphas to try, a plain grid (default: bisection on [0, --alpha-max])",
                                        SECTION)
    alpha_max: float = setting(4.0, "the largest alpha the bisection tries", SECTION)
    alpha_evaluations: int = setting(6, f"simulations of the calibration scenes per planner in the bisection, 2 to "
                                        f"{MAX_EVALUATIONS}: alpha 0, --alpha-max, then halvings", SECTION)
    target: float = setting(1.0, "more/less-progress failure ratio every planner's alpha is calibrated to", SECTION)

    def __post_init__(self) -> None:
        if not all(math.isfinite(a) and a >= 0 for a in self.alphas):
            raise ConfigError(f"--alphas must be finite and >= 0, got {','.join(f'{a:g}' for a in self.alphas)}")
        object.__setattr__(self, "alphas", tuple(sorted({float(a) for a in self.alphas})))  # the grid as evaluated
        _check_bisection(self.alpha_max, self.alpha_evaluations)
        _goal(self.target)

    def run(self, evaluate_at: Callable[[float], CalibrationPoint]) -> tuple[float, list[CalibrationPoint]]:
        """The chosen alpha and every point evaluated: :func:`choose_alpha` on the grid when
        ``alphas`` is given, else :func:`bisect_alpha`."""
        if self.alphas:
            return choose_alpha(evaluate_at, self.alphas, self.target)
        return bisect_alpha(evaluate_at, self.alpha_max, self.alpha_evaluations, self.target)


@dataclasses.dataclass(frozen=True)
class CalibrationPoint:
    """The progress failures of one alpha on the calibration set."""

    alpha: float
    more: int
    less: int
    scenarios: int

    @property
    def ratio(self) -> float:
        """(more + 0.5) / (less + 0.5): the more/less ratio calibrated, finite when a count is 0."""
        return (self.more + 0.5) / (self.less + 0.5)

    @property
    def log_ratio(self) -> float:
        """ln of :attr:`ratio`, the scale on which alphas are compared with the target."""
        return math.log(self.ratio)

    def to_dict(self) -> dict:
        """The point's fields and its :attr:`ratio`, as ``calibration.json`` records them."""
        return {**dataclasses.asdict(self), "ratio": self.ratio}


def _goal(target: float) -> float:
    """ln(target), refusing a target that is not a finite ratio > 0."""
    if not (math.isfinite(target) and target > 0):
        raise ConfigError(f"--target (the more/less ratio) must be a finite number > 0, got {target}")
    return math.log(target)


def _check_bisection(alpha_max: float, evaluations: int) -> None:
    """Refuse a bisection range or number of evaluations it cannot search with."""
    if not (math.isfinite(alpha_max) and alpha_max > 0):
        raise ConfigError(f"--alpha-max must be a finite number > 0, got {alpha_max}")
    if not 2 <= evaluations <= MAX_EVALUATIONS:
        raise ConfigError(f"--alpha-evaluations must be 2 to {MAX_EVALUATIONS} (alpha 0, --alpha-max, then "
                          f"halvings), got {evaluations}")


def _nearest(points: Sequence[CalibrationPoint], goal: float) -> CalibrationPoint:
    """The point whose log ratio lies nearest ``goal`` (ties: the smaller alpha)."""
    return min(points, key=lambda p: (abs(p.log_ratio - goal), p.alpha))


def choose_alpha(evaluate_at: Callable[[float], CalibrationPoint], alphas: Sequence[float],
                 target: float = 1.0) -> tuple[float, list[CalibrationPoint]]:
    """The grid search: every distinct alpha of ``alphas`` evaluated, in increasing order; the one
    whose more/less ratio (:attr:`CalibrationPoint.log_ratio`) lies nearest ``target`` in log
    space (ties: the smaller alpha), and every point evaluated."""
    if not alphas:
        raise ConfigError("calibration needs at least one alpha")
    goal = _goal(target)
    points = [evaluate_at(a) for a in sorted({float(a) for a in alphas})]
    return _nearest(points, goal).alpha, points


def bisect_alpha(evaluate_at: Callable[[float], CalibrationPoint], alpha_max: float, evaluations: int,
                 target: float = 1.0) -> tuple[float, list[CalibrationPoint]]:
    """The bisection: ``gap(alpha) = log_ratio - ln(target)`` is taken to grow with alpha. Evaluate
    alpha 0 (stop if its gap is >= 0: no bonus is assertive enough already), then ``alpha_max``
    (stop if its gap is <= 0: the range holds no crossing), then halve the bracket ``[low, high]``
    with ``gap(low) < 0 < gap(high)`` until ``evaluations`` alphas are spent or a gap is 0.
    Returns the evaluated alpha nearest the target in log space (ties: the smaller alpha) and
    every point evaluated, in evaluation order; each alpha is evaluated once. Counts that are not
    monotone in alpha only narrow the bracket to the wrong side: the best point evaluated is still
    returned."""
    _check_bisection(alpha_max, evaluations)
    goal = _goal(target)
    points: list[CalibrationPoint] = []

    def gap(alpha: float) -> float:
        points.append(evaluate_at(alpha))
        return points[-1].log_ratio - goal

    low, high = 0.0, float(alpha_max)
    if gap(low) < 0 < gap(high):
        for _ in range(evaluations - 2):
            middle = 0.5 * (low + high)
            found = gap(middle)
            if found == 0:
                break
            low, high = (middle, high) if found < 0 else (low, middle)
    return _nearest(points, goal).alpha, points


@dataclasses.dataclass(frozen=True)
class PlannerCalibration:
    """One planner's calibration: the point chosen, every point evaluated (in evaluation order) and
    each one's ``sim run`` summary."""

    chosen: CalibrationPoint
    points: tuple[CalibrationPoint, ...]
    summaries: tuple[dict, ...]

    @property
    def alpha(self) -> float:
        """The alpha chosen."""
        return self.chosen.alpha

    def to_dict(self) -> dict:
        """The chosen alpha with the more/less counts and ratio reached there, and every point."""
        return {**self.chosen.to_dict(), "points": [p.to_dict() for p in self.points]}


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
    """What :func:`calibrate_alpha` found: the search (with its target) and each planner's calibration."""

    search: AlphaSearch
    planners: dict[str, PlannerCalibration]

    def to_dict(self) -> dict:
        """``calibration.json``: the search's settings and, per planner, :meth:`PlannerCalibration.to_dict`."""
        return {**dataclasses.asdict(self.search), "alphas": list(self.search.alphas),
                "planners": {name: c.to_dict() for name, c in self.planners.items()}}


def calibrate_alpha(planners: Sequence[str], data: Sequence[str], out: str | Path,
                    settings: SimSettings = SimSettings(), *, load_model: ModelLoader,
                    search: AlphaSearch = AlphaSearch(), offset: int = 0, limit: int | None = None,
                    scenario_ids: Sequence[str] | None = None, exclude: Sequence[str] = (),
                    progress: bool = True) -> CalibrationResult:
    """``sim calibrate``: for each of ``planners`` (run directories, loaded by ``load_model``, or
    baselines) simulate the scenes of ``data`` (those of ``scenario_ids`` when given; from the
    ``offset``-th, at most ``limit``: :func:`~motionscale.closedloop.evaluation.read_slice`) among
    ``settings.agents`` at each alpha ``search`` asks for, and choose the alpha whose
    more/less-progress ratio is nearest ``search.target`` (module doc). Refuses a calibration set
    sharing a scenario with the scenes of ``exclude`` (the evaluation set). Writes ``out`` and
    returns the result."""
    from motionscale.closedloop.evaluation import (evaluate_closed_loop, make_agents, make_planner, read_slice,
                                                   recorded_settings)
    from motionscale.errors import check_output_dir
    from motionscale.io import write_json

    out = Path(check_output_dir(out, "--out"))
    if exclude:
        held_out = {scene.scenario_id for scene in read_slice(exclude)}
        shared = sorted(held_out & {scene.scenario_id for scene in read_slice(data, offset, limit, scenario_ids)})
        if shared:
            raise ConfigError(f"the calibration set shares {len(shared)} scenario(s) with --exclude (first "
                              f"{shared[0]}); calibrate on scenes disjoint from the evaluation set")
    load_model = functools.cache(load_model)  # one load per run, whatever the number of alphas
    agents, pad_agents = make_agents(settings.agents, data, load_model)
    calibrations = {}
    try:
        for name in planners:
            summaries = []

            def evaluate_at(alpha: float, name=name) -> CalibrationPoint:
                planner, pad = make_planner(name, settings, alpha, load_model)
                try:
                    summary = evaluate_closed_loop(
                        read_slice(data, offset, scenario_ids=scenario_ids), planner, agents, settings,
                        out / Path(name).name / f"alpha_{alpha:g}",
                        recorded_settings(name, data, settings, alpha, offset, limit, scenario_ids), alpha=alpha,
                        pad=max(pad, pad_agents), limit=limit, progress=progress)
                finally:
                    planner.close()
                summaries.append(summary)
                return CalibrationPoint(alpha, summary["failures"]["more_progress"],
                                        summary["failures"]["less_progress"], summary["scenarios"])

            alpha, points = search.run(evaluate_at)
            chosen = next(p for p in points if p.alpha == alpha)
            calibrations[name] = PlannerCalibration(chosen, tuple(points), tuple(summaries))
    finally:
        agents.close()
    result = CalibrationResult(search, calibrations)
    write_json(out / CALIBRATION_NAME, result.to_dict())
    return result
