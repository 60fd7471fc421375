"""Scenario files -> a prepared shard directory (:mod:`motionscale.shards.store`), in parallel, resumably.

The work is cut into *units*: every TFRecord file is one unit; Argoverse 2 scenario parquet
files (one scenario each) are grouped, in sorted order, ``examples_per_shard`` files to a unit.
A unit's examples fill shards ``uUUUUU-0000.npy``, ``uUUUUU-0001.npy``, ... of at most
``examples_per_shard`` records in source order, so the output depends only on the sources and the
settings, never on the number of worker processes or the order they finish in.

Each shard is written atomically; a unit's record ``units/uUUUUU.json`` is written after its
shards, and the manifest is marked complete last. A re-run with the same settings skips every
unit whose record and shards all exist, re-runs the others, and writes only the shards that are
missing (an existing shard is never rewritten: it holds exactly what a rebuild would produce).

:func:`prepare` is the stage (``motionscale data prepare``): :class:`PrepareSettings` in, a
:class:`PrepareResult` out; :func:`prepare_shards` is the same work on an :class:`ExampleConfig`.
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import signal
import sys
from collections import Counter
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from motionscale import __version__
from motionscale.errors import ConfigError, DataError, check_output_dir, naming_file
from motionscale.examples import ExampleConfig, Skipped, build_examples, preset
from motionscale.shards.store import (
    FORMAT_NAME,
    FORMAT_VERSION,
    INDEX,
    MANIFEST,
    METRES_PER_MILE,
    SHARDS_DIR,
    SPLITS,
    UNITS_DIR,
    config_hash,
    config_to_dict,
    record_dtype,
    split_of,
    target_metres,
    write_shard,
)
from motionscale.io import atomic_write, exclusive_lock, read_json, write_json
from motionscale.settings import setting

MAX_SKIP_DETAILS = 20
"""Skip detail lines kept per unit and in the manifest (the counts are always complete)."""
CORRUPT_RECORD = "corrupt_record"
"""Skip reason for a source record that could not be read (only with ``skip_corrupt``)."""
PLAN_KEYS = ("format", "format_version", "config_hash", "val_fraction", "examples_per_shard", "sources")
"""Manifest entries a resumed run must agree with."""


SECTIONS = {
    "examples": "the example preset and the sizes it is changed to",
    "shards": "the validation split, the shard files, the worker processes and damaged records",
}
"""The sections of :class:`PrepareSettings` (``data prepare --help`` groups the flags by them)."""


@dataclass(frozen=True)
class PrepareSettings:
    """What ``data prepare`` builds: the scenario sources, the example preset and what it changes,
    the split, the shard size, the worker processes and whether damaged records are skipped."""

    sources: tuple[str, ...] = setting(
        MISSING, "scenario files: WOMD Scenario or tf.Example TFRecords (globs, folders, sharded names), "
                 "Argoverse 2 scenario parquet files or folders")
    preset: str = setting(MISSING, "example config preset: womd (1.1 s history, 8 s future) or paper (5 s, 11 s, "
                                   "sliding windows)", "examples")
    window_stride: float | None = setting(None, "seconds between the current steps of the examples slid over each "
                                                "scene (default: the preset's; womd takes one example at each "
                                                "scene's current step)", "examples")
    max_agents: int | None = setting(None, "context agents S_a (default: the preset's, 64)", "examples")
    max_roadgraph_segments: int | None = setting(None, "roadgraph segments S_r nearest the AV (default: the preset's, "
                                                       "512)", "examples")
    max_traffic_lights: int | None = setting(None, "signal-controlled lanes S_tls (default: the preset's, 16)",
                                             "examples")
    planner: bool = setting(False, "examples of the route-conditioned planner (train --init): the route input added, "
                                   "the AV the only modeled agent (docs/examples.md#route)", "examples")
    val_fraction: float = setting(0.1, "share of scenarios (by hash of scenario id) put in the validation split",
                                  "shards")
    examples_per_shard: int = setting(1000, "largest number of examples per shard file", "shards")
    workers: int = setting(1, "worker processes, each taking whole source files (the output does not depend on "
                              "it)", "shards")
    skip_corrupt: bool = setting(False, "skip damaged or unparsable records and count them instead of stopping",
                                 "shards")

    def __post_init__(self) -> None:
        if isinstance(self.sources, (str, os.PathLike)) or not self.sources:
            raise ConfigError(f"prepare.sources must be a non-empty list of paths, got {self.sources!r}")
        # Paths or strings, list or tuple: held as a tuple of strings (hashable, as the manifest lists them).
        object.__setattr__(self, "sources", tuple(os.fspath(s) for s in self.sources))
        _check_amounts(self.workers, self.examples_per_shard, self.val_fraction)
        self.example_config()  # an unknown preset or a size out of range fails here, naming its field

    def example_config(self) -> ExampleConfig:
        """The :class:`ExampleConfig` the examples are built with: the preset, the sizes given, and
        for ``planner`` its planner variant."""
        changes = {"window_stride_s": self.window_stride, "max_agents": self.max_agents,
                   "max_roadgraph_segments": self.max_roadgraph_segments, "max_traffic_lights": self.max_traffic_lights}
        config = preset(self.preset, **{name: value for name, value in changes.items() if value is not None})
        return config.planner() if self.planner else config


@dataclass(frozen=True)
class PrepareResult:
    """What a prepared shard folder holds (its manifest's counts)."""

    out: str
    config_hash: str
    examples: int
    train: int
    validation: int
    scenes_read: int
    shards: int
    miles: dict[str, dict[str, float]]
    """Per split: ``demonstrated`` (AV), ``observed`` and ``total`` miles of the modeled targets."""
    skipped: dict[str, int]
    """Examples not built, by reason (``corrupt_record``: source records skipped as damaged)."""

    def describe(self) -> str:
        """Two lines: the counts and where they went, then the training split's miles."""
        skipped = ", ".join(f"{k} {v}" for k, v in self.skipped.items()) or "none"
        miles = self.miles["train"]
        return (f"wrote {self.examples} examples ({self.train} train, {self.validation} validation) from "
                f"{self.scenes_read} scenes in {self.shards} shards to {self.out} (config {self.config_hash}); "
                f"skipped: {skipped}\n"
                f"miles of the modeled targets in train: {miles['demonstrated']:.4g} demonstrated (AV) + "
                f"{miles['observed']:.4g} observed = {miles['total']:.4g}")


def _check_amounts(workers: int, examples_per_shard: int, val_fraction: float) -> None:
    """Refuse a worker count or shard size that is not a positive integer, or a validation share outside 0..1."""
    for name, value in (("workers", workers), ("examples_per_shard", examples_per_shard)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ConfigError(f"prepare.{name} must be a positive integer, got {value!r}")
    if isinstance(val_fraction, bool) or not isinstance(val_fraction, (int, float)) or not 0.0 <= val_fraction <= 1.0:
        raise ConfigError(f"prepare.val_fraction must be within 0..1, got {val_fraction!r}")


@dataclass(frozen=True)
class Unit:
    """One piece of work: source files read in order into shards ``u{index:05d}-*.npy``."""

    index: int
    files: tuple[str, ...]

    @property
    def record_name(self) -> str:
        """File name of the unit's record under ``units/``."""
        return f"u{self.index:05d}.json"

    def shard_name(self, part: int) -> str:
        """File name of the unit's ``part``-th shard under ``shards/``."""
        return f"u{self.index:05d}-{part:04d}.npy"


def plan_units(sources: Iterable[str | os.PathLike], examples_per_shard: int) -> list[Unit]:
    """The units of ``sources`` (files, folders, globs, sharded names of any supported format)."""
    from motionscale.data.sources import split_sources
    from motionscale.data.tfrecord import expand_paths

    tfrecords, av2 = split_sources(sources)
    files = [os.path.abspath(p) for p in (expand_paths(tfrecords) if tfrecords else [])]
    groups = [(f,) for f in files]
    av2_files = sorted(dict.fromkeys(os.path.abspath(p) for p in av2))
    groups += [tuple(av2_files[i:i + examples_per_shard]) for i in range(0, len(av2_files), examples_per_shard)]
    return [Unit(i, g) for i, g in enumerate(groups)]


def exit_on_sigterm() -> None:
    """A forked pool worker's SIGTERM handler: exit with status 143 (what leaving the pool sends
    when it terminates the workers), so the worker's cleanup runs and nothing is printed. The
    worker would otherwise inherit the command line's handler, whose exception multiprocessing
    prints as a traceback for every worker it finds waiting on its task queue."""
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))


