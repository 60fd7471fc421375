"""The study's shared data, made once per study folder: SUMO scenarios (or the given sources)
prepared into ``DIR/data/shards``, recorded as done in ``DIR/data/ready.json`` with the data spec's
digest. A study killed while making it resumes (synth and prepare both resume their output)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from motionscale.errors import ConfigError, MotionscaleError
from motionscale.io import atomic_write
from motionscale.study.plan import DATA_SHARDS, data_digest
from motionscale.study.spec import StudySpec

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


def prepare_data(spec: StudySpec, study_dir: Path, *, quiet: bool = False) -> Path:
    """Make the study's shards if they are not there yet; returns their folder."""
    from motionscale.cli import main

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
    workers = str(d.workers or os.cpu_count() or 1)
    quiet_flag = ["--quiet"] if quiet else []
    sources = list(d.sources)
    if not sources:
        sumo = study_dir / "data" / "sumo"
        status = main(["data", "synth", "--out", str(sumo), "--scenarios", str(d.synth_scenarios),
                       "--seed", str(d.synth_seed), "--segment-seconds", str(d.synth_segment_seconds),
                       "--preset", d.synth_preset, "--workers", workers, *quiet_flag])
        if status:
            raise MotionscaleError(f"{sumo}: data synth failed (status {status})")
        sources = [str(sumo)]
    argv = ["data", "prepare", *sources, "--preset", d.example_preset, "--out", str(shards),
            "--val-fraction", str(d.val_fraction), "--workers", workers]
    if d.window_stride_s:
        argv += ["--window-stride", str(d.window_stride_s)]
    for name in ("max_agents", "max_roadgraph_segments", "max_traffic_lights"):
        if getattr(d, name):
            argv += [f"--{name.replace('_', '-')}", str(getattr(d, name))]
    status = main(argv + (["--no-progress"] if quiet else []))
    if status:
        raise MotionscaleError(f"{shards}: data prepare failed (status {status})")
    with atomic_write(ready, "w") as handle:
        json.dump({"digest": data_digest(spec), "shards": str(shards)}, handle)
    return shards


def split_sizes(shards: Path) -> tuple[int, int]:
    """``(train, validation)`` examples of prepared shards."""
    from motionscale.shards import open_shards

    opened = open_shards(str(shards))
    return int(opened.split("train").size), int(opened.split("validation").size)
