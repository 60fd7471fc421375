"""Report sections contributed by the study's follow-up analyses (inference scaling, transfer,
scene-reliance ablations, closed loop).

Each analysis writes its own results under the study folder (``DIR/<name>/``) with its own command;
the report only reads them. A section module exposes ``report_section(study_dir, figures_dir,
formats) -> ReportSection | None`` — ``None`` when that analysis has not been run in this study —
and is listed in ``SECTION_MODULES``, so adding an analysis to the report is one module and one
line here, and ``study report`` never recomputes an analysis.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path

SECTION_MODULES: tuple[str, ...] = (
    "motionscale.study.inference",
    "motionscale.study.transfer",
    "motionscale.study.ablations",
    "motionscale.study.closedloop",
)
"""Modules with a ``report_section`` function, in the order their sections appear."""


@dataclass(frozen=True)
class ReportSection:
    """One analysis' part of the report: a heading, its HTML body (tables, text), the figures to
    embed after the body, and the numbers that go into ``fits.json`` under ``key``."""

    key: str
    title: str
    body_html: str
    figures: tuple[Path, ...] = ()
    captions: dict[str, str] = field(default_factory=dict)
    """Figure file stem -> caption."""
    fits: dict = field(default_factory=dict)


def read_rows(path: Path) -> list[dict]:
    """The rows of an analysis' CSV table (written with ``scaling.table.write_runs_csv``) as dicts
    of column -> raw value; empty when the file does not exist."""
    from motionscale.scaling.table import read_runs

    if not Path(path).exists():
        return []
    table = read_runs(path)
    return [{name: table.raw[name][i] for name in table.raw} for i in range(len(table))]


def collect_sections(study_dir: Path, figures_dir: Path, formats: tuple[str, ...],
                     modules: tuple[str, ...] = SECTION_MODULES) -> list[ReportSection]:
    """The sections of every analysis that has results in ``study_dir``, in ``modules`` order."""
    sections = []
    for name in modules:
        section = importlib.import_module(name).report_section(study_dir, figures_dir, formats)
        if section is not None:
            sections.append(section)
    return sections