def _run_unit_of(args: tuple, unit: Unit) -> dict:
    """:func:`run_unit` with the unit last, for a process pool's ``imap_unordered``."""
    return run_unit(unit, *args)


def run_unit(unit: Unit, config: ExampleConfig, out: Path, examples_per_shard: int, val_fraction: float,
             skip_corrupt: bool) -> dict:
    """Build the examples of ``unit``, write its missing shards and its record; return the record."""
    from motionscale.data.sources import ReadStats, read_scenes

    shard_dir = out / SHARDS_DIR
    stats = ReadStats()
    skipped: Counter[str] = Counter()
    details: list[str] = []
    shards: list[dict] = []
    buffer: list[dict[str, np.ndarray]] = []
    traces: list[tuple[str, int]] = []
    dtype: np.dtype | None = None
    scenes = 0

    def flush() -> None:
        name = unit.shard_name(len(shards))
        if not (shard_dir / name).is_file():
            with naming_file(shard_dir / name):
                write_shard(shard_dir / name, buffer, dtype)
        ids = [s for s, _ in traces]
        shards.append({
            "file": name,
            "count": len(buffer),
            "scenario_id": ids,
            "current_index": [c for _, c in traces],
            "split": split_of(ids, val_fraction).tolist(),
            "target_metres": [[round(float(m), 3) for m in target_metres(e)] for e in buffer],
        })
        buffer.clear()
        traces.clear()

    for scene in read_scenes(list(unit.files), skip_corrupt=skip_corrupt, stats=stats):
        scenes += 1
        for result in build_examples(scene, config):
            if isinstance(result, Skipped):
                skipped[result.reason.value] += 1
                if len(details) < MAX_SKIP_DETAILS:
                    details.append(f"{result.scenario_id} step {result.current_index}: {result.reason.value}: "
                                   f"{result.detail}")
                continue
            arrays = result.arrays()
            this = record_dtype(arrays)
            if dtype is None:
                dtype = this
            elif this != dtype:
                raise DataError(f"the example of scenario {result.scenario_id} step {result.current_index} has "
                                f"fields {this}, unlike the first example's {dtype}", path=unit.files[0])
            buffer.append(arrays)
            traces.append((result.scenario_id, result.current_index))
            if len(buffer) == examples_per_shard:
                flush()
    if buffer:
        flush()
    if stats.skipped:
        skipped[CORRUPT_RECORD] += stats.skipped
        details.extend(stats.skipped_reasons[: max(MAX_SKIP_DETAILS - len(details), 0)])
    record = {
        "unit": unit.index,
        "sources": list(unit.files),
        "scenes": scenes,
        "examples": sum(s["count"] for s in shards),
        "skipped": dict(sorted(skipped.items())),
        "skip_details": details,
        "fields": {} if dtype is None else {n: [dtype[n].base.str, list(dtype[n].shape)] for n in dtype.names},
        "shards": shards,
    }
    with naming_file(out / UNITS_DIR / unit.record_name):
        write_json(out / UNITS_DIR / unit.record_name, record)
    return record


