"""One SUMO simulation run in-process: load, warm up, record every agent at 10 Hz.

Agents are read with per-object ``libsumo`` calls (position, angle, speed). In-process these are
cheaper than subscriptions, whose results are built as nested dicts every step: ``bench/synth.py``
measures both (per-object reading costs about 0.6-0.85x the subscription read-out).
The recording is kept as flat rows ``(step, agent, x, y, angle, speed)``, which
:mod:`motionscale.synth.scenes` cuts into segments.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionscale.data.scene import ObjectType
from motionscale.synth.build import RunFiles, SimulationError
from motionscale.synth.presets import RunParams
from motionscale.synth.roadmap import RoadMap, read_road_map
from motionscale.synth.runtime import load_libsumo, sumo_binary

STEP_SECONDS = 0.1


@dataclass(frozen=True, eq=False)
class Recording:
    """What one run recorded.

    Rows are sorted by step: ``step [N]`` (0 = first recorded step), ``agent [N]`` (index into the
    per-agent arrays), SUMO's ``x, y`` (front-bumper centre), ``angle`` (degrees clockwise from
    north) and ``speed`` (m/s). Per agent: ``object_type`` (WOMD codes), ``vclass`` (SUMO vehicle
    class), ``type_ids`` (SUMO vType), ``extent [A, 3]`` (length, width, height). ``signal_chars [T, L]`` holds the SUMO
    signal character of every signalled connection per step (see :class:`RoadMap`).
    ``parking_events`` lists the steps at which an agent entered or left a parking space (SUMO
    moves it between lane and space in one step; :func:`~motionscale.synth.scenes.smooth_parking`
    turns that into a manoeuvre).
    """

    num_steps: int
    step: np.ndarray
    agent: np.ndarray
    x: np.ndarray
    y: np.ndarray
    angle: np.ndarray
    speed: np.ndarray
    object_type: np.ndarray
    vclass: tuple[str, ...]
    extent: np.ndarray
    signal_chars: np.ndarray
    road_map: RoadMap
    parking_events: np.ndarray | None = None  # [E, 3] (step, agent, +1 parked / -1 pulled out)
    names: tuple[str, ...] = ()  # SUMO id of each agent
    type_ids: tuple[str, ...] = ()  # SUMO vType id of each agent


def _object_type(vclass: str) -> int:
    if vclass == "pedestrian":
        return ObjectType.PEDESTRIAN
    if vclass == "bicycle":
        return ObjectType.CYCLIST
    return ObjectType.VEHICLE


def _last_error(log: Path) -> str:
    """The last line of SUMO's error log that names an error, or ''."""
    try:
        lines = [line for line in log.read_text(errors="replace").splitlines() if "Error" in line]
    except OSError:
        return ""
    return lines[-1].strip() if lines else ""


def _expand(stretches: list[tuple[int, int, tuple[int, float, float, float, float]]]) -> np.ndarray:
    """Rows ``(step, agent, x, y, angle, speed)`` of parked stretches ``(first, end, row)`` (end exclusive)."""
    if not stretches:
        return np.zeros((0, 6))
    first = np.array([s[0] for s in stretches], np.int64)
    count = np.maximum(np.array([s[1] for s in stretches], np.int64) - first, 0)
    values = np.repeat(np.array([s[2] for s in stretches], np.float64), count, axis=0)
    steps = np.repeat(first - np.concatenate([[0], np.cumsum(count)[:-1]]), count) + np.arange(count.sum())
    return np.concatenate([steps[:, None].astype(np.float64), values], axis=1)


def sumo_command(files: RunFiles, params: RunParams, error_log: Path) -> list[str]:
    """The ``sumo`` command line of a run (what :func:`simulate` starts; the closed-loop simulator
    starts the same one to replay a run up to a scene and go on from there)."""
    command = [
        str(sumo_binary("sumo")), "--net-file", str(files.network),
        "--route-files", ",".join(str(p) for p in files.routes),
        "--additional-files", ",".join(str(p) for p in (files.vehicle_types, *files.additional)),
        "--step-length", f"{STEP_SECONDS}", "--begin", "0", "--seed", str(params.seed),
        "--lanechange.duration", f"{params.lanechange_duration:.2f}",
        # A collision removes both parties (their tracks end) rather than teleporting them.
        "--collision.action", "remove", "--time-to-teleport", "60", "--max-depart-delay", "20",
        "--ignore-route-errors", "--xml-validation", "never", "--no-step-log", "--no-warnings",
        "--duration-log.disable", "--error-log", str(error_log),
    ]
    if params.urban is not None and params.urban.levers.route_random_factor > 1.0:
        # Disturbed edge weights: routes are not all shortest paths (more varied turns).
        command += ["--weights.random-factor", f"{params.urban.levers.route_random_factor:.2f}"]
    return command


