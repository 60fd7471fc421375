"""Reactive SUMO traffic in the closed loop, through ``libsumo``.

A scene of a ``data synth`` folder is a pure function of the folder's settings and of where the
scene came from (shard, attempt, segment, AV choice; :mod:`motionscale.synth.engine`), so the
simulation that recorded it can be run again: :class:`SynthIndex` finds a scene's origin from its
scenario id (the engine's ids are hashes of it), and :class:`SumoAgents` starts the same seeded
run, steps it to the scene's current step (assigning SUMO ids to agent numbers in the order the
recorder did, which names the scene's tracks: id = agent * 1000 + piece) and checks that the AV
is where the log has it. From there each step moves the ego to the executed pose
(``vehicle.moveToXY`` with free placement, its front bumper where the executed box puts it) and
steps SUMO: the other agents react to the ego as SUMO's models make them, and their new poses are
written into the simulated scene (boxes from the front-bumper path, as the recorder makes them).

Only the agents of the scene (those that came within the synth radius of the logged AV) are
tracked; SUMO vehicles that were never in the scene stay in SUMO but out of the outcome.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from motionscale.closedloop.simulator import EndOfScenario, World
from motionscale.data.scene import State
from motionscale.errors import ConfigError, DataError
from motionscale.synth.scenes import sumo_angle_to_heading

MAX_START_ERROR = 1.0
"""Metres: a re-simulated AV farther than this from its logged position means the run did not
replay (another SUMO version, edited files); the scenario is refused rather than simulated."""


@dataclass(frozen=True)
class SceneOrigin:
    """Where a synth scene came from: its run (shard, attempt, the run's segment count) and segment."""

    shard: int
    attempt: int
    segment: int
    num_segments: int


def synth_config_of(manifest: dict):
    """The :class:`~motionscale.synth.engine.SynthConfig` recorded in a synth manifest."""
    from motionscale.synth.engine import SynthConfig

    settings = manifest["settings"]
    names = {f.name for f in dataclasses.fields(SynthConfig)}
    values = {k: v for k, v in settings.items() if k in names}
    for pairs in ("levers", "av_driver"):  # JSON lists back to the (name, value) tuples the config holds
        values[pairs] = tuple(tuple(pair) for pair in values.get(pairs, ()))
    return SynthConfig(**values)


class SynthIndex:
    """The origins of the scenes of one ``data synth`` folder (read once, on first use)."""

    def __init__(self, folder: str | Path) -> None:
        from motionscale.data.sources import synth_manifest, synth_shards

        manifest = synth_manifest(folder)
        if manifest is None:
            raise ConfigError(f"--agents sumo replays the SUMO runs of a `data synth` folder; {folder} is none")
        self.folder = Path(folder)
        self.manifest = manifest
        self.config = synth_config_of(manifest)
        self.shards = synth_shards(folder)
        self._origins: dict[str, SceneOrigin] | None = None

    def origin(self, scenario_id: str) -> SceneOrigin:
        """The origin of scene ``scenario_id`` (:class:`DataError` if it is not from this folder)."""
        if self._origins is None:
            self._origins = self._read()
        try:
            return self._origins[scenario_id]
        except KeyError:
            raise DataError(f"scenario {scenario_id} is not one of the `data synth` folder's scenes",
                            path=self.folder) from None

    def _read(self) -> dict[str, SceneOrigin]:
        from motionscale.data.sources import read_scenes
        from motionscale.synth.engine import scenario_id

        cfg = self.config
        origins: dict[str, SceneOrigin] = {}
        for shard, path in enumerate(self.shards):
            ids = [scene.scenario_id for scene in read_scenes([path])]
            runs = int(self.manifest["shards"].get(f"{shard:05d}", {}).get("runs", 0))
            where = {scenario_id(cfg.seed, shard, a, seg, c): (a, seg)
                     for a in range(runs) for seg in range(cfg.segments_per_run) for c in range(cfg.avs_per_segment)}
            per_attempt = np.zeros(max(runs, 1), np.int64)
            for sid in ids:
                if sid in where:
                    per_attempt[where[sid][0]] += 1
            # The engine sized each attempt's run by the scenes the shard still needed then.
            needed = len(ids) - np.concatenate([[0], np.cumsum(per_attempt)[:-1]])
            segments = np.minimum(cfg.segments_per_run, -(-needed // cfg.avs_per_segment))
            for sid in ids:
                if sid in where:
                    attempt, segment = where[sid]
                    origins[sid] = SceneOrigin(shard, attempt, segment, int(segments[attempt]))
        return origins


def heading_to_sumo_angle(heading: float) -> float:
    """Heading (radians counter-clockwise from +x) to SUMO's angle (degrees clockwise from north)."""
    return (90.0 - math.degrees(heading)) % 360.0


class SumoAgents:
    """The other agents (and, for the ``sumo`` planner, the ego) driven by SUMO in the loop."""

    name = "sumo"

    def __init__(self, index: SynthIndex) -> None:
        self.index = index
        self._ls = None
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._run: tuple[int, int] | None = None

    def prepare(self, world: World, seed: int) -> None:
        """Close the previous scenario's SUMO, replay this scene's run up to its current step and
        map SUMO ids to scene tracks (SUMO's run is seeded by the synth folder, not ``seed``)."""
        from motionscale.synth.build import SimulationError
        from motionscale.synth.runtime import load_libsumo

        self._close_sumo()
        cfg = self.index.config
        origin = self.index.origin(world.log.scenario_id)
        target = origin.segment * cfg.num_steps + world.start + 1  # SUMO steps after the warm-up
        command = self._run_command(origin)
        ls = self._ls = load_libsumo()
        try:
            ls.start(command)
        except ls.TraCIException as exc:
            raise SimulationError(f"SUMO could not load the run of scenario {world.log.scenario_id}: {exc}") from None
        # SUMO's saveState / loadState does not resume a run as it went on (measured: agents tens
        # of metres off), so every scene replays its run from the start.
        ls.simulationStep(self._params.warmup_seconds)
        order: dict[str, int] = {}
        for _ in range(target):
            ls.simulationStep()
            for ids in (ls.vehicle.getIDList, ls.person.getIDList):
                for name in ids():
                    order.setdefault(name, len(order))
        names = list(order)
        tracks = world.log.tracks
        rows: dict[int, tuple[int, str]] = {}
        for row in range(tracks.num_tracks):
            agent = int(tracks.ids[row]) // 1000
            if agent >= len(names):
                continue
            upcoming = np.flatnonzero(tracks.valid[row, world.start:])
            if upcoming.size == 0:
                continue
            # One row per agent: the piece valid first from the start step on.
            if agent not in rows or upcoming[0] < rows[agent][0]:
                rows[agent] = (int(upcoming[0]), row)
        self.rows = [(row, names[agent]) for agent, (_, row) in sorted(rows.items())]
        self.av_name = next((name for row, name in self.rows if row == world.ego), None)
        if self.av_name is None:
            raise DataError("the AV's SUMO vehicle was not found in the replayed run", path=world.log.scenario_id)
        logged = world.log.tracks.state[world.ego, world.start]
        front = np.asarray(ls.vehicle.getPosition(self.av_name))
        heading = float(logged[State.HEADING])
        error = float(np.hypot(*(front - 0.5 * logged[3] * np.array([math.cos(heading), math.sin(heading)])
                                 - logged[State.XY])))
        if error > MAX_START_ERROR:
            raise DataError(f"the replayed SUMO run puts the AV {error:.1f} m from its logged position: the run "
                            "does not replay (another SUMO version?)", path=world.log.scenario_id)
        self.sizes, self._paths = {}, {}
        for row, _ in self.rows:
            first = world.start + int(np.argmax(world.log.tracks.valid[row, world.start:]))
            self.sizes[row] = world.log.tracks.state[row, first].copy()
            self._seed_path(row, self.sizes[row])
        self._seen = {row for row, _ in self.rows if world.log.tracks.valid[row, world.start]}
        world.take_over(np.array([row for row, _ in self.rows if row != world.ego], np.int64))

    def _state(self, row: int, front: np.ndarray, speed: float) -> np.ndarray:
        """The box state of ``row`` whose front bumper is now at ``front``: as
        :func:`~motionscale.synth.scenes.build_tracks` makes it, the rear is where the front was
        one length of travel earlier, the centre between them, the heading from rear to front."""
        path = self._paths[row]
        length = float(self.sizes[row][3])
        travelled = path[-1][0] + float(np.hypot(*(front - path[-1][1])))
        if travelled > path[-1][0]:
            path.append((travelled, front))
        arcs = np.array([p[0] for p in path])
        points = np.array([p[1] for p in path])
        target = travelled - length
        rear = np.array([np.interp(target, arcs, points[:, 0]), np.interp(target, arcs, points[:, 1])])
        while len(path) > 2 and path[1][0] < target:  # older points are never needed again
            path.pop(0)
        chord = front - rear
        heading = float(np.arctan2(chord[1], chord[0])) if np.hypot(*chord) > 1e-6 else float(self.sizes[row][6])
        direction = np.array([math.cos(heading), math.sin(heading)])
        state = self.sizes[row].copy()
        state[State.XY] = 0.5 * (front + rear)
        state[State.HEADING] = heading
        state[State.VELOCITY] = speed * direction
        return state

    def _seed_path(self, row: int, state: np.ndarray) -> None:
        """Start ``row``'s front-point path from a box state: its rear one length behind the front."""
        heading, length = float(state[State.HEADING]), float(state[3])
        direction = np.array([math.cos(heading), math.sin(heading)])
        front = state[State.XY] + 0.5 * length * direction
        self._paths[row] = [(-length, front - length * direction), (0.0, front)]

    def advance(self, world: World, ego_next: np.ndarray | None) -> None:
        """Move the ego (when the planner drove it), step SUMO, read the agents back."""
        ls = self._ls
        vehicles = set(ls.vehicle.getIDList())
        if self.av_name not in vehicles:
            raise EndOfScenario("ego_left_sumo")
        if ego_next is not None:
            heading = float(ego_next[State.HEADING])
            front = ego_next[State.XY] + 0.5 * ego_next[3] * np.array([math.cos(heading), math.sin(heading)])
            ls.vehicle.moveToXY(self.av_name, "", -1, float(front[0]), float(front[1]),
                                angle=heading_to_sumo_angle(heading), keepRoute=2)
            self._seed_path(world.ego, ego_next)
        ls.simulationStep()
        vehicles = set(ls.vehicle.getIDList())
        people = set(ls.person.getIDList())
        nxt = world.step + 1
        seen = {world.ego}
        for row, name in self.rows:
            if row == world.ego and ego_next is not None:
                continue
            domain = ls.vehicle if name in vehicles else ls.person if name in people else None
            if domain is None:
                if row == world.ego:
                    raise EndOfScenario("ego_left_sumo")
                continue
            front = np.asarray(domain.getPosition(name))
            if row not in self._seen:  # (re)entering: its path starts here, along SUMO's angle
                heading = float(sumo_angle_to_heading(domain.getAngle(name)))
                back = self.sizes[row].copy()
                back[State.XY] = front - 0.5 * back[3] * np.array([math.cos(heading), math.sin(heading)])
                back[State.HEADING] = heading
                self._seed_path(row, back)
            seen.add(row)
            world.write(row, nxt, self._state(row, front, domain.getSpeed(name)))
        self._seen = seen

    def _run_command(self, origin: SceneOrigin) -> list[str]:
        """The SUMO command of ``origin``'s run; its files are kept until a scene of another run
        comes (scenes of one run come together in a synth folder's order)."""
        from motionscale.synth.build import build_run_files
        from motionscale.synth.engine import derive_seed
        from motionscale.synth.simulate import STEP_SECONDS, sumo_command

        key = (origin.shard, origin.attempt)
        if self._run != key:
            self.close()
            cfg = self.index.config
            self._params = cfg.run_params(derive_seed(cfg.seed, cfg.preset, origin.shard, origin.attempt))
            self._tmp = tempfile.TemporaryDirectory(prefix="motionscale-closedloop-")
            workdir = Path(self._tmp.name)
            duration = self._params.warmup_seconds + origin.num_segments * cfg.num_steps * STEP_SECONDS + 1.0
            files = build_run_files(self._params, workdir, duration)
            self._command = sumo_command(files, self._params, workdir / "sumo-errors.txt")
            self._run = key
        return self._command

    def _close_sumo(self) -> None:
        if self._ls is not None:
            try:
                self._ls.close()
            except Exception:  # libsumo raises its own types when no simulation is loaded
                pass
            self._ls = None

    def close(self) -> None:
        """Close SUMO and remove the current run's files (kept between the scenes of one run)."""
        self._close_sumo()
        if self._tmp is not None:
            self._tmp.cleanup()
        self._tmp, self._run = None, None