def _finished(unit: Unit, out: Path) -> dict | None:
    path = out / UNITS_DIR / unit.record_name
    if not path.is_file():
        return None
    record = read_json(path, "a prepare unit record")
    if record.get("sources") != list(unit.files):
        return None
    if not all((out / SHARDS_DIR / s["file"]).is_file() for s in record["shards"]):
        return None
    if not all("target_metres" in s for s in record["shards"]):
        return None  # a record from before the miles split: rebuilt (its shards are kept)
    return record


def _check_plan(out: Path, plan: dict) -> dict | None:
    """The existing manifest of ``out`` (None if there is none); refuse one with another plan."""
    path = out / MANIFEST
    if not path.is_file():
        return None
    old = read_json(path, "the shards manifest")
    differs = [k for k in PLAN_KEYS if old.get(k) != plan[k]]
    if differs:
        shown = "; ".join(
            f"{k}: {len(old.get(k) or [])} -> {len(plan[k])} files" if k == "sources" else f"{k}: {old.get(k)!r} -> {plan[k]!r}"
            for k in differs
        )
        raise ConfigError(f"{out} already holds shards prepared with other settings ({shown}); "
                          f"use another --out or remove it")
    return old


def _remove_stale_temporaries(out: Path) -> None:
    # atomic_write's temporaries of a killed run (".NAME.XXXX.tmp"); nothing else starts with ".".
    for folder in (out / SHARDS_DIR, out / UNITS_DIR, out):
        for entry in folder.iterdir():
            if entry.name.startswith(".") and entry.name.endswith(".tmp"):
                entry.unlink()


