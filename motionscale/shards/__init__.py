"""Prepared training examples on disk: sharded, memory-mapped, with a manifest and an index.

:func:`prepare` (``motionscale data prepare``: :class:`PrepareSettings` in, a :class:`PrepareResult`
out) and :func:`prepare_shards` (the same on an ``ExampleConfig``) build examples from scenario
files of any source into a shard directory; :func:`open_shards` opens one as a :class:`ShardSet`;
:class:`motionscale.shards.loader.ShardLoader` (imports torch) streams batches from it. Format,
split rule and loader semantics: ``docs/shards.md``.
"""

from motionscale.shards.prepare import PrepareResult, PrepareSettings, prepare, prepare_shards
from motionscale.shards.store import SPLITS, ShardSet, config_hash, open_shards, split_of

__all__ = ["SPLITS", "PrepareResult", "PrepareSettings", "ShardSet", "config_hash", "open_shards", "prepare",
           "prepare_shards", "split_of"]
