"""``study report``: a study's runs table fitted (:mod:`~motionscale.study.fits`), drawn
(:mod:`~motionscale.study.figures`) and written as one self-contained page
(:mod:`~motionscale.study.page`) with the follow-up analyses' sections
(:mod:`~motionscale.study.analyses`), in the study folder's ``report/``: ``report.html``,
``fits.json`` and ``figures/`` (PNG and SVG).
"""

from __future__ import annotations

import json

from motionscale.errors import ConfigError
from motionscale.io import atomic_write
from motionscale.study.analyses import collect_sections
from motionscale.study.collect import collect_study
from motionscale.study.figures import FIGURE_CAPTIONS, write_figures
from motionscale.study.fits import analyse
from motionscale.study.folder import StudyFolder
from motionscale.study.page import check_formats, render_html


def write_report(folder: StudyFolder, *, bootstrap: int = 200, formats=("png", "svg")) -> dict:
    """Fit the study's runs table (collected first when the folder has none) and write
    ``report/`` (report.html, fits.json, figures); returns their paths and the fits' warnings."""
    if not folder.runs_csv.exists():
        if not folder.plan_file.exists():
            raise ConfigError(f"{folder.root}: no runs.csv and no plan.json (run `motionscale study run` first)")
        collect_study(folder)
    check_formats(tuple(formats))
    table = folder.runs_table()
    fits, results = analyse(table, bootstrap=bootstrap)
    figures = write_figures(results, table, folder.report_figures, formats)
    sections = collect_sections(folder, folder.report_figures, tuple(formats))
    fits["sections"] = {section.key: section.fits for section in sections}
    spec_text = folder.spec().to_toml() if folder.spec_file.exists() else "(no spec.toml in the study folder)"
    title = f"Scaling study report: {folder.root.resolve().name}"
    with atomic_write(folder.report_fits, "w") as handle:
        json.dump(fits, handle, indent=1)
    with atomic_write(folder.report_html, "w") as handle:
        handle.write(render_html(fits, figures, FIGURE_CAPTIONS, table, spec_text, title, sections))
    figures = figures + [p for section in sections for p in section.figures]
    return {"html": str(folder.report_html), "fits": str(folder.report_fits), "figures": [str(p) for p in figures],
            "figures_dir": str(folder.report_figures), "warnings": fits["warnings"]}