def _miles(metres: np.ndarray) -> dict[str, float]:
    """Demonstrated, observed and total miles of the modeled targets of ``metres`` ``[n, 2]``."""
    demonstrated, observed = (float(v) / METRES_PER_MILE for v in metres.sum(axis=0))
    return {"demonstrated": demonstrated, "observed": observed, "total": demonstrated + observed}


def _finalise(out: Path, plan: dict, config: ExampleConfig, records: Sequence[dict]) -> dict:
    fields: dict = {}
    for record in records:
        if record["fields"] and not fields:
            fields = record["fields"]
        elif record["fields"] and record["fields"] != fields:
            raise DataError(f"unit {record['unit']} has example fields unlike unit 0's; the example builder "
                            f"changed between runs: prepare into a new directory", path=out / UNITS_DIR)
    shards = [s for r in records for s in r["shards"]]
    counts = np.array([s["count"] for s in shards], np.int64)
    split = np.array([c for s in shards for c in s["split"]], np.int8)
    index = {
        "shard": np.repeat(np.arange(len(shards), dtype=np.int32), counts),
        "row": np.concatenate([np.arange(c, dtype=np.int32) for c in counts]) if shards else np.zeros(0, np.int32),
        "split": split,
        "scenario_id": np.array([i for s in shards for i in s["scenario_id"]], dtype=str),
        "current_index": np.array([c for s in shards for c in s["current_index"]], np.int32),
    }
    metres = np.array([m for s in shards for m in s["target_metres"]], np.float64).reshape(-1, 2)
    index["demonstrated_distance"], index["observed_distance"] = metres[:, 0], metres[:, 1]
    index["future_distance"] = metres.sum(axis=1)
    with naming_file(out / INDEX), atomic_write(out / INDEX, "wb") as handle:
        np.savez(handle, **index)
    skipped: Counter[str] = Counter()
    for r in records:
        skipped.update(r["skipped"])
    scenario_split = dict(zip(index["scenario_id"].tolist(), split.tolist()))
    manifest = {
        **plan,
        "complete": True,
        "created_by": f"motionscale {__version__}",
        "preset": config.name,
        "config": config_to_dict(config),
        "split_rule": "validation iff int(sha256(scenario_id)[:8], big-endian) / 2**64 < val_fraction",
        "counts": {
            "examples": int(counts.sum()),
            **{name: int((split == code).sum()) for code, name in enumerate(SPLITS)},
            "scenes_read": sum(r["scenes"] for r in records),
            "scenarios": {name: sum(1 for v in scenario_split.values() if v == code)
                          for code, name in enumerate(SPLITS)},
            "future_distance_m": {name: round(float(index["future_distance"][split == code].sum()), 3)
                                  for code, name in enumerate(SPLITS)},
            "miles": {name: _miles(metres[split == code]) for code, name in enumerate(SPLITS)},
        },
        "skipped": dict(sorted(skipped.items())),
        "skip_details": [d for r in records for d in r["skip_details"]][:MAX_SKIP_DETAILS],
        "fields": {n: {"dtype": d, "shape": s} for n, (d, s) in fields.items()},
        "shards": [{"file": s["file"], "count": s["count"]} for s in shards],
    }
    with naming_file(out / MANIFEST):
        write_json(out / MANIFEST, manifest)
    return manifest


def prepare(settings: PrepareSettings, out: str | os.PathLike, *, progress: bool = False) -> PrepareResult:
    """Build the examples of ``settings`` into shards under ``out`` (resumed if interrupted, see
    the module docstring); returns the counts of the finished folder."""
    manifest = prepare_shards(settings.sources, settings.example_config(), out, workers=settings.workers,
                              val_fraction=settings.val_fraction, examples_per_shard=settings.examples_per_shard,
                              skip_corrupt=settings.skip_corrupt, progress=progress)
    counts = manifest["counts"]
    return PrepareResult(out=os.fspath(out), config_hash=manifest["config_hash"], examples=counts["examples"],
                         train=counts["train"], validation=counts["validation"], scenes_read=counts["scenes_read"],
                         shards=len(manifest["shards"]), miles=counts["miles"], skipped=manifest["skipped"])


