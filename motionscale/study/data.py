"""The study's shared data, made once per study folder: SUMO scenarios (or the given sources)
prepared into the folder's ``data/shards``, recorded as done in ``data/ready.json`` with the data
spec's digest. A study killed while making it resumes (synth and prepare both resume their output)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from motionscale.errors import ConfigError, MotionscaleError
from motionscale.io import atomic_write
from motionscale.shards.prepare import PrepareSettings, prepare
from motionscale.shards.store import MANIFEST
from motionscale.study.folder import StudyFolder
from motionscale.study.plan import data_digest
from motionscale.study.spec import DataSpec, StudySpec
from motionscale.synth.engine import SynthConfig, generate_dataset


def shards_path(spec: StudySpec, folder: StudyFolder | None) -> Path:
    """Where the runs read their examples: the spec's prepared shards, or the folder's own
    (``folder`` may be None when the spec names its shards)."""
    return Path(spec.data.shards) if spec.data.shards else folder.shards


def data_ready(spec: StudySpec, folder: StudyFolder | None) -> bool:
    """Whether the study's data exists and was made from this data spec (``folder`` may be None
    when the spec names its shards)."""
    if spec.data.shards:
        return (Path(spec.data.shards) / MANIFEST).exists()
    try:
        return json.loads(folder.data_ready.read_text()).get("digest") == data_digest(spec)
    except (OSError, json.JSONDecodeError):
        return False


def synth_config(data: DataSpec) -> SynthConfig:
    """The :class:`~motionscale.synth.engine.SynthConfig` of the data spec's SUMO recipe."""
    from motionscale.synth.presets import parse_av_drivers

    return SynthConfig(scenarios=data.synth_scenarios, seed=data.synth_seed, preset=data.synth_preset,
                       segment_seconds=data.synth_segment_seconds, av_fleet_share=data.synth_av_fleet_share,
                       av_driver=parse_av_drivers(data.synth_av_driver))


def prepare_settings(data: DataSpec, sources: tuple[str, ...], workers: int) -> PrepareSettings:
    """The :class:`~motionscale.shards.prepare.PrepareSettings` that prepare ``sources`` as the data
    spec says (a size of 0 and a window stride of 0: the example preset's)."""
    return PrepareSettings(sources=sources, preset=data.example_preset, window_stride=data.window_stride_s or None,
                           max_agents=data.max_agents or None, max_roadgraph_segments=data.max_roadgraph_segments or None,
                           max_traffic_lights=data.max_traffic_lights or None, val_fraction=data.val_fraction,
                           workers=workers)


def prepare_data(spec: StudySpec, folder: StudyFolder, *, quiet: bool = False) -> Path:
    """Make the study's shards if they are not there yet (printing what synth and prepare wrote);
    returns their folder."""
    if spec.data.shards:
        if not data_ready(spec, folder):
            raise ConfigError(f"data.shards {spec.data.shards}: no prepared shards there (no {MANIFEST})")
        return Path(spec.data.shards)
    if data_ready(spec, folder):
        return folder.shards
    if folder.data_ready.exists():
        raise MotionscaleError(f"{folder.data_ready}: the study's data was made from another [data] section; use a "
                               f"new study folder (or delete {folder.data})")
    d = spec.data
    workers = d.workers or os.cpu_count() or 1
    sources = d.sources
    if not sources:
        print(generate_dataset(synth_config(d), folder.sumo, workers=workers, show_progress=not quiet).describe())
        sources = (str(folder.sumo),)
    print(prepare(prepare_settings(d, sources, workers), folder.shards, progress=not quiet).describe())
    with atomic_write(folder.data_ready, "w") as handle:
        json.dump({"digest": data_digest(spec), "shards": str(folder.shards)}, handle)
    return folder.shards


def split_sizes(shards: Path) -> tuple[int, int]:
    """``(train, validation)`` examples of prepared shards."""
    from motionscale.shards import open_shards

    opened = open_shards(str(shards))
    return int(opened.split("train").size), int(opened.split("validation").size)
