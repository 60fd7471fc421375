"""The terminal table of an evaluation report."""

from __future__ import annotations

from motionscale.evaluate.evaluator import GROUPS
from motionscale.evaluate.results import EvaluationReport


def _num(value, digits: int = 3) -> str:
    return "-" if value is None or value < 0 else f"{value:.{digits}f}"


def format_report(report: EvaluationReport) -> str:
    """Readable tables: the displacement metrics per agent group, then the WOMD metrics per type
    and horizon (``-`` marks an empty group, or a type without any prediction, the op's -1)."""
    settings, metrics = report.settings, report.metrics
    lines = [
        f"predictor: {report.predictor['name']}   data: {report.data['path']} ({report.data['kind']})",
        f"examples: {metrics.examples}   scenes: {metrics.scenes}   "
        f"skipped windows: {sum(report.skipped.values())}   agents: {settings['agents']}",
        "",
        f"displacement, K = {settings['modes']} modes (metres, 2 Hz, {settings['horizon_s']:g} s)",
        f"  {'group':<11}{'agents':>8}{'minADE':>9}{'minFDE':>9}{'wADE':>9}",
    ]
    for group in GROUPS:
        row = metrics.displacement[group]
        lines.append(f"  {group:<11}{row.agents:>8}{_num(row.min_ade):>9}{_num(row.min_fde):>9}{_num(row.wade):>9}")
    lines += ["", f"WOMD motion metrics, K = {settings['womd_modes']} modes",
              f"  {'type':<11}{'horizon':>8}{'minADE':>9}{'minFDE':>9}{'miss':>8}{'overlap':>9}{'mAP':>8}{'softmAP':>9}"]
    for name, horizons in metrics.womd.items():
        for horizon, m in horizons.items():
            lines.append(
                f"  {name:<11}{horizon:>8}{_num(m.min_ade):>9}{_num(m.min_fde):>9}{_num(m.miss_rate):>8}"
                f"{_num(m.overlap_rate):>9}{_num(m.mean_average_precision):>8}{_num(m.soft_mean_average_precision):>9}")
    lines += ["", f"{metrics.wall_s:.1f} s, {_num(metrics.examples_per_s, 2)} examples/s"]
    return "\n".join(lines)
