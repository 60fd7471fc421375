"""The SUMO data engine: sharded, seeded, resumable generation of WOMD Scenario TFRecords.

A dataset of ``N`` scenarios is ``ceil(N / shard_size)`` shards
(``DIR/synth.tfrecord-00000-of-000NN``). Shard ``k`` is a pure function of the settings, the
seed and ``k`` (not of the worker count): it is filled by simulation runs seeded
``derive_seed(seed, k, attempt)`` for attempts 0, 1, ...; each run records several consecutive
segments and cuts several scenes (AV choices) from each, so the start-up cost (network, demand,
loading, warm-up) is shared. A run that fails (a SUMO error) or a scene with too few agents is
counted and replaced by the next attempt's output; a shard is written whole and atomically, and a
re-run skips the shards already on disk. ``manifest.json`` records settings and counts.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import multiprocessing
import os
import tempfile
import time
from dataclasses import MISSING, asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from motionscale.data.scene import Scene
from motionscale.errors import ConfigError, MotionscaleError
from motionscale.data.sources import (SYNTH_MANIFEST_FORMAT, SYNTH_MANIFEST_NAME, SYNTH_SHARD_BASENAME,
                                      synth_shard_path)
from motionscale.io import differing_keys, exclusive_lock, write_json
from motionscale.settings import setting
from motionscale.synth.presets import (AV_TYPE_ID, DEFAULT_PRESET, PRESETS, check_av_driver, sample_run_params,
                                      urban_levers, with_av_fleet)
from motionscale.synth.runtime import sumo_version
from motionscale.synth.scenes import (CURRENT_INDEX, SceneConfig, build_tracks, choose_avs, cut_segment, make_scene,
                                     smooth_parking)
from motionscale.synth.simulate import STEP_SECONDS, simulate


MAX_SEGMENT_SECONDS = 3600.0
"""Longest scenario ``data synth`` records: an hour at 10 Hz (36 000 steps), 400 times WOMD's 9.1 s."""


