"""The on-disk shard format: fixed-size example records in standard ``.npy`` files, an index, a manifest.

Layout of a prepared directory (see ``docs/shards.md``)::

    manifest.json            config + hash, counts per split, skips by reason, sources, shards
    index.npz                per example: shard, row, split, scenario_id, current_index,
                             future_distance (metres the modeled agents travel), split into
                             demonstrated_distance (the AV) and observed_distance (the others)
    shards/uUUUUU-PPPP.npy   a structured array [n] with one field per flat array name
    units/uUUUUU.json        what one work unit (a source file or a group of AV2 files) produced

A shard is one ordinary ``.npy`` file holding a structured array whose fields are the flat names
of :meth:`motionscale.examples.Example.arrays` (``agents/features``, ``modeled/tokens``, ...),
each with its fixed per-example shape. One example is one contiguous record on disk, so a
random-access read touches one span per example, and ``np.load(mmap_mode="r")`` opens a whole
shard with a single mapping (one file descriptor per shard, not one per array).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from motionscale.errors import ConfigError, DataError
from motionscale.examples.config import ExampleConfig
from motionscale.io import atomic_write, plain_name, read_json
from motionscale.tokens.tokenizer import TokenizerConfig

FORMAT_NAME = "motionscale-shards"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
INDEX = "index.npz"
SHARDS_DIR = "shards"
UNITS_DIR = "units"
SPLITS: tuple[str, ...] = ("train", "validation")
"""Split names; an example's split code in the index is its position here."""
METRES_PER_MILE = 1609.344
MAX_OPEN_SHARDS = 128
"""Shards kept memory-mapped at once per :class:`ShardSet` (each mapping holds a file descriptor)."""


