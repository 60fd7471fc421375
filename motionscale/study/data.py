"""The study's shared data, made once per study folder: SUMO scenarios (or the given sources)
prepared into ``DIR/data/shards``, recorded as done in ``DIR/data/ready.json`` with the data spec's
digest. A study killed while making it resumes (synth and prepare both resume their output)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from motionscale.errors import ConfigError, MotionscaleError
from motionscale.io import atomic_write
from motionscale.shards.prepare import PrepareSettings, prepare
from motionscale.study.plan import DATA_SHARDS, data_digest
from motionscale.study.spec import DataSpec, StudySpec
from motionscale.synth.engine import SynthConfig, generate_dataset

READY = "data/ready.json"


def shards_path(spec: StudySpec, study_dir: Path) -> Path:
    """Where the runs read their examples: the spec's prepared shards, or the study's own."""
    return Path(spec.data.shards) if spec.data.shards else study_dir / DATA_SHARDS


def data_ready(spec: StudySpec, study_dir: Path) -> bool:
    """Whether the study's data exists and was made from this data spec."""
    if spec.data.shards:
        return (Path(spec.data.shards) / "manifest.json").exists()
    try:
        return json.loads((study_dir / READY).read_text()).get("digest") == data_digest(spec)
    except (OSError, json.JSONDecodeError):
        return False


def synth_config(data: DataSpec) -> SynthConfig:
    """The :class:`~motionscale.synth.engine.SynthConfig` of the data spec's SUMO recipe."""
    return SynthConfig(scenarios=data.synth_scenarios, seed=data.synth_seed, preset=data.synth_preset,
                       segment_seconds=data.synth_segment_seconds)


def prepare_settings(data: DataSpec, sources: tuple[str, ...], workers: int) -> PrepareSettings:
    """The :class:`~motionscale.shards.prepare.PrepareSettings` that prepare ``sources`` as the data
    spec says (a size of 0 and a window stride of 0: the example preset's)."""
    return PrepareSettings(sources=sources, preset=data.example_preset, window_stride=data.window_stride_s or None,
                           max_agents=data.max_agents or None, max_roadgraph_segments=data.max_roadgraph_segments or None,
                           max_traffic_lights=data.max_traffic_lights or None, val_fraction=data.val_fraction,
                           workers=workers)


def prepare_data(spec: StudySpec, study_dir: Path, *, quiet: bool = False) -> Path:
    """Make the study's shards if they are not there yet (printing what synth and prepare wrote);
    returns their folder."""
    if spec.data.shards:
        if not data_ready(spec, study_dir):
            raise ConfigError(f"data.shards {spec.data.shards}: no prepared shards there (no manifest.json)")
        return Path(spec.data.shards)
    shards = study_dir / DATA_SHARDS
    if data_ready(spec, study_dir):
        return shards
    ready = study_dir / READY
    if ready.exists():
        raise MotionscaleError(f"{ready}: the study's data was made from another [data] section; use a new "
                               f"study folder (or delete {study_dir / 'data'})")
    d = spec.data
    workers = d.workers or os.cpu_count() or 1
    sources = d.sources
    if not sources:
        sumo = study_dir / "data" / "sumo"
        print(generate_dataset(synth_config(d), sumo, workers=workers, show_progress=not quiet).describe())
        sources = (str(sumo),)
    print(prepare(prepare_settings(d, sources, workers), shards, progress=not quiet).describe())
    with atomic_write(ready, "w") as handle:
        json.dump({"digest": data_digest(spec), "shards": str(shards)}, handle)
    return shards


def split_sizes(shards: Path) -> tuple[int, int]:
    """``(train, validation)`` examples of prepared shards."""
    from motionscale.shards import open_shards

    opened = open_shards(str(shards))
    return int(opened.split("train").size), int(opened.split("validation").size)
