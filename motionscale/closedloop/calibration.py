"""Alpha calibration (``sim calibrate``): per planner, the progress bonus whose ratio of
more-progress to less-progress failures on a calibration set is nearest a common target, so that
every planner is equally assertive (docs/closedloop.md#calibration).

:func:`calibrate_alpha` simulates the calibration scenes at every alpha (one ordinary ``sim run``
folder each, ``OUT/<planner>/alpha_<a>/``), chooses by :func:`choose_alpha` and writes
``OUT/calibration.json`` (:meth:`CalibrationResult.to_dict`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from pathlib import Path

from motionscale.closedloop.evaluation import (ModelLoader, evaluate_closed_loop, make_agents, make_planner,
                                               read_slice, recorded_settings)
from motionscale.closedloop.settings import DEFAULT_ALPHAS, SimSettings
from motionscale.errors import ConfigError

CALIBRATION_NAME = "calibration.json"


@dataclasses.dataclass(frozen=True)
class CalibrationPoint:
    """The progress failures of one alpha on the calibration set."""

    alpha: float
    more: int
    less: int
    scenarios: int

    @property
    def log_ratio(self) -> float:
        """ln((more + 0.5) / (less + 0.5)): the more/less ratio, kept finite when a count is 0."""
        return math.log((self.more + 0.5) / (self.less + 0.5))


def choose_alpha(evaluate_at: Callable[[float], CalibrationPoint], alphas: Sequence[float],
                 target: float = 1.0) -> tuple[float, list[CalibrationPoint]]:
    """The alpha of ``alphas`` whose more/less ratio (:attr:`CalibrationPoint.log_ratio`) lies
    nearest ``target`` in log space (ties: the smaller alpha), and every point evaluated."""
    if not alphas:
        raise ConfigError("calibration needs at least one alpha")
    if not target > 0:
        raise ConfigError(f"the target more/less ratio must be > 0, got {target}")
    points = [evaluate_at(float(a)) for a in sorted(alphas)]
    goal = math.log(target)
    best = min(points, key=lambda p: (abs(p.log_ratio - goal), p.alpha))
    return best.alpha, points


@dataclasses.dataclass(frozen=True)
class PlannerCalibration:
    """One planner's calibration: the alpha chosen, every alpha's point and its ``sim run`` summary."""

    alpha: float
    points: tuple[CalibrationPoint, ...]
    summaries: tuple[dict, ...]


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
    """What :func:`calibrate_alpha` found: the target, the alphas tried and each planner's calibration."""

    target: float
    alphas: tuple[float, ...]
    planners: dict[str, PlannerCalibration]

    def to_dict(self) -> dict:
        """``calibration.json``: the target, the alphas, per planner the alpha and every point's counts."""
        return {"target": self.target, "alphas": list(self.alphas),
                "planners": {name: {"alpha": c.alpha, "points": [dataclasses.asdict(p) for p in c.points]}
                             for name, c in self.planners.items()}}


def calibrate_alpha(planners: Sequence[str], data: Sequence[str], out: str | Path,
                    settings: SimSettings = SimSettings(), *, load_model: ModelLoader,
                    alphas: Sequence[float] = DEFAULT_ALPHAS, target: float = 1.0, offset: int = 0,
                    limit: int | None = None, exclude: Sequence[str] = (), progress: bool = True) -> CalibrationResult:
    """``sim calibrate``: for each of ``planners`` (run directories, loaded by ``load_model``, or
    baselines) simulate the scenes of ``data`` (from the ``offset``-th, at most ``limit``) at every
    alpha of ``alphas`` among ``settings.agents`` and choose the alpha whose more/less-progress
    ratio is nearest ``target`` (module doc). Refuses a calibration set sharing a scenario with the
    scenes of ``exclude`` (the evaluation set). Writes ``out`` and returns the result."""
    from motionscale.errors import check_output_dir
    from motionscale.io import write_json

    out = Path(check_output_dir(out, "--out"))
    alphas = tuple(sorted({float(a) for a in alphas}))
    if exclude:
        held_out = {scene.scenario_id for scene in read_slice(exclude)}
        shared = sorted(held_out & {scene.scenario_id for scene in read_slice(data, offset, limit)})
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
                        read_slice(data, offset), planner, agents, settings, out / Path(name).name / f"alpha_{alpha:g}",
                        recorded_settings(name, data, settings, alpha, offset, limit), alpha=alpha,
                        pad=max(pad, pad_agents), limit=limit, progress=progress)
                finally:
                    planner.close()
                summaries.append(summary)
                return CalibrationPoint(alpha, summary["failures"]["more_progress"],
                                        summary["failures"]["less_progress"], summary["scenarios"])

            alpha, points = choose_alpha(evaluate_at, alphas, target)
            calibrations[name] = PlannerCalibration(alpha, tuple(points), tuple(summaries))
    finally:
        agents.close()
    result = CalibrationResult(float(target), alphas, calibrations)
    write_json(out / CALIBRATION_NAME, result.to_dict())
    return result