@dataclass(frozen=True)
class SynthConfig:
    """Settings of a generated dataset; every field is recorded in the manifest. The ``dataset``
    section says what is simulated (``data synth`` has a flag for each); the ``engine`` section how
    a shard is filled (no flags: engine internals)."""

    scenarios: int = setting(MISSING, "number of scenarios", "dataset")  # MISSING: a required field
    seed: int = setting(0, "random seed", "dataset")
    preset: str = setting(DEFAULT_PRESET, f"network and traffic mix ({DEFAULT_PRESET}: closest to real driving "
                                          "logs; see docs/synth.md)", "dataset", choices=PRESETS)
    segment_seconds: float = setting(30.0, "scenario length in seconds at 10 Hz (9.1 gives WOMD's 91 steps)",
                                     "dataset")
    shard_size: int = setting(32, "scenarios per shard", "dataset")
    segments_per_run: int = setting(8, "consecutive segments recorded by one simulation run", "engine", flag=False)
    avs_per_segment: int = setting(4, "scenes (AV choices) cut from each segment", "engine", flag=False)
    min_agents: int = setting(8, "fewest tracks a scene may hold (fewer: the scene is replaced)", "engine",
                              flag=False)
    radius: float = setting(100.0, "metres around the AV within which agents are kept", "engine", flag=False)
    max_failed_runs: int = setting(20, "simulation runs of a shard that may fail in a row", "engine", flag=False)
    levers: tuple[tuple[str, object], ...] = setting(
        (), "(name, value) overrides of the urban preset's levers (data synth --set NAME=VALUE)", "dataset")
    av_fleet_share: float = setting(
        0.0, "share of the passenger cars that belong to the AV fleet, among which each scene picks its AV "
             "(0: the AV is any passenger car)", "dataset")
    av_driver: tuple[tuple[str, float], ...] = setting(
        (), "(name, value) driver settings of the AV fleet (data synth --av-driver NAME=VALUE): a driver gap "
            "between the AV and the agents it observes", "dataset")

    def __post_init__(self) -> None:
        if self.scenarios < 1:
            raise ConfigError(f"scenarios must be >= 1, got {self.scenarios}")
        if self.preset not in PRESETS:
            raise ConfigError(f"unknown preset {self.preset!r}; choose one of {', '.join(PRESETS)}")
        if self.levers and self.preset != "urban":
            raise ConfigError(f"levers ({', '.join(n for n, _ in self.levers)}) apply to the urban preset only, "
                              f"not {self.preset!r}")
        urban_levers(self.levers)  # unknown names and bad values fail here, before any simulation
        share = self.av_fleet_share
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0.0 <= share < 1.0:
            raise ConfigError(f"av_fleet_share must be a number in [0, 1), got {share!r}")
        check_av_driver(self.av_driver)
        if self.av_driver and not share:
            raise ConfigError(f"av_driver ({', '.join(n for n, _ in self.av_driver)}) needs an AV fleet: set "
                              "av_fleet_share above 0")
        for name in ("segment_seconds", "radius"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"{name} must be a finite number, got {value!r}")
        if self.segment_seconds > MAX_SEGMENT_SECONDS:
            raise ConfigError(f"segment_seconds must be at most {MAX_SEGMENT_SECONDS:g} (one simulation run records "
                              f"segments_per_run of them), got {self.segment_seconds}")
        if not self.radius > 0:
            raise ConfigError(f"radius must be > 0, got {self.radius}")
        if self.num_steps < CURRENT_INDEX + 2:
            raise ConfigError(f"segment_seconds must be >= {(CURRENT_INDEX + 2) * STEP_SECONDS:.1f} "
                              f"(history of {CURRENT_INDEX + 1} steps plus a future), got {self.segment_seconds}")
        for name in ("shard_size", "segments_per_run", "avs_per_segment", "max_failed_runs"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def num_steps(self) -> int:
        """Steps per scenario at 10 Hz (9.1 s -> 91, as in WOMD)."""
        return int(round(self.segment_seconds / STEP_SECONDS))

    @property
    def num_shards(self) -> int:
        """Number of shard files."""
        return math.ceil(self.scenarios / self.shard_size)

    def shard_quota(self, shard: int) -> int:
        """Scenarios in ``shard`` (the total spread evenly, earlier shards take the remainder)."""
        base, extra = divmod(self.scenarios, self.num_shards)
        return base + (shard < extra)

    def scene_config(self) -> SceneConfig:
        """How scenes are cut from a run's recording."""
        static = urban_levers(self.levers).predict_parked_max if self.preset == "urban" else None
        return SceneConfig(num_steps=self.num_steps, min_agents=self.min_agents, radius=self.radius,
                           max_static_predict=static, av_type=AV_TYPE_ID if self.av_fleet_share else None)

    def run_params(self, run_seed: int):
        """The :class:`~motionscale.synth.presets.RunParams` of the run seeded ``run_seed``."""
        params = sample_run_params(self.preset, run_seed, urban_levers(self.levers) if self.preset == "urban" else None)
        return with_av_fleet(params, self.av_fleet_share, self.av_driver) if self.av_fleet_share else params


@dataclass
class ShardReport:
    """Counts of one shard's generation."""

    scenarios: int = 0
    runs: int = 0
    failed_runs: int = 0
    rejected_scenes: int = 0
    agents: int = 0
    simulated_seconds: float = 0.0
    wall_seconds: float = 0.0
    last_error: str = ""


@dataclass(frozen=True)
class SynthResult:
    """What a generation left in its folder: the totals over its shards and where its manifest is."""

    out: str
    shards: int
    complete: bool
    scenarios: int
    agents: int
    runs: int
    failed_runs: int
    rejected_scenes: int
    simulated_seconds: float
    manifest: str

    def describe(self) -> str:
        """One line: what was written where, and what was replaced."""
        return (f"wrote {self.scenarios} scenarios ({self.agents} tracks) in {self.shards} shard(s) to {self.out}; "
                f"{self.failed_runs} failed run(s) and {self.rejected_scenes} rejected scene(s) replaced; "
                f"manifest: {self.manifest}")


def derive_seed(*parts: object) -> int:
    """A 31-bit seed from the parts (stable across Python versions and platforms)."""
    digest = hashlib.blake2b(":".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") % (2**31 - 1)


def scenario_id(seed: int, shard: int, attempt: int, segment: int, choice: int) -> str:
    """The deterministic 16-hex-digit scenario id of one scene (WOMD ids look alike)."""
    key = f"motionscale-synth:{seed}:{shard}:{attempt}:{segment}:{choice}".encode()
    return hashlib.blake2b(key, digest_size=8).hexdigest()


def simulate_scenes(config: SynthConfig, run_seed: int, num_segments: int, id_of: Callable[[int, int], str]
                    ) -> tuple[list[Scene], int, float]:
    """One simulation run: ``num_segments`` consecutive segments, up to ``avs_per_segment`` scenes each.

    Returns ``(scenes, rejected, simulated_seconds)``; ``rejected`` counts AV choices that found
    no suitable vehicle or too few agents. Raises :class:`SimulationError` if SUMO fails.
    """
    from motionscale.synth.build import build_run_files

    params = config.run_params(run_seed)
    scene_config = config.scene_config()
    steps = num_segments * config.num_steps
    with tempfile.TemporaryDirectory(prefix="motionscale-synth-") as tmp:
        workdir = Path(tmp)
        duration = params.warmup_seconds + steps * STEP_SECONDS + 1.0
        files = build_run_files(params, workdir, duration)
        recording = simulate(files, params, steps, workdir)
    table = build_tracks(smooth_parking(recording), scene_config.max_jump)
    signals = recording.road_map.lane_states(recording.signal_chars)
    rng = np.random.default_rng(run_seed)
    scenes: list[Scene] = []
    rejected = 0
    for segment_index in range(num_segments):
        segment = cut_segment(table, segment_index * config.num_steps, config.num_steps)
        avs = choose_avs(segment, table, recording, scene_config, config.avs_per_segment, rng)
        rejected += config.avs_per_segment - avs.size
        for choice, av_row in enumerate(avs.tolist()):
            scene = make_scene(segment, av_row, table, recording, signals, scene_config,
                               id_of(segment_index, choice))
            if scene is None:
                rejected += 1
            else:
                scenes.append(scene)
    return scenes, rejected, params.warmup_seconds + steps * STEP_SECONDS


def _numbered_shard(config: SynthConfig, out_dir: Path, shard: int) -> tuple[int, ShardReport]:
    """``(shard, its report)`` of :func:`generate_shard`, for a process pool's ``imap_unordered``."""
    return shard, generate_shard(config, shard, out_dir)


def generate_shard(config: SynthConfig, shard: int, out_dir: Path,
                   progress: Callable[[int], None] | None = None) -> ShardReport:
    """Simulate, serialise and atomically write shard ``shard``; returns its counts."""
    from motionscale.data.tfrecord import write_records
    from motionscale.data.womd import scene_to_scenario_bytes
    from motionscale.synth.build import SimulationError

    started = time.perf_counter()
    quota = config.shard_quota(shard)
    report = ShardReport()
    payloads: list[bytes] = []
    attempt = consecutive_failures = 0
    while len(payloads) < quota:
        need = quota - len(payloads)
        num_segments = min(config.segments_per_run, math.ceil(need / config.avs_per_segment))
        run_seed = derive_seed(config.seed, config.preset, shard, attempt)
        this_attempt = attempt
        attempt += 1
        report.runs += 1
        try:
            scenes, rejected, seconds = simulate_scenes(
                config, run_seed, num_segments,
                lambda seg, choice: scenario_id(config.seed, shard, this_attempt, seg, choice))
            report.rejected_scenes += rejected
            report.simulated_seconds += seconds
            if not scenes:
                raise SimulationError(f"no scene of the run had a suitable AV and >= {config.min_agents} agents")
        except SimulationError as exc:
            report.failed_runs += 1
            report.last_error = str(exc)
            consecutive_failures += 1
            if consecutive_failures >= config.max_failed_runs:
                raise MotionscaleError(f"shard {shard}: {consecutive_failures} simulation runs in a row failed; "
                                       f"last error: {exc}") from None
            continue
        consecutive_failures = 0
        for scene in scenes[:need]:
            payloads.append(scene_to_scenario_bytes(scene))
            report.agents += scene.num_tracks
        if progress is not None:
            progress(min(len(scenes), need))
    report.scenarios = write_records(synth_shard_path(out_dir, shard, config.num_shards), payloads)
    report.simulated_seconds = round(report.simulated_seconds, 1)
    report.wall_seconds = round(time.perf_counter() - started, 3)
    return report


def _settings(config: SynthConfig) -> dict:
    settings = {"format": SYNTH_MANIFEST_FORMAT, **asdict(config), "num_steps": config.num_steps,
                "current_index": CURRENT_INDEX, "step_seconds": STEP_SECONDS, "num_shards": config.num_shards}
    # Manifests of datasets without levers or an AV fleet read as before those settings existed.
    for name, default in (("levers", ()), ("av_fleet_share", 0.0), ("av_driver", ())):
        if getattr(config, name) == default:
            del settings[name]
    return json.loads(json.dumps(settings))  # tuples as lists, as the manifest on disk has them


def _load_manifest(out_dir: Path, config: SynthConfig) -> dict:
    """The existing manifest's shard reports, after checking it was made with the same settings."""
    path = out_dir / SYNTH_MANIFEST_NAME
    settings = _settings(config)
    if not path.is_file():
        if any(out_dir.glob(f"{SYNTH_SHARD_BASENAME}-*")):
            raise ConfigError(f"{out_dir} holds {SYNTH_SHARD_BASENAME} shards but no {SYNTH_MANIFEST_NAME}; "
                              "remove them or choose another --out")
        return {}
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: unreadable manifest ({exc}); remove it to start over") from None
    on_disk = manifest.get("settings", {})
    differing = differing_keys(on_disk, settings)
    if differing:
        raise ConfigError(f"{out_dir} holds a dataset made with other settings ({', '.join(differing)}); "
                          "use the same settings to resume, or another --out")
    return manifest.get("shards", {})


def _write_manifest(out_dir: Path, config: SynthConfig, shards: dict) -> dict:
    reports = [shards[k] for k in sorted(shards)]
    totals = {key: sum(r[key] for r in reports) for key in
              ("scenarios", "runs", "failed_runs", "rejected_scenes", "agents", "simulated_seconds")}
    totals["simulated_seconds"] = round(totals["simulated_seconds"], 1)
    manifest = {
        "settings": _settings(config),
        "sumo_version": sumo_version(),
        "complete": len(shards) == config.num_shards,
        "totals": totals,
        "shards": {k: shards[k] for k in sorted(shards)},
    }
    write_json(out_dir / SYNTH_MANIFEST_NAME, manifest)
    return manifest


def _count_records(path: Path) -> int:
    from motionscale.data.tfrecord import iter_records

    return sum(1 for _ in iter_records(path))


def generate_dataset(config: SynthConfig, out_dir: str | Path, *, workers: int = 1,
                     show_progress: bool = True) -> SynthResult:
    """Generate (or complete) the dataset of ``config`` in ``out_dir``; returns its totals
    (``out_dir/manifest.json`` holds them with the settings and every shard's counts).

    Shards already on disk are kept as they are. With ``workers > 1`` shards are simulated in
    that many (spawned) processes, so a calling script needs the usual
    ``if __name__ == "__main__":`` guard; the bytes written do not depend on ``workers``.
    """
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    sumo_version()  # fail early, with the install hint, if SUMO is missing
    out = os.fspath(out_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # One writer per folder: a second synth on it exits naming the first.
    with exclusive_lock(out_dir, "synth folder"):
        manifest = _generate_locked(config, out_dir, workers, show_progress)
    return SynthResult(out=out, shards=config.num_shards, complete=manifest["complete"], **manifest["totals"],
                       manifest=f"{out}/{SYNTH_MANIFEST_NAME}")


def _generate_locked(config: SynthConfig, out_dir: Path, workers: int, show_progress: bool) -> dict:
    from tqdm import tqdm

    shards = _load_manifest(out_dir, config)
    todo = []
    for shard in range(config.num_shards):
        key = f"{shard:05d}"
        path = synth_shard_path(out_dir, shard, config.num_shards)
        if path.is_file():
            if key not in shards:  # written, but the run stopped before the manifest was updated
                shards[key] = asdict(ShardReport(scenarios=_count_records(path)))
        else:
            shards.pop(key, None)
            todo.append(shard)
    _write_manifest(out_dir, config, shards)
    done = sum(r["scenarios"] for r in shards.values())
    with tqdm(total=config.scenarios, initial=done, unit="scenario", desc="synth", disable=not show_progress) as bar:
        if workers == 1 or len(todo) <= 1:
            for shard in todo:
                shards[f"{shard:05d}"] = asdict(generate_shard(config, shard, out_dir, bar.update))
                _write_manifest(out_dir, config, shards)
        else:
            # Leaving the pool terminates its workers: Ctrl-C or an error stops every simulation at
            # once (shards are written atomically; a re-run completes the missing ones).
            with multiprocessing.get_context("spawn").Pool(min(workers, len(todo))) as pool:
                for shard, report in pool.imap_unordered(functools.partial(_numbered_shard, config, out_dir), todo):
                    shards[f"{shard:05d}"] = asdict(report)
                    _write_manifest(out_dir, config, shards)
                    bar.update(report.scenarios)
    return _write_manifest(out_dir, config, shards)
