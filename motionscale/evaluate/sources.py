"""What an evaluation runs over: (scene, example) pairs from a shard directory's validation split
or from raw scenario files of any source.

Shards hold model inputs but not the full scene (the WOMD metrics need every track's ground
truth, overlap obstacles included), so for a shard directory the scenes of its manifest's
``sources`` are read again and the validation examples rebuilt with the shards' config — the
builder is deterministic, so these are the stored examples.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from motionscale.errors import ConfigError, DataError
from motionscale.examples import ExampleConfig, SceneExample, Skipped, build_example, build_examples
from motionscale.tokens.tokenizer import VerletTokenizer


@dataclass
class EvalData:
    """An evaluation set: ``kind`` is ``shards`` or ``scenarios``; ``config`` the example config;
    ``total`` the number of examples when known in advance (shards), else None; ``skipped``
    counts scene windows without an example by skip reason (filled by the latest pass of
    :meth:`items`)."""

    path: str
    kind: str
    config: ExampleConfig
    sources: list[str]
    total: int | None = None
    skipped: Counter = field(default_factory=Counter)
    _validation: dict[str, list[int]] | None = None

    def items(self) -> Iterator[SceneExample]:
        """The examples in source order (shards: the validation ones only)."""
        from motionscale.data.sources import read_scenes

        tokenizer = VerletTokenizer(self.config.tokens)
        self.skipped.clear()  # each pass counts afresh
        for scene in read_scenes(self.sources):
            if self._validation is None:
                results = build_examples(scene, self.config)
            else:
                currents = self._validation.get(scene.scenario_id)
                if not currents:
                    continue
                cache: dict = {}
                results = (build_example(scene, c, self.config, cache=cache, tokenizer=tokenizer) for c in currents)
            for result in results:
                if isinstance(result, Skipped):
                    self.skipped[result.reason.value] += 1
                else:
                    yield SceneExample(scene, result)


def is_shard_directory(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a prepared shard directory (it has a manifest that is not the one
    ``data synth`` writes beside its scenario files)."""
    from motionscale.data.sources import synth_manifest
    from motionscale.shards.store import MANIFEST

    return Path(path).is_dir() and (Path(path) / MANIFEST).is_file() and synth_manifest(path) is None


def open_eval_data(paths: list[str], config: ExampleConfig | None) -> EvalData:
    """The evaluation set at ``paths``: one shard directory (its validation split) or scenario
    files / folders of any source. ``config`` is the model's example config (None for a
    baseline: the shards' config, or the ``womd`` preset for raw files); shards built with
    another config are refused (:class:`ConfigError`)."""
    from motionscale.examples import preset
    from motionscale.shards import open_shards

    shard_dirs = [p for p in paths if is_shard_directory(p)]
    if not shard_dirs:
        return EvalData(path=", ".join(map(str, paths)), kind="scenarios",
                        config=config if config is not None else preset("womd"), sources=[str(p) for p in paths])
    if len(paths) != 1:
        raise ConfigError("--data takes one shard directory, or scenario files only (not a mix)")
    shards = open_shards(shard_dirs[0])
    if config is not None:
        shards.check_config(config)
    rows = shards.split("validation")
    if rows.size == 0:
        raise DataError("the shards have no validation examples (prepare them with --val-fraction > 0)",
                        path=shards.root)
    validation: dict[str, list[int]] = {}
    for i in rows:
        validation.setdefault(str(shards.index["scenario_id"][i]), []).append(int(shards.index["current_index"][i]))
    sources = list(shards.manifest["sources"])
    missing = [s for s in sources if not Path(s).exists()]
    if missing:
        raise DataError("a source of the shards is gone; the validation scenes are read from the sources",
                        path=missing[0])
    return EvalData(path=str(shards.root), kind="shards", config=shards.config, sources=sources,
                    total=int(rows.size), _validation=validation)