def prepare_shards(
    sources: Sequence[str | os.PathLike],
    config: ExampleConfig,
    out: str | os.PathLike,
    *,
    workers: int = 1,
    val_fraction: float = 0.1,
    examples_per_shard: int = 1000,
    skip_corrupt: bool = False,
    progress: bool = True,
) -> dict:
    """Build the examples of every scene in ``sources`` into shards under ``out``; return the manifest.

    ``workers`` processes share the units; scenes without an example are counted by skip reason;
    damaged records raise a :class:`DataError` naming the file unless ``skip_corrupt``, which
    counts them as ``corrupt_record``. Re-running with the same arguments resumes (see the module
    docstring); other settings on an existing ``out`` raise :class:`ConfigError`; an ``out`` that
    cannot be a writable folder raises :class:`~motionscale.errors.OutputError` before any work.
    """
    _check_amounts(workers, examples_per_shard, val_fraction)
    out = check_output_dir(out, "--out")
    units = plan_units(sources, examples_per_shard)
    plan = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "config_hash": config_hash(config),
            "val_fraction": float(val_fraction), "examples_per_shard": examples_per_shard,
            "sources": [f for u in units for f in u.files]}
    # One writer per folder: a second prepare on it exits naming the first.
    with exclusive_lock(out, "shards folder"):
        return _prepare_locked(sources, config, out, units, plan, workers=workers, examples_per_shard=examples_per_shard,
                               val_fraction=val_fraction, skip_corrupt=skip_corrupt, progress=progress)


def prepare_again(shards: str | os.PathLike, out: str | os.PathLike, change: Callable[[ExampleConfig], ExampleConfig],
                  *, workers: int = 1, progress: bool = True) -> dict:
    """Prepare the scenes of the prepared ``shards`` again into ``out`` with their example config
    changed by ``change`` (e.g. the AV left out of the targets, or planner examples), the same
    validation fraction and examples per shard; resumes as :func:`prepare_shards`. Returns the
    manifest."""
    from motionscale.shards import open_shards

    opened = open_shards(shards)
    manifest = opened.manifest
    return prepare_shards(manifest["sources"], change(opened.config), out, workers=workers,
                          val_fraction=manifest["val_fraction"], examples_per_shard=manifest["examples_per_shard"],
                          progress=progress)


def _prepare_locked(sources, config: ExampleConfig, out: Path, units: list, plan: dict, *, workers: int,
                    examples_per_shard: int, val_fraction: float, skip_corrupt: bool, progress: bool) -> dict:
    from tqdm import tqdm

    for folder in (out / SHARDS_DIR, out / UNITS_DIR):
        folder.mkdir(parents=True, exist_ok=True)
    previous = _check_plan(out, plan)
    _remove_stale_temporaries(out)

    records: dict[int, dict] = {}
    todo: list[Unit] = []
    for unit in units:
        done = _finished(unit, out)
        if done is None:
            todo.append(unit)
        else:
            records[unit.index] = done
    if previous is not None and previous.get("complete") and not todo and (out / INDEX).is_file():
        return previous
    # Readers must not take a directory with shards about to be (re)written for a finished one.
    with naming_file(out / MANIFEST):
        write_json(out / MANIFEST, {**plan, "complete": False})
    args = (config, out, examples_per_shard, float(val_fraction), skip_corrupt)
    with tqdm(total=len(units), initial=len(records), unit="unit", desc="prepare", disable=not progress) as bar:
        def finished(record: dict) -> None:
            records[record["unit"]] = record
            bar.update(1)
            bar.set_postfix(examples=sum(r["examples"] for r in records.values()), refresh=False)

        if workers == 1 or len(todo) <= 1:
            for unit in todo:
                finished(run_unit(unit, *args))
        else:
            # Leaving the pool terminates its workers: an interrupted or failed prepare stops at once
            # (every unit's shards are written atomically, so a re-run completes the rest).
            with multiprocessing.get_context().Pool(min(workers, len(todo)), initializer=exit_on_sigterm) as pool:
                for record in pool.imap_unordered(functools.partial(_run_unit_of, args), todo):
                    finished(record)
    return _finalise(out, plan, config, [records[u.index] for u in units])
