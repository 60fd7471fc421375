"""A run directory and its checkpoint: what is saved, how it is read back, and what is refused.

The run folder's files are named in :mod:`motionscale.train.run_paths`; ``.lock`` is held by the
process training the run.

The checkpoint stores model, optimiser, loader position, RNG state, the loss window, the last
logged losses, a copy of the settings that decide the result and the record of the data trained
on (:func:`data_record`). Reading a run compares that copy with config.json, so an edited config
(token bins, model size, budget) is refused by field name instead of silently giving other
numbers; resuming compares the data record with the shards found now (:func:`check_data`).

A checkpoint holds tensors and plain values only (dicts, lists, tuples, strings, numbers; numpy's
RNG state is saved as its parts, :func:`~motionscale.train.runtime.rng_state`) and is read with
``torch.load(weights_only=True)``, which builds nothing but those: a file that asks for any other
object (a pickle whose ``__reduce__`` would run code) is refused before anything in it runs. The
one allow-list, :func:`legacy_globals`, is numpy's array reconstruction, which checkpoints written
before the RNG state was kept as plain values need for numpy's key array.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from motionscale.errors import MotionscaleError
from motionscale.io import atomic_write, dumps, read_json
from motionscale.model.config import ModalitySpec, ModelConfig
from motionscale.train.config import TrainConfig, from_dict
from motionscale.train.events import EventWriter
from motionscale.train.run_paths import RunPaths

RUNTIME_SETTINGS = ("data", "out", "threads", "num_workers", "device", "compile", "log_every", "eval_every",
                    "eval_batches", "checkpoint_every", "checkpoint_every_s", "micro_batch", "activation_checkpointing")
"""Train settings that may change between attempts of a run without changing its result (where it
runs, how often it logs, how the batch is cut into micro-batches and whether activations are
recomputed: the same update to float tolerance); every other setting is part of the run's identity."""


