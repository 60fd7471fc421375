"""Closed-loop evaluation over many scenarios: the per-scenario CSV, eta, and ``sim run``.

An output folder holds ``settings.json`` (what was simulated), ``scenarios.csv`` (one
:class:`~motionscale.closedloop.outcomes.ScenarioOutcome` per row, rewritten atomically after every
scenario) and, when all are done, ``summary.json`` (:func:`~motionscale.closedloop.outcomes.eta_summary`
plus the settings). A re-run with the same settings skips the scenarios already in the CSV; other
settings in the same folder are refused.

:func:`evaluate_closed_loop` runs given planner and agents objects over given scenes;
:func:`simulate` is ``sim run``: the planner and agents named as on the command line (a run
directory becomes a model through the caller's ``load_model``, e.g.
``motionscale.train.checkpoint.load_trained_model``), the scenes read from files.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

from motionscale.closedloop.outcomes import ScenarioOutcome, eta_summary
from motionscale.closedloop.settings import SimSettings
from motionscale.closedloop.simulator import Agents, Planner, Timer, run_scenario
from motionscale.data.scene import Scene
from motionscale.errors import ConfigError, DataError
from motionscale.io import atomic_write, keep_settings, safe_name, write_json
from motionscale.model.threads import torch_threads

ModelLoader = Callable[[str], tuple]
"""How a run directory becomes ``(model, example config)`` (``train.checkpoint.load_trained_model``)."""

BASELINES = ("log", "constant-velocity", "sumo", "log-tokens")
"""The planners that are no run directory (docs/closedloop.md#baselines); ``log-tokens:RUN`` is the
oracle with the tokenizer and examples of a run."""
ORACLE = "log-tokens"

CSV_NAME = "scenarios.csv"
SETTINGS_NAME = "settings.json"
SUMMARY_NAME = "summary.json"
AUTO_AGENTS = "auto"
"""The default ``--agents``: reactive SUMO traffic for `data synth` scenes, log playback elsewhere."""


def _read_rows(path: Path) -> list[ScenarioOutcome]:
    fields = {f.name: f.type for f in dataclasses.fields(ScenarioOutcome)}
    casts = {"int": int, "float": float, "bool": lambda v: v == "True", "str": str}
    rows = []
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        missing = [name for name in fields if name not in (reader.fieldnames or ())]
        if missing:
            raise DataError(f"the per-scenario table lacks the column(s) {', '.join(missing)} (an older format); "
                            "remove the file to start over", path=path)
        for record in reader:
            try:
                rows.append(ScenarioOutcome(**{k: casts[fields[k]](v) for k, v in record.items()}))
            except (KeyError, TypeError, ValueError) as exc:
                raise DataError(f"a row of the per-scenario table does not parse ({exc}); remove the file to "
                                "start over", path=path) from None
    return rows


def _write_rows(path: Path, outcomes: Sequence[ScenarioOutcome]) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=[f.name for f in dataclasses.fields(ScenarioOutcome)])
    writer.writeheader()
    for outcome in outcomes:
        writer.writerow(outcome.row())
    with atomic_write(path, "w") as handle:
        handle.write(text.getvalue())


def evaluate_closed_loop(scenes: Iterable[Scene], planner: Planner, agents: Agents, settings: SimSettings,
                         out: str | Path, recorded: dict, *, alpha: float = 0.0, pad: int = 1, limit: int | None = None,
                         progress: bool = True, timer: Timer | None = None, record_plans: bool = False,
                         on_scenario: Callable | None = None) -> dict:
    """Simulate every scene (up to ``limit``) with ``planner`` at progress bonus ``alpha``,
    writing the folder of the module doc; returns the summary. ``recorded`` (JSON) identifies the
    run for resuming; ``on_scenario(world, outcome)`` is called after each newly simulated
    scenario (pictures), with the ego's plans recorded in the world when ``record_plans``. The
    caller closes ``planner`` and ``agents``."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / CSV_NAME
    keep_settings(out / SETTINGS_NAME, recorded, "a closed-loop run",
                  "use the same settings to resume, or another --out")
    outcomes = _read_rows(csv_path) if csv_path.is_file() else []
    done = {o.scenario_id for o in outcomes}
    skipped: dict[str, str] = {}
    seen = 0
    with tqdm(total=limit, unit="scenario", desc="closed loop", disable=not progress) as bar, \
            torch_threads(max(settings.threads, 1)):
        for scene in scenes:
            if limit is not None and seen >= limit:
                break
            seen += 1
            bar.update(1)
            if scene.scenario_id in done:
                continue
            try:
                outcome, world = run_scenario(scene, planner, agents, settings, alpha=alpha, pad=pad, timer=timer,
                                              record_plans=record_plans)
            except DataError as exc:
                skipped[scene.scenario_id] = str(exc)
                continue
            outcomes.append(outcome)
            done.add(scene.scenario_id)
            _write_rows(csv_path, outcomes)
            if on_scenario is not None:  # after the row is safe: a failed picture loses no result
                on_scenario(world, outcome)
    summary = {**eta_summary(outcomes), "skipped": skipped, "settings": recorded,
               "note": simulated_length_note(outcomes, settings.seconds)}
    write_json(out / SUMMARY_NAME, summary)
    return summary


def simulated_length_note(outcomes: Sequence[ScenarioOutcome], seconds: float) -> str:
    """A line saying how long the scenarios ran against the ``seconds`` asked for (a WOMD log
    gives 8 s after its history, not 30 s; a collision or the ego leaving SUMO ends a scenario
    early)."""
    if not outcomes:
        return "no scenario simulated"
    simulated = sorted(o.seconds for o in outcomes)
    ends = {}
    for o in outcomes:
        ends[o.end] = ends.get(o.end, 0) + 1
    capped = " (a log's length caps it: WOMD gives 8 s)" if any(o.end == "completed" and o.seconds < seconds
                                                                  for o in outcomes) else ""
    return (f"asked for {seconds:g} s; simulated {simulated[0]:g}-{simulated[-1]:g} s, median "
            f"{simulated[len(simulated) // 2]:g} s{capped}; ends: "
            + ", ".join(f"{k} {v}" for k, v in sorted(ends.items())))


def make_planner(name: str, settings: SimSettings, alpha: float, load_model: ModelLoader,
                 timer: Timer | None = None) -> tuple[Planner, int]:
    """The planner ``name`` (a :data:`BASELINES` name, ``log-tokens:RUN`` or a run directory, loaded
    by ``load_model``) and the padding its examples need."""
    from motionscale.closedloop import simulator

    baselines = {"log": simulator.LogPlanner, "constant-velocity": simulator.ConstantVelocityPlanner,
                 "sumo": simulator.SumoPlanner}
    if name in baselines:
        return baselines[name](), 1
    if name == ORACLE or name.startswith(ORACLE + ":"):
        from motionscale.examples.config import preset

        run = name.removeprefix(ORACLE).removeprefix(":")
        examples = load_model(run)[1] if run else preset("womd").planner()
        oracle = simulator.LogTokensPlanner(examples, replan_every=settings.replan_every, name=name, timer=timer)
        return oracle, examples.future_span + 1
    model, examples = load_model(name)
    planner = simulator.ModelPlanner(model, examples, rollouts=settings.rollouts, alpha=alpha,
                                     replan_every=settings.replan_every, name=str(name), timer=timer)
    return planner, examples.future_span + 1


def resolve_agents(spec: str, data: Sequence[str]) -> str:
    """The agents ``spec`` names for the scenes ``data``: ``auto`` (the default) is ``sumo``
    (reactive SUMO traffic) where ``data`` is one `data synth` folder, whose runs can be replayed,
    and ``log`` (playback) elsewhere; any other spec is itself."""
    if spec != AUTO_AGENTS:
        return spec
    from motionscale.data.sources import synth_manifest

    return "sumo" if len(data) == 1 and synth_manifest(data[0]) is not None else "log"


def make_agents(spec: str, data: Sequence[str], load_model: ModelLoader) -> tuple[Agents, int]:
    """The agents of ``spec`` (``auto`` as :func:`resolve_agents` reads it, ``log``, ``sumo``
    replaying the `data synth` folder ``data``, or ``model:RUN`` loaded by ``load_model``) and the
    padding their examples need."""
    from motionscale.closedloop.simulator import LogAgents

    spec = resolve_agents(spec, data)

    if spec == "log":
        return LogAgents(), 1
    if spec == "sumo":
        from motionscale.closedloop.sumo import SumoAgents, SynthIndex

        if len(data) != 1:
            raise ConfigError("--agents sumo takes one `data synth` folder as --data")
        return SumoAgents(SynthIndex(data[0])), 1
    if spec.startswith("model:"):
        from motionscale.closedloop.learned import ModelAgents

        model, examples = load_model(spec.removeprefix("model:"))
        return ModelAgents(model, examples, name=spec), examples.future_span + 1
    raise ConfigError(f"--agents must be auto, log, sumo or model:RUN, got {spec!r}")


def _chosen(scenes: Iterable[Scene], scenario_ids: Sequence[str], data: Sequence[str]) -> Iterator[Scene]:
    """The scenes whose id is one of ``scenario_ids``, in their order in ``data``; a
    :class:`DataError` when some id is not there."""
    wanted = set(scenario_ids)
    for scene in scenes:
        if scene.scenario_id in wanted:
            wanted.discard(scene.scenario_id)
            yield scene
            if not wanted:
                return
    if wanted:
        raise DataError(f"{len(wanted)} chosen scenario(s) are not in the data (first {sorted(wanted)[0]})",
                        path=", ".join(map(str, data)))


def read_slice(data: Sequence[str], offset: int = 0, limit: int | None = None,
               scenario_ids: Sequence[str] | None = None) -> Iterator[Scene]:
    """The scenes of ``data`` (only those of ``scenario_ids`` when given, in the data's order)
    from the ``offset``-th on (at most ``limit`` of them)."""
    import itertools

    from motionscale.data.sources import read_scenes

    scenes = read_scenes(data) if scenario_ids is None else _chosen(read_scenes(data), scenario_ids, data)
    return itertools.islice(scenes, offset, None if limit is None else offset + limit)


def recorded_settings(planner: str, data: Sequence[str], settings: SimSettings, alpha: float, offset: int,
                      limit: int | None, scenario_ids: Sequence[str] | None = None) -> dict:
    """What a ``sim run`` folder's settings.json records: what its results depend on."""
    sim = settings.recorded()
    return {"planner": planner, "agents": resolve_agents(sim["agents"], data), "data": [str(p) for p in data], "offset": offset,
            "limit": limit, "scenario_ids": None if scenario_ids is None else list(scenario_ids),
            "rollouts": sim["rollouts"], "replan_every": sim["replan_every"],
            "seconds": sim["seconds"], "alpha": alpha, "seed": sim["seed"], "relative": sim["relative"],
            "margin": sim["margin"], "collisions": sim["collisions"]}


@dataclasses.dataclass(frozen=True)
class SimulationResult:
    """What :func:`simulate` did: the folder's summary and the pictures it drew."""

    summary: dict
    pictures: tuple[Path, ...] = ()
    """The GIFs drawn (each beside its key-frame strip, the same name with ``.png``)."""


def simulate(planner: str, data: Sequence[str], out: str | Path, settings: SimSettings = SimSettings(), *,
             load_model: ModelLoader, alpha: float = 0.0, offset: int = 0, limit: int | None = None,
             scenario_ids: Sequence[str] | None = None, gif: int = 0, progress: bool = True) -> SimulationResult:
    """``sim run``: simulate the scenes of ``data`` (those of ``scenario_ids`` when given; from the
    ``offset``-th, at most ``limit``: :func:`read_slice`) with ``planner`` (a :data:`BASELINES`
    name or a run directory) at progress bonus ``alpha`` among ``settings.agents``, into the
    folder ``out`` (module doc; resumes); the first ``gif`` newly simulated scenarios are drawn in
    ``out/render/``, each named by its scenario id (:func:`motionscale.io.safe_name`)."""
    from motionscale.errors import check_output_dir

    out = check_output_dir(out, "--out")
    ego, pad_planner = make_planner(planner, settings, alpha, load_model)
    if planner == "sumo" and resolve_agents(settings.agents, data) != "sumo":
        raise ConfigError("--planner sumo needs --agents sumo (SUMO drives that ego)")
    agents, pad_agents = make_agents(settings.agents, data, load_model)
    pictures: list[Path] = []

    def draw(world, outcome) -> None:
        from motionscale.closedloop.render import save_animation, save_strip

        if len(pictures) >= gif:
            return
        folder, name = out / "render", safe_name(outcome.scenario_id)
        folder.mkdir(parents=True, exist_ok=True)
        pictures.append(save_animation(world, folder / f"{name}.gif"))
        save_strip(world, folder / f"{name}.png")

    try:
        summary = evaluate_closed_loop(read_slice(data, offset, scenario_ids=scenario_ids), ego, agents, settings,
                                       out, recorded_settings(planner, data, settings, alpha, offset, limit,
                                                              scenario_ids), alpha=alpha,
                                       pad=max(pad_planner, pad_agents), limit=limit, progress=progress,
                                       on_scenario=draw if gif else None, record_plans=bool(gif))
    finally:
        ego.close()
        agents.close()
    return SimulationResult(summary, tuple(pictures))
