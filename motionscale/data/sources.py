"""One way to read scenes from any supported source, and to write them.

:func:`read_scenes` takes any mix of WOMD Scenario TFRecords, WOMD tf.Example TFRecords (told
apart per record), Argoverse 2 scenario parquet files and folders of either, and yields
:class:`~motionscale.data.scene.Scene` objects. A ``data synth`` output folder is read only when
its manifest says it is complete and every shard it lists is there (a killed run leaves it
incomplete); its shard files named one by one, or by a glob, are read as given. Values too large
for any map frame are read as NaN (:data:`MAX_ABS_VALUE`). :func:`write_scenes` writes scenes as
WOMD Scenario TFRecords, the toolkit's interchange format.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from motionscale.data.scene import Scene
from motionscale.data.tfrecord import ReadStats, expand_paths, iter_records, write_records
from motionscale.errors import DataError

_AV2_SUFFIX = ".parquet"
MAX_ABS_VALUE = 1e9
"""Largest magnitude read as a track state or map point value; beyond it a value is read as NaN
and so treated like any non-finite value (the example builder skips windows that hold one, with
``non_finite_state``). 1e9 m is far beyond any map frame (UTM northings stay below 1e7 m) yet small
enough that no difference, distance or sum of such values overflows the float32 of the shards."""


SYNTH_MANIFEST_NAME = "manifest.json"
SYNTH_MANIFEST_FORMAT = "motionscale-synth/1"
SYNTH_SHARD_BASENAME = "synth.tfrecord"
"""A ``motionscale data synth`` folder: ``manifest.json`` (format ``motionscale-synth/1``, the
settings, ``complete``) beside ``synth.tfrecord-00000-of-0000N`` Scenario shards. The layout is
defined here, with its reader; the engine writes it."""


def synth_shard_path(folder: str | os.PathLike, shard: int, num_shards: int) -> Path:
    """``folder/synth.tfrecord-00003-of-00016``."""
    from motionscale.data.tfrecord import shard_path

    return shard_path(Path(folder) / SYNTH_SHARD_BASENAME, shard, num_shards)


def synth_manifest(folder: str | os.PathLike) -> dict | None:
    """The manifest of a ``motionscale data synth`` output folder, or None when ``folder`` has no
    synth manifest (no ``manifest.json``, another kind, or one that does not parse)."""
    path = Path(folder) / SYNTH_MANIFEST_NAME
    if not path.is_file():
        return None
    try:
        content = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    settings = content.get("settings") if isinstance(content, dict) else None
    return content if isinstance(settings, dict) and settings.get("format") == SYNTH_MANIFEST_FORMAT else None


def synth_shards(folder: str | os.PathLike) -> list[Path] | None:
    """The shard files of a ``data synth`` output folder (exactly those its manifest implies, so
    a stray temporary file beside them is never read), or None when ``folder`` has no synth
    manifest. A folder a killed or failed run left incomplete — manifest not marked complete, or
    a shard missing — raises :class:`DataError`."""
    manifest = synth_manifest(folder)
    if manifest is None:
        return None
    num_shards = manifest["settings"].get("num_shards")
    if not isinstance(num_shards, int) or num_shards < 1:
        raise DataError("synth manifest without a valid settings.num_shards", path=Path(folder) / SYNTH_MANIFEST_NAME,
                        field="settings.num_shards")
    shards = [synth_shard_path(folder, k, num_shards) for k in range(num_shards)]
    missing = [p for p in shards if not p.is_file()]
    if manifest.get("complete") is not True or missing:
        what = f"{len(missing)} of {num_shards} shards missing, first {missing[0].name}" if missing else \
            "its manifest is not marked complete"
        raise DataError(f"incomplete `data synth` output ({what}); re-run `motionscale data synth` with the same "
                        f"settings to complete it, or name the shard files to read only those present "
                        f"({Path(folder) / 'synth.tfrecord-*'})", path=folder)
    return shards


def split_sources(paths: Iterable[str | os.PathLike]) -> tuple[list[str], list[Path]]:
    """Separate TFRecord path specs (kept as given, except a ``data synth`` folder, which becomes
    its shard files: :func:`synth_shards`; expand with :func:`expand_paths`) from the Argoverse 2
    scenario parquet files the paths name or hold."""
    from motionscale.data.av2 import find_av2_scenarios

    tfrecords: list[str] = []
    av2: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if path.suffix == _AV2_SUFFIX:
            if not path.is_file():
                raise DataError("no such file", path=path)
            av2.append(path)
        elif path.is_dir() and (shards := synth_shards(path)) is not None:
            tfrecords.extend(map(os.fspath, shards))
        elif path.is_dir() and not any(".tfrecord" in p.name for p in path.iterdir()):
            found = find_av2_scenarios(path)
            if not found:
                raise DataError("directory holds neither *.tfrecord* files nor AV2 scenario parquet files", path=path)
            av2.extend(found)
        else:
            tfrecords.append(os.fspath(raw))
    return tfrecords, av2


def read_scenes(
    paths: str | os.PathLike | Iterable[str | os.PathLike],
    *,
    skip_corrupt: bool = False,
    stats: ReadStats | None = None,
) -> Iterator[Scene]:
    """Yield the scenes stored at ``paths`` (files, folders, globs, sharded names; any format).

    Errors are :class:`~motionscale.errors.DataError` subclasses naming the file and record.
    With ``skip_corrupt`` a damaged or unparsable record (or AV2 scenario) is skipped and counted
    in ``stats`` instead.
    """
    from motionscale.data.av2 import read_av2_scenario
    from motionscale.data.womd import detect_layout, scene_from_scenario_bytes
    from motionscale.data.womd_example import scenes_from_tf_example_bytes

    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    stats = stats if stats is not None else ReadStats()
    tfrecords, av2 = split_sources(paths)
    converters = {"scenario": scene_from_scenario_bytes, "tf_example": scenes_from_tf_example_bytes}
    if tfrecords:
        for record in iter_records(tfrecords, skip_corrupt=skip_corrupt, stats=stats):
            try:
                convert = converters[detect_layout(record.data, path=record.path, record=record.index)]
                scene = mark_unrepresentable(convert(record.data, path=record.path, record=record.index))
            except DataError as error:
                if not skip_corrupt:
                    raise
                stats.records -= 1
                stats.skip(error)
            else:
                yield scene
    for parquet in av2:
        try:
            scene = read_av2_scenario(parquet)
        except DataError as error:
            if not skip_corrupt:
                raise
            stats.skip(error)
            continue
        stats.records += 1
        yield mark_unrepresentable(scene)


def mark_unrepresentable(scene: Scene) -> Scene:
    """``scene``, or a copy of it with every track state and map point value beyond
    :data:`MAX_ABS_VALUE` set to NaN."""
    import dataclasses

    def cleaned(array: np.ndarray) -> np.ndarray | None:
        with np.errstate(invalid="ignore"):
            huge = np.abs(array) > MAX_ABS_VALUE
        return np.where(huge, np.nan, array) if huge.any() else None

    state, points = cleaned(scene.tracks.state), cleaned(scene.map_features.points)
    if state is not None:
        scene = dataclasses.replace(scene, tracks=dataclasses.replace(scene.tracks, state=state))
    if points is not None:
        scene = dataclasses.replace(scene, map_features=dataclasses.replace(scene.map_features, points=points))
    return scene


def write_scenes(path: str | os.PathLike, scenes: Iterable[Scene], *, compression: str | None = None) -> int:
    """Write ``scenes`` atomically to one file of WOMD Scenario records; returns how many."""
    from motionscale.data.womd import scene_to_scenario_bytes

    return write_records(path, (scene_to_scenario_bytes(s) for s in scenes), compression=compression)


__all__ = ["ReadStats", "expand_paths", "read_scenes", "split_sources", "synth_manifest",
           "synth_shards", "mark_unrepresentable", "write_scenes"]