def simulate(files: RunFiles, params: RunParams, num_steps: int, workdir: Path) -> Recording:
    """Run the simulation of ``files``: warm up for ``params.warmup_seconds``, then record ``num_steps`` steps."""
    ls = load_libsumo()
    error_log = workdir / "sumo-errors.txt"
    command = sumo_command(files, params, error_log)
    try:
        ls.start(command)
    except ls.TraCIException as exc:
        raise SimulationError(f"SUMO could not load the run: {_last_error(error_log) or exc}") from None
    try:
        road_map = read_road_map(ls)
        ls.simulationStep(params.warmup_seconds)
        index: dict[str, int] = {}
        vclass_of_type: dict[str, tuple[str, tuple[float, float, float]]] = {}
        vclasses: list[str] = []
        type_ids: list[str] = []
        extents: list[tuple[float, float, float]] = []
        rows: list[tuple[int, int, float, float, float, float]] = []
        domains = [(d.getIDList, d.getPosition, d.getAngle, d.getSpeed, d.getTypeID) for d in (ls.vehicle, ls.person)]
        signal_ids = road_map.signal_ids
        get_signal = ls.trafficlight.getRedYellowGreenState
        signals = []
        # A parked car does not move: its row is read once and kept as a stretch (first step,
        # row), expanded with numpy at the end, so a street lined with parked cars costs neither
        # libsumo calls nor Python work per step.
        parked: dict[str, tuple[int, tuple[int, float, float, float, float]]] = {}
        stretches: list[tuple[int, int, tuple[int, float, float, float, float]]] = []
        to_cache = {name for name in ls.vehicle.getIDList() if ls.vehicle.isStoppedParking(name)}
        events: list[tuple[int, int]] = []
        for step in range(num_steps):
            ls.simulationStep()
            starting = ls.simulation.getParkingStartingVehiclesIDList()
            for name in ls.simulation.getParkingEndingVehiclesIDList():
                stretch = parked.pop(name, None)
                if stretch is not None:
                    stretches.append((stretch[0], step, stretch[1]))
                to_cache.discard(name)
                if name in index:
                    events.append((step, index[name], -1))
            to_cache.update(starting)
            for ids, position, angle, speed, type_of in domains:
                for name in ids():
                    if name in parked:
                        continue
                    agent = index.get(name)
                    if agent is None:
                        type_id = type_of(name)
                        if type_id not in vclass_of_type:
                            vclass_of_type[type_id] = (ls.vehicletype.getVehicleClass(type_id), (
                                ls.vehicletype.getLength(type_id), ls.vehicletype.getWidth(type_id),
                                ls.vehicletype.getHeight(type_id)))
                        vclass, extent = vclass_of_type[type_id]
                        agent = index[name] = len(vclasses)
                        vclasses.append(vclass)
                        type_ids.append(type_id)
                        extents.append(extent)
                    x, y = position(name)
                    if name in to_cache:  # in its space from this step on (SUMO may report a residual speed)
                        row = (agent, x, y, angle(name), 0.0)
                        parked[name] = (step + 1, row)
                        to_cache.discard(name)
                    else:
                        row = (agent, x, y, angle(name), speed(name))
                    rows.append((step, *row))
            events += [(step, index[name], 1) for name in starting if name in index]
            signals.append("".join(get_signal(tls) for tls in signal_ids))
    except ls.TraCIException as exc:
        raise SimulationError(f"SUMO failed during the run: {_last_error(error_log) or exc}") from None
    finally:
        ls.close()
    stretches += [(first, num_steps, row) for first, row in parked.values()]
    table = np.concatenate([np.asarray(rows, dtype=np.float64).reshape(-1, 6), _expand(stretches)])
    table = table[np.argsort(table[:, 0], kind="stable")]
    chars = np.frombuffer("".join(signals).encode("ascii"), np.uint8).reshape(num_steps, -1)
    return Recording(
        num_steps=num_steps, step=table[:, 0].astype(np.int32), agent=table[:, 1].astype(np.int64),
        x=table[:, 2], y=table[:, 3], angle=table[:, 4], speed=table[:, 5],
        object_type=np.array([_object_type(v) for v in vclasses], np.int8), vclass=tuple(vclasses),
        extent=np.asarray(extents, np.float64).reshape(-1, 3), signal_chars=chars, road_map=road_map,
        parking_events=np.asarray(events, np.int64).reshape(-1, 3), names=tuple(index),
        type_ids=tuple(type_ids),
    )
