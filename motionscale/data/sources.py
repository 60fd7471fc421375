"""One way to read scenes from any supported source, and to write them.

:func:`read_scenes` takes any mix of WOMD Scenario TFRecords, WOMD tf.Example TFRecords (told
apart per record), Argoverse 2 scenario parquet files and folders of either, and yields
:class:`~motionscale.data.scene.Scene` objects. :func:`write_scenes` writes scenes as WOMD
Scenario TFRecords, the toolkit's interchange format.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Iterator

from motionscale.data.scene import Scene
from motionscale.data.tfrecord import ReadStats, expand_paths, iter_records, write_records
from motionscale.errors import DataError

_AV2_SUFFIX = ".parquet"


def split_sources(paths: Iterable[str | os.PathLike]) -> tuple[list[str], list[Path]]:
    """Separate TFRecord path specs (kept as given; expand with :func:`expand_paths`) from the
    Argoverse 2 scenario parquet files the paths name or hold."""
    from motionscale.data.av2 import find_av2_scenarios

    tfrecords: list[str] = []
    av2: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if path.suffix == _AV2_SUFFIX:
            if not path.is_file():
                raise DataError("no such file", path=path)
            av2.append(path)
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
                yield convert(record.data, path=record.path, record=record.index)
            except DataError as error:
                if not skip_corrupt:
                    raise
                stats.records -= 1
                stats.skip(error)
    for parquet in av2:
        try:
            scene = read_av2_scenario(parquet)
        except DataError as error:
            if not skip_corrupt:
                raise
            stats.skip(error)
            continue
        stats.records += 1
        yield scene


def write_scenes(path: str | os.PathLike, scenes: Iterable[Scene], *, compression: str | None = None) -> int:
    """Write ``scenes`` atomically to one file of WOMD Scenario records; returns how many."""
    from motionscale.data.womd import scene_to_scenario_bytes

    return write_records(path, (scene_to_scenario_bytes(s) for s in scenes), compression=compression)


__all__ = ["ReadStats", "expand_paths", "read_scenes", "split_sources", "write_scenes"]
