"""Closed-loop evaluation over many scenarios: the per-scenario CSV, eta, and alpha calibration.

An output folder holds ``settings.json`` (what was simulated), ``scenarios.csv`` (one
:class:`~motionscale.closedloop.outcomes.Outcome` per row, rewritten atomically after every
scenario) and, when all are done, ``summary.json`` (:func:`~motionscale.closedloop.outcomes.eta_summary`
plus the settings). A re-run with the same settings skips the scenarios already in the CSV; other
settings in the same folder are refused.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from motionscale.closedloop.outcomes import Outcome, eta_summary
from motionscale.closedloop.simulator import Agents, Planner, SimConfig, Timer, run_scenario
from motionscale.data.scene import Scene
from motionscale.errors import ConfigError, DataError
from motionscale.io import atomic_write, keep_settings, write_json

CSV_NAME = "scenarios.csv"
SETTINGS_NAME = "settings.json"
SUMMARY_NAME = "summary.json"


def _read_rows(path: Path) -> list[Outcome]:
    fields = {f.name: f.type for f in dataclasses.fields(Outcome)}
    casts = {"int": int, "float": float, "bool": lambda v: v == "True", "str": str}
    rows = []
    with open(path, newline="") as handle:
        for record in csv.DictReader(handle):
            try:
                rows.append(Outcome(**{k: casts[fields[k]](v) for k, v in record.items()}))
            except (KeyError, TypeError, ValueError) as exc:
                raise DataError(f"a row of the per-scenario table does not parse ({exc}); remove the file to "
                                "start over", path=path) from None
    return rows


def _write_rows(path: Path, outcomes: Sequence[Outcome]) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=[f.name for f in dataclasses.fields(Outcome)])
    writer.writeheader()
    for outcome in outcomes:
        writer.writerow(outcome.row())
    with atomic_write(path, "w") as handle:
        handle.write(text.getvalue())


def evaluate_closed_loop(scenes: Iterable[Scene], planner: Planner, agents: Agents, cfg: SimConfig, out: str | Path,
                         settings: dict, *, pad: int = 1, limit: int | None = None, progress: bool = True,
                         timer: Timer | None = None, record_plans: bool = False,
                         on_scenario: Callable | None = None) -> dict:
    """Simulate every scene (up to ``limit``), writing the folder of the module doc; returns the
    summary. ``settings`` (JSON) identifies the run for resuming; ``on_scenario(world, outcome)``
    is called after each newly simulated scenario (pictures), with the ego's plans recorded in
    the world when ``record_plans``."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / CSV_NAME
    keep_settings(out / SETTINGS_NAME, settings, "a closed-loop run",
                  "use the same settings to resume, or another --out")
    outcomes = _read_rows(csv_path) if csv_path.is_file() else []
    done = {o.scenario_id for o in outcomes}
    skipped: dict[str, str] = {}
    bar = tqdm(total=limit, unit="scenario", desc="closed loop", disable=not progress)
    seen = 0
    for scene in scenes:
        if limit is not None and seen >= limit:
            break
        seen += 1
        bar.update(1)
        if scene.scenario_id in done:
            continue
        try:
            outcome, world = run_scenario(scene, planner, agents, cfg, pad=pad, timer=timer, record_plans=record_plans)
        except DataError as exc:
            skipped[scene.scenario_id] = str(exc)
            continue
        outcomes.append(outcome)
        done.add(scene.scenario_id)
        _write_rows(csv_path, outcomes)
        if on_scenario is not None:  # after the row is safe: a failed picture loses no result
            on_scenario(world, outcome)
    bar.close()
    release = getattr(agents, "release", None)
    if release is not None:
        release()
    summary = {**eta_summary(outcomes), "skipped": skipped, "settings": settings,
               "note": simulated_length_note(outcomes, cfg)}
    write_json(out / SUMMARY_NAME, summary)
    return summary


def simulated_length_note(outcomes: Sequence[Outcome], cfg: SimConfig) -> str:
    """A line saying how long the scenarios ran against the length asked for (a WOMD log gives 8 s
    after its history, not 30 s; a collision or the ego leaving SUMO ends a scenario early)."""
    if not outcomes:
        return "no scenario simulated"
    seconds = sorted(o.seconds for o in outcomes)
    ends = {}
    for o in outcomes:
        ends[o.end] = ends.get(o.end, 0) + 1
    capped = " (a log's length caps it: WOMD gives 8 s)" if any(o.end == "completed" and o.seconds < cfg.seconds
                                                                  for o in outcomes) else ""
    return (f"asked for {cfg.seconds:g} s; simulated {seconds[0]:g}-{seconds[-1]:g} s, median "
            f"{seconds[len(seconds) // 2]:g} s{capped}; ends: " + ", ".join(f"{k} {v}" for k, v in sorted(ends.items())))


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