def config_to_dict(config: ExampleConfig) -> dict[str, Any]:
    """``config`` as plain JSON types (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def config_from_dict(data: Mapping[str, Any]) -> ExampleConfig:
    """The :class:`ExampleConfig` written by :func:`config_to_dict` (validated again)."""
    fields = dict(data)
    try:
        fields["tokens"] = TokenizerConfig(**fields["tokens"])
        fields["modalities"] = tuple(fields["modalities"])
        return ExampleConfig(**fields)
    except (KeyError, TypeError) as exc:
        raise ConfigError(f"manifest example config cannot be rebuilt: {exc}") from None


ROUTE_SETTINGS = ("max_route_segments", "route_segment_length")
"""Settings that shape only the ``route`` input: left out of the hash of a config without it, so
shards prepared before the route existed keep their hash (and stay resumable)."""


def config_hash(config: ExampleConfig) -> str:
    """A short stable hash of every setting that shapes ``config``'s examples (SHA-256 of its
    canonical JSON; :data:`ROUTE_SETTINGS` count only when the config has the route input)."""
    settings = config_to_dict(config)
    if "route" not in config.modalities:
        for name in ROUTE_SETTINGS:
            settings.pop(name)
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _flat(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, Mapping):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def config_differences(have: ExampleConfig, want: ExampleConfig) -> list[str]:
    """``field: have -> want`` for every setting that differs (nested fields dotted)."""
    a, b = _flat(config_to_dict(have)), _flat(config_to_dict(want))
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def split_of(scenario_ids: Sequence[str], val_fraction: float) -> np.ndarray:
    """Split code per scenario (0 train, 1 validation): validation iff the first 8 bytes of
    SHA-256(scenario_id), read as a big-endian fraction of 2**64, fall below ``val_fraction``.

    A function of the id alone, so every window of a scenario lands in the same split, and the
    assignment does not depend on the order, grouping or number of the inputs.
    """
    draws = np.array([int.from_bytes(hashlib.sha256(s.encode()).digest()[:8], "big") for s in scenario_ids],
                     dtype=np.float64) / 2.0**64
    return (draws < val_fraction).astype(np.int8)


def target_metres(arrays: Mapping[str, Any]) -> np.ndarray:
    """Metres the modeled targets of one example or a batch travel, ``[..., 2]``: demonstrated (the
    AV's) and observed (the other agents'), from ``modeled/future_distance``, ``modeled/valid`` and
    ``modeled/is_av`` (numpy arrays or CPU tensors); padding slots count nothing.

    The one count of training miles: the shards' manifest and index and the trainer's
    ``miles_*_seen`` both take it.
    """
    valid = np.asarray(arrays["modeled/valid"], bool)
    distance = np.where(valid, np.asarray(arrays["modeled/future_distance"], np.float64), 0.0)
    is_av = np.asarray(arrays["modeled/is_av"], bool)
    return np.stack([(distance * is_av).sum(-1), (distance * ~is_av).sum(-1)], axis=-1)


def record_dtype(arrays: Mapping[str, np.ndarray]) -> np.dtype:
    """The structured dtype of one example record: one aligned field per flat array name."""
    return np.dtype([(name, a.dtype, a.shape) for name, a in arrays.items()], align=True)


def write_shard(path: Path, examples: Sequence[Mapping[str, np.ndarray]], dtype: np.dtype) -> None:
    """Write ``examples`` (dicts of arrays matching ``dtype``) atomically as one ``.npy`` shard."""
    records = np.zeros(len(examples), dtype)
    for name in dtype.names:
        records[name] = np.stack([e[name] for e in examples])
    with atomic_write(path, "wb") as handle:
        np.lib.format.write_array(handle, records, allow_pickle=False)


class ShardSet:
    """A prepared shard directory opened for reading (use :func:`open_shards`).

    Examples are numbered ``0 .. len - 1`` in shard order. ``manifest`` is the parsed
    manifest; ``index`` holds per-example ``shard``, ``row``, ``split``, ``scenario_id``,
    ``current_index``, ``future_distance``, ``demonstrated_distance`` and ``observed_distance``
    arrays (metres, :func:`target_metres`). Pickling (e.g. into DataLoader workers) drops the open mappings;
    they are reopened on demand.
    """

    def __init__(self, root: Path, manifest: dict, index: dict[str, np.ndarray]) -> None:
        self.root = root
        self.manifest = manifest
        self.index = index
        self.shard_files = [root / SHARDS_DIR / plain_name(s["file"], "shard file", path=root / MANIFEST)
                            for s in manifest["shards"]]
        self._open: OrderedDict[int, np.ndarray] = OrderedDict()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_open"] = OrderedDict()
        return state

    def __len__(self) -> int:
        return int(self.index["shard"].size)

    @property
    def config(self) -> ExampleConfig:
        """The :class:`ExampleConfig` the examples were built with."""
        return config_from_dict(self.manifest["config"])

    @property
    def config_hash(self) -> str:
        """The config hash recorded at preparation."""
        return self.manifest["config_hash"]

    @property
    def names(self) -> list[str]:
        """The flat array names of every example."""
        return list(self.manifest["fields"])

    def split(self, name: str) -> np.ndarray:
        """Ascending indices of the examples in split ``name`` (``train`` or ``validation``)."""
        if name not in SPLITS:
            raise ConfigError(f"unknown split {name!r}; splits are {list(SPLITS)}")
        return np.flatnonzero(self.index["split"] == SPLITS.index(name))

    def check_config(self, expected: ExampleConfig) -> None:
        """Refuse (:class:`ConfigError`) if these shards were built with another config."""
        want = config_hash(expected)
        if want != self.config_hash:
            diff = "; ".join(config_differences(self.config, expected)) or "fields equal, hash scheme differs"
            raise ConfigError(
                f"shards at {self.root} were prepared with example config hash {self.config_hash} "
                f"(preset {self.manifest['config']['name']!r}) but config hash {want} was requested "
                f"({diff}); prepare the shards again with the requested config"
            )

    def _shard(self, shard: int) -> np.ndarray:
        records = self._open.get(shard)
        if records is None:
            path = self.shard_files[shard]
            try:
                records = np.load(path, mmap_mode="r", allow_pickle=False)
            except FileNotFoundError:
                raise DataError("shard file missing; re-run prepare to restore it", path=path) from None
            except ValueError as exc:
                raise DataError(f"unreadable shard: {exc}", path=path) from None
            expected = self.manifest["shards"][shard]["count"]
            if records.shape != (expected,) or list(records.dtype.names or ()) != self.names:
                raise DataError(f"shard holds {records.shape} records of fields {records.dtype.names}, "
                                f"the manifest says {expected} of {self.names}", path=path)
            # A plain ndarray view of the mapping: the same pages, without np.memmap's Python
            # __getitem__ / __array_finalize__ on every field read (a batch reads every field of
            # every shard it touches).
            self._open[shard] = records = records.view(np.ndarray)
            if len(self._open) > MAX_OPEN_SHARDS:
                self._open.popitem(last=False)
        else:
            self._open.move_to_end(shard)
        return records

    def get(self, i: int) -> dict[str, np.ndarray]:
        """Example ``i`` as read-only memory-mapped views, under the names of ``Example.arrays()``."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"example {i} is outside 0..{len(self) - 1}")
        records, row = self._shard(int(self.index["shard"][i])), int(self.index["row"][i])
        # ``[row, ...]`` keeps a 0-d field a (memory-mapped) array view instead of a scalar copy.
        return {name: records[name][row, ...] for name in self.names}

    def gather(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        """Examples ``indices`` (in that order) stacked into one new contiguous array per name.

        Rows are copied once, by fancy indexing of the mapped field, when ``indices`` ascend
        within one shard (storage order; the loader asks in this order); otherwise the pieces
        cost one more copy.
        """
        indices = np.asarray(indices, np.int64)
        if indices.size == 0:
            raise ValueError("gather needs at least one index")
        shard, row = self.index["shard"][indices], self.index["row"][indices]
        order = np.lexsort((row, shard))
        shard, row = shard[order], row[order]
        bounds = np.concatenate([[0], np.flatnonzero(np.diff(shard)) + 1, [indices.size]])
        parts: dict[str, list[np.ndarray]] = {name: [] for name in self.names}
        for a, b in zip(bounds[:-1], bounds[1:]):
            records = self._shard(int(shard[a]))
            for name, pieces in parts.items():
                pieces.append(records[name][row[a:b]])
        out = {name: p[0] if len(p) == 1 else np.concatenate(p) for name, p in parts.items()}
        if np.array_equal(order, np.arange(indices.size)):
            return out
        inverse = np.argsort(order)
        return {name: array[inverse] for name, array in out.items()}


def open_shards(root: str | os.PathLike) -> ShardSet:
    """Open a directory written by :func:`motionscale.shards.prepare_shards`.

    Raises :class:`DataError` naming the path when it is not a finished shard directory of a
    format version this code reads.
    """
    root = Path(root)
    manifest = read_json(root / MANIFEST, "the shards manifest")
    if manifest.get("format") != FORMAT_NAME or manifest.get("format_version") != FORMAT_VERSION:
        raise DataError(f"not a {FORMAT_NAME} v{FORMAT_VERSION} manifest (format {manifest.get('format')!r}, "
                        f"version {manifest.get('format_version')!r})", path=root / MANIFEST)
    if not manifest.get("complete"):
        raise DataError("preparation did not finish; re-run `motionscale data prepare` with the same "
                        "arguments to complete it", path=root)
    try:
        with np.load(root / INDEX, allow_pickle=False) as data:
            index = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise DataError(f"unreadable index: {exc}", path=root / INDEX) from None
    if index["shard"].size != manifest["counts"]["examples"]:
        raise DataError(f"index lists {index['shard'].size} examples, the manifest {manifest['counts']['examples']}",
                        path=root / INDEX)
    return ShardSet(root, manifest, index)
