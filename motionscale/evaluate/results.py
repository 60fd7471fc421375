"""Typed evaluation results: what ``motionscale evaluate`` computes, as frozen dataclasses.

``EvaluationReport.to_dict()`` is the JSON the command writes (``--out`` / ``--json``) and
``EvaluationReport.read(path)`` reads it back, so code that consumes results (the demo's table,
a study's runs table) writes ``report.metrics.womd["vehicle"]["8s"].miss_rate`` instead of
walking nested string keys.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any

from motionscale.io import read_json


@dataclass(frozen=True)
class GroupDisplacement:
    """minADE / minFDE / wADE of one agent group (metres; None where the group is empty)."""

    agents: int
    min_ade: float | None
    wade: float | None
    agents_at_end: int
    min_fde: float | None


@dataclass(frozen=True)
class WomdMetrics:
    """The WOMD motion metrics of one object type at one horizon (-1: no prediction of that type,
    as the official op reports it)."""

    min_ade: float
    min_fde: float
    miss_rate: float
    overlap_rate: float
    mean_average_precision: float
    soft_mean_average_precision: float


@dataclass(frozen=True)
class Metrics:
    """The metrics of one evaluation: counts, displacement per agent group, WOMD metrics per
    object type and horizon (``womd["vehicle"]["8s"]``), the op's flat breakdown lists (``womd_flat``,
    as in the official op's output), and timing."""

    examples: int
    scenes: int
    displacement: dict[str, GroupDisplacement]
    womd: dict[str, dict[str, WomdMetrics]]
    womd_flat: dict[str, list]
    wall_s: float
    examples_per_s: float | None
    by_rollouts: dict[str, "Metrics"] = field(default_factory=dict)
    """R -> the metrics of the modes from the first R rollouts, in a nested sweep (``evaluate
    --rollouts 8,16,...``; the largest R is this object itself)."""

    def to_dict(self) -> dict[str, Any]:
        """The ``metrics`` object of the report JSON."""
        out = {
            "examples": self.examples, "scenes": self.scenes,
            "displacement": {g: dataclasses.asdict(d) for g, d in self.displacement.items()},
            "womd": {**{"breakdown_names": self.womd_flat["breakdown_names"]},
                     "by_type": {t: {h: dataclasses.asdict(m) for h, m in hs.items()} for t, hs in self.womd.items()},
                     **{k: v for k, v in self.womd_flat.items() if k != "breakdown_names"}},
            "timing": {"wall_s": self.wall_s, "examples_per_s": self.examples_per_s},
        }
        if self.by_rollouts:
            out["by_rollouts"] = {r: m.to_dict() for r, m in self.by_rollouts.items()}
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Metrics":
        """Inverse of :meth:`to_dict`."""
        womd = dict(data["womd"])
        by_type = womd.pop("by_type")
        return cls(
            examples=data["examples"], scenes=data["scenes"],
            displacement={g: GroupDisplacement(**d) for g, d in data["displacement"].items()},
            womd={t: {h: WomdMetrics(**m) for h, m in hs.items()} for t, hs in by_type.items()},
            womd_flat=womd, wall_s=data["timing"]["wall_s"], examples_per_s=data["timing"]["examples_per_s"],
            by_rollouts={r: cls.from_dict(m) for r, m in data.get("by_rollouts", {}).items()})


@dataclass(frozen=True)
class EvaluationReport:
    """One evaluation: who predicted (``predictor``), on what (``data``), how (``settings``),
    windows skipped by reason, the :class:`Metrics` and the pictures written."""

    predictor: dict[str, Any]
    data: dict[str, Any]
    settings: dict[str, Any]
    skipped: dict[str, int]
    metrics: Metrics
    plots: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """The report JSON."""
        out = {"predictor": self.predictor, "data": self.data, "settings": self.settings,
               "counts": {"skipped": self.skipped}, "metrics": self.metrics.to_dict()}
        if self.plots:
            out["plots"] = self.plots
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "EvaluationReport":
        """Inverse of :meth:`to_dict`."""
        return cls(predictor=data["predictor"], data=data["data"], settings=data["settings"],
                   skipped=data["counts"]["skipped"], metrics=Metrics.from_dict(data["metrics"]),
                   plots=list(data.get("plots", [])))

    @classmethod
    def read(cls, path: str | os.PathLike) -> "EvaluationReport":
        """A report written by ``motionscale evaluate --out``."""
        from motionscale.errors import DataError

        data = read_json(path, "an evaluation report")
        try:
            return cls.from_dict(data)
        except (KeyError, TypeError) as exc:
            raise DataError(f"not an evaluation report of this version (missing or unexpected {exc})", path=path) from None