class RunDirectory(RunPaths):
    """A run folder's paths (:class:`RunPaths`) with the checkpoint's atomic writer and checked reader."""

    def saved_config(self) -> dict[str, Any]:
        """config.json as written when the run started."""
        return read_json(self.config, "the run's config")

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        """Write the checkpoint atomically: a kill mid-write leaves the previous one intact."""
        with atomic_write(self.checkpoint, "wb") as handle:
            torch.save(state, handle)

    def load_checkpoint(self, device: str | torch.device = "cpu") -> dict[str, Any]:
        """The checkpoint, read to the CPU, then its tensors moved to ``device`` but the RNG states
        (``rng``), which ``torch.set_rng_state`` / ``torch.cuda.set_rng_state`` take on the CPU
        only; or one line saying
        why it cannot be used (missing, empty, truncated, not a checkpoint, asking to build
        objects other than tensors and plain data, settings differing from config.json)."""
        if not self.checkpoint.exists():
            raise MotionscaleError(f"{self.root}: no checkpoint")
        try:
            with warnings.catch_warnings(), torch.serialization.safe_globals(legacy_globals()):
                warnings.simplefilter("ignore")  # torch warns about the pickle protocol of foreign files
                state = torch.load(self.checkpoint, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as exc:
            raise MotionscaleError(f"{self.checkpoint}: refused: {refusal_reason(str(exc))}; a checkpoint holds "
                                   "tensors and plain data only") from None
        except Exception as exc:  # torch raises several types for damaged files
            raise MotionscaleError(f"{self.checkpoint}: not a readable checkpoint ({type(exc).__name__}: "
                                   f"{str(exc).splitlines()[0] if str(exc) else 'empty or truncated'})") from None
        if not isinstance(state, dict) or "model" not in state or "settings" not in state:
            raise MotionscaleError(f"{self.checkpoint}: not a motionscale checkpoint of this version")
        check_settings(state["settings"], run_settings(self.saved_config()), self.config)
        return {key: value if key == "rng" else _moved(value, torch.device(device)) for key, value in state.items()}

    def truncate_metrics(self, last_step: int) -> None:
        """Drop metric lines logged after ``last_step`` (written by a run killed past its checkpoint)."""
        if not self.metrics.exists():
            return
        kept = []
        for line in self.metrics.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                break  # a line cut short by the kill: everything after it is lost anyway
            if record.get("step", 0) <= last_step:
                kept.append(line)
        with atomic_write(self.metrics, "w") as handle:
            handle.write("".join(k + "\n" for k in kept))


def _moved(value: Any, device: torch.device) -> Any:
    """``value`` with every tensor in it (nested in dicts, lists and tuples) on ``device``."""
    if isinstance(value, torch.Tensor):
        return value.to(device)
    if isinstance(value, dict):
        return {k: _moved(v, device) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_moved(v, device) for v in value)
    return value


def legacy_globals() -> list:
    """The one allow-list of checkpoint loading: numpy's array reconstruction (under the names
    numpy 2 and numpy 1 pickle it by), for the numpy RNG key array of checkpoints written before
    it was a tensor."""
    import numpy as np

    reconstruct = np._core.multiarray._reconstruct
    return [reconstruct, (reconstruct, "numpy.core.multiarray._reconstruct"), np.ndarray, np.dtype,
            type(np.dtype(np.uint32))]


def refusal_reason(message: str) -> str:
    """What a weights-only load refused, from torch's message: the global or class a file asked
    for (what unpickling it would have run or built), else the pickle instruction it does not allow."""
    found = re.search(r"GLOBAL ([\w.]+)|but got <class '([\w.]+)'>", message)
    if found:
        return f"loading it would run or build {found.group(1) or found.group(2)}"
    detail = message.partition("WeightsUnpickler error:")[2].strip().split("\n")[0]
    return f"not a plain-data pickle ({detail or 'weights-only loading failed'})"


class MetricsLog:
    """Appends JSON lines and TensorBoard scalars (rank 0 only)."""

    def __init__(self, run: RunDirectory) -> None:
        self._file = open(run.metrics, "a")
        self._events = EventWriter(run.tensorboard)

    def log(self, record: dict[str, Any]) -> None:
        """Write one record (must hold ``step``)."""
        self._file.write(dumps(record, indent=None) + "\n")
        self._file.flush()
        scalars = {k: v for k, v in record.items() if isinstance(v, (int, float)) and k != "step"}
        self._events.scalars(record["step"], scalars)

    def close(self) -> None:
        """Close both files."""
        self._file.close()
        self._events.close()


def run_settings(saved: dict[str, Any]) -> dict[str, Any]:
    """The settings of a config.json that decide a run's result: train settings other than
    :data:`RUNTIME_SETTINGS`, the example config and the model config."""
    train = {k: v for k, v in saved.get("train", {}).items() if k not in RUNTIME_SETTINGS}
    return {"train": train, "examples": saved.get("examples"), "model": saved.get("model")}


def settings_hash(settings: dict[str, Any]) -> str:
    """A short stable hash of :func:`run_settings`."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def _first_difference(a: Any, b: Any, where: str) -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b), key=str):
            found = _first_difference(a.get(key), b.get(key), f"{where}.{key}" if where else str(key))
            if found:
                return found
        return None
    return None if a == b else f"{where}: checkpoint {a!r}, config.json {b!r}"


def completed_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """:func:`run_settings` with every field this version knows, missing ones at their defaults:
    a checkpoint written before a setting existed compares equal to a config.json that holds the
    new setting at its default (settings that cannot be read back are compared as they are)."""
    import dataclasses

    from motionscale.shards.store import config_from_dict, config_to_dict

    try:
        train = {k: v for k, v in from_dict(settings["train"]).to_dict().items() if k not in RUNTIME_SETTINGS}
        model = json.loads(json.dumps(dataclasses.asdict(model_config_from_saved(settings, Path("settings")))))
        examples = config_to_dict(config_from_dict(settings["examples"]))
    except (MotionscaleError, KeyError, TypeError):
        return settings
    return {"train": train, "examples": examples, "model": model}


def check_settings(checkpointed: dict[str, Any], current: dict[str, Any], config_path: Path) -> None:
    """Refuse settings that differ from the ones the checkpoint was trained with, naming the first
    field that differs (fields missing on one side count at their defaults)."""
    if settings_hash(checkpointed) == settings_hash(current):
        return
    checkpointed, current = completed_settings(checkpointed), completed_settings(current)
    if settings_hash(checkpointed) == settings_hash(current):
        return
    difference = _first_difference(checkpointed, current, "")
    raise MotionscaleError(f"{config_path}: the run's settings were changed after it started ({difference}); "
                           "restore them, or start a new run")


DATA_FINGERPRINT = ("sources", "config_hash", "shards", "index")
"""The entries of :func:`data_record` that identify the data (the folder's path may change)."""


def data_record(shards, given: str) -> dict[str, Any]:
    """Which data a run trains on, for config.json and the checkpoint: the shards folder (absolute,
    and as given), the sources they were prepared from, the example config's hash, a hash of the
    shard list (file names, example counts, byte sizes) and the index file's digest. Cheap: the
    index is read, no shard is."""
    from motionscale.shards.store import INDEX

    listing = [[entry["file"], entry["count"], os.path.getsize(path)]
               for entry, path in zip(shards.manifest["shards"], shards.shard_files)]
    with open(shards.root / INDEX, "rb") as handle:
        index = hashlib.file_digest(handle, "sha256").hexdigest()
    return {"path": os.path.abspath(shards.root), "given": given, "sources": list(shards.manifest.get("sources", [])),
            "config_hash": shards.config_hash,
            "shards": hashlib.sha256(json.dumps(listing).encode()).hexdigest(), "index": index}


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def check_data(recorded: dict[str, Any] | None, current: dict[str, Any], run: RunDirectory) -> str | None:
    """Refuse to resume ``run`` on other data than its checkpoint's record (:func:`data_record`),
    naming the shards folder and the entries that differ; a checkpoint without a record (written
    before records were kept) resumes, and the warning saying so is returned."""
    if recorded is None:
        return (f"{run.checkpoint} does not record which data the run trained on (written by an older version); "
                f"resuming on {current['path']} unchecked")
    differs = [f"{name}: checkpoint {_short(recorded.get(name))}, now {_short(current[name])}"
               for name in DATA_FINGERPRINT if recorded.get(name) != current[name]]
    if differs:
        raise MotionscaleError(f"{current['path']}: not the shards the run {run.root} trained on (from "
                               f"{recorded.get('path')}): {'; '.join(differs)}; restore them, or train a new run")
    return None


@dataclass(frozen=True)
class LoadedRun:
    """A run read back: its model (eval mode, on the requested device), example config, train
    config and the step of its checkpoint."""

    model: torch.nn.Module
    examples: Any
    train: TrainConfig
    step: int


def model_config_from_saved(saved: dict[str, Any], path: Path) -> ModelConfig:
    """The ModelConfig stored in a run's config.json."""
    fields = dict(saved["model"])
    fields["modalities"] = {name: ModalitySpec(**spec) for name, spec in fields["modalities"].items()}
    try:
        return ModelConfig(**fields)
    except TypeError as exc:
        raise MotionscaleError(f"{path}: the model settings are not this version's ({exc})") from None


def load_run(run_dir: str | os.PathLike, device: str | torch.device = "cpu") -> LoadedRun:
    """Read a run's model from its last checkpoint, after checking the checkpoint against config.json."""
    from motionscale.model.motionlm import MotionLM
    from motionscale.shards.store import config_from_dict

    run = RunDirectory(run_dir)
    saved = run.saved_config()
    model = MotionLM(model_config_from_saved(saved, run.config))
    state = run.load_checkpoint(device)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        raise MotionscaleError(f"{run.checkpoint}: the weights do not fit the model of {run.config}: "
                               f"{str(exc).strip().splitlines()[0]}") from None
    return LoadedRun(model.to(device).eval(), config_from_dict(saved["examples"]),
                     from_dict(saved["train"], source=str(run.config)), int(state["step"]))


def load_trained_model(run_dir: str | os.PathLike, device: str | torch.device = "cpu"):
    """``(model, example_config)`` of a run's last checkpoint, the model in eval mode."""
    loaded = load_run(run_dir, device)
    return loaded.model, loaded.examples


def load_run_config(run_dir: str | os.PathLike) -> TrainConfig:
    """The TrainConfig saved in a run directory."""
    run = RunDirectory(run_dir)
    return from_dict(run.saved_config()["train"], source=str(run.config))
