"""Whole-study throughput: training FLOPs spent per wall second of a finished study, against the bare
model step (forward + backward + AdamW on a synthetic batch, as the study's calibration measured it).

    python bench/study_throughput.py STUDY_DIR [--json] [--wall-s SECONDS]

Three levels, each FLOPs (the Appendix A count, 3 x forward x examples) per second:

- ``bare_step``: the calibration's step time of each run's shape and precision, averaged over runs
  weighted by their FLOPs — what the model alone could do with the study's batch and threads;
- ``in_run``: each run's FLOPs over its training wall time (``summary.json``: loader, logging,
  validation, checkpoints included), the same weighting;
- ``whole_study``: all runs' FLOPs over the study's wall time (``timing.json`` of its sessions, or
  ``--wall-s``), per core-slot, i.e. including data generation, process start-up, evaluation and
  idle slots; and the same across the whole machine (times the parallel runs).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def measure(study: Path, wall_s: float | None = None) -> dict:
    """The three throughputs of a finished study folder (see the module docstring)."""
    from motionscale.study.folder import StudyFolder, read_record

    folder = StudyFolder(study)
    calibration = json.loads(folder.calibration_file.read_text())
    timing = read_record(folder.timing_file, [])
    flops = bare_s = run_s = 0.0
    runs = 0
    for planned in folder.plan():
        paths = folder.run(planned.id)
        if not paths.summary.exists():
            continue
        summary = json.loads(paths.summary.read_text())
        job = json.loads(paths.job.read_text())
        threads, precision = job["train"]["threads"], job["train"]["precision"]
        step = None
        for key, table in calibration.items():
            if key.startswith(f"batch{summary['batch']}_threads{threads}_"):
                step = table.get(f"{planned.layers}x{planned.width}", {}).get(precision)
        if step is None:
            continue
        runs += 1
        flops += summary["flops_spent"]
        bare_s += summary["steps"] * step
        run_s += summary["wall_time_s"]
    total_wall = wall_s if wall_s is not None else sum(t["total_s"] for t in timing) or None
    slots = timing[-1]["parallel_runs"] if timing else 1
    out = {"study": str(study), "runs": runs, "flops": flops,
           "bare_step_flops_per_s": flops / bare_s if bare_s else None,
           "in_run_flops_per_s": flops / run_s if run_s else None,
           "whole_study_s": total_wall, "parallel_runs": slots}
    if total_wall:
        out["whole_study_flops_per_s"] = flops / total_wall
        out["whole_study_flops_per_s_per_slot"] = flops / total_wall / slots
        out["whole_study_vs_bare_step"] = out["whole_study_flops_per_s_per_slot"] / out["bare_step_flops_per_s"]
    if run_s and bare_s:
        out["in_run_vs_bare_step"] = bare_s / run_s
    return out


def main() -> None:
    """Print the measurement (a table, or JSON with --json)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study", type=Path, help="a finished study folder (motionscale study run --out)")
    parser.add_argument("--wall-s", type=float, help="the study's wall time, when it has no timing.json")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args()
    result = measure(args.study, args.wall_s)
    if args.json:
        print(json.dumps(result, indent=1))
        return
    for key, value in result.items():
        print(f"{key:<36}{value:.4g}" if isinstance(value, float) else f"{key:<36}{value}")


if __name__ == "__main__":
    main()
