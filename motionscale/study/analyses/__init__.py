"""The study's follow-up analyses: each works on the finished runs of a study folder, writes its
results into its own folder there, and gives the report a section.

Every analysis is a module of this package with the same three parts:

- its settings, a frozen dataclass whose fields (:func:`motionscale.settings.setting`) make the
  flags of ``study <analysis>`` (:func:`motionscale.cliargs.add_settings_arguments`);
- ``run(folder, settings, *, progress=True) -> result``: the analysis on the
  :class:`~motionscale.study.folder.StudyFolder`, resumable (what is already in its folder is
  read, not redone), returning a typed result;
- ``report_section(folder, figures_dir, formats) -> ReportSection | None``: its part of ``study
  report`` (:class:`~motionscale.study.page.ReportSection`) from what ``run`` wrote, None when
  it has not been run, so the report never recomputes an analysis.

:data:`ANALYSES` lists them in the order of their report sections; the runs an analysis works on
are chosen by :mod:`~motionscale.study.analyses.selection`.
"""

from __future__ import annotations

from pathlib import Path

from motionscale.study.analyses import ablations, closedloop, inference, transfer
from motionscale.study.folder import StudyFolder
from motionscale.study.page import ReportSection

ANALYSES = (inference, transfer, ablations, closedloop)
"""The analysis modules, in the order their sections appear in the report."""


def collect_sections(folder: StudyFolder, figures_dir: Path, formats: tuple[str, ...],
                     analyses=ANALYSES) -> list[ReportSection]:
    """The report sections of every analysis of ``analyses`` that has results in ``folder``, in
    that order (their figures written into ``figures_dir`` in ``formats``)."""
    sections = []
    for analysis in analyses:
        section = analysis.report_section(folder, figures_dir, formats)
        if section is not None:
            sections.append(section)
    return sections
