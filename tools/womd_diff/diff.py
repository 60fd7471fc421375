"""Differential test of ``motionscale.metrics.womd_motion_metrics`` against the official op (dev only).

    .venv/bin/python tools/womd_diff/diff.py [--seeds 0 1 2 7] [--sizes 16 128 1000] [--variants ...]
        [--objects 64] [--work /tmp/womd_diff] [--op-python /work/womd_venv/bin/python]
        [--make-batch PATH] [--isolate] [--json REPORT.json]
    .venv/bin/python tools/womd_diff/diff.py --write-fixtures tests/data/womd_metrics_diff

Writes every (variant, seed, size) batch of :mod:`cases` to ``--work``, runs the official op on
them in its own venv (``run_op.py``; skipped for batches whose outputs are already there), runs
ours, and prints a Markdown table of the worst absolute difference per output (and the breakdown
where it occurs) for every batch, then the worst per output and breakdown over all batches.
``--isolate`` also runs the op on each scenario alone and lists the scenarios where ours differs.
The exit status is 1 when any difference exceeds ``--tolerance`` (1e-4).

``--write-fixtures DIR`` writes the fixed regression set :data:`FIXTURES` (small batches of every
variant, plus single scenarios isolated from large batches) as compressed npz files and the op's
outputs for them as ``DIR/expected.json``, which ``tests/test_metrics_womd_diff.py`` checks on
every default test run without TensorFlow.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cases import DEFAULT_GENERATOR, VARIANTS, load_generator, make_case  # noqa: E402

from motionscale.metrics import womd_motion_metrics  # noqa: E402

OUTPUTS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision")
INPUT_KEYS = (
    "prediction_trajectory", "prediction_score", "ground_truth_trajectory", "ground_truth_is_valid",
    "prediction_ground_truth_indices", "prediction_ground_truth_indices_mask", "object_type",
)
OP_VERSION = "waymo-open-dataset-tf-2-12-0 1.6.7, tensorflow-cpu 2.13.1 (Python 3.11)"
RUN_OP = Path(__file__).resolve().parent / "run_op.py"

# (variant, seed, scenarios, objects, scenario rows kept or None for all): the committed set.
# The cut-out scenarios are ones where the per-scenario comparison (--isolate) found the old rules
# apart from the op: seed 7 / 2000 rows 440, 846, 888 (888: the issue-19 track, mAP; 440, 846:
# overlap and mAP), seed 2 / 1000 rows 321, 392 (mAP), and k3 seed 7 / 1000 row 871, where a
# predicted corner pokes 4e-6 m into an obstacle (the op's 5e-11 m^2 area threshold).
FIXTURES: tuple[tuple[str, int, int, int, tuple[int, ...] | None], ...] = (
    ("plain", 3, 6, 32, None),
    ("padded_minus1", 4, 6, 32, None),
    ("joint2", 5, 6, 32, None),
    ("k3_unnormalised", 6, 6, 32, None),
    ("k8_logits", 8, 6, 32, None),
    ("tied", 9, 6, 32, None),
    ("plain", 7, 2000, 64, (440, 846, 888)),
    ("plain", 2, 1000, 64, (321, 392)),
    ("k3_unnormalised", 7, 1000, 64, (871,)),
)


def case_name(variant: str, seed: int, scenarios: int, objects: int, rows: tuple[int, ...] | None = None) -> str:
    """File stem of a case."""
    cut = "" if rows is None else "_rows" + "-".join(map(str, rows))
    return f"{variant}_s{seed}_b{scenarios}_a{objects}{cut}"


def ours(arrays: dict[str, np.ndarray]) -> dict:
    """Our outputs on one batch."""
    return womd_motion_metrics(**{key: arrays[key] for key in INPUT_KEYS})


def differences(mine: dict, theirs: dict) -> dict[str, np.ndarray]:
    """Absolute difference per output and breakdown (``[9]`` per output)."""
    return {name: np.abs(np.asarray(mine[name], np.float64) - np.asarray(theirs[name], np.float64)) for name in OUTPUTS}


def run_op(folder: Path, op_python: str, per_scenario: bool) -> None:
    """Run the official op on the stale batches of ``folder`` in its venv."""
    command = [op_python, str(RUN_OP), str(folder)] + (["--per-scenario"] if per_scenario else [])
    subprocess.run(command, check=True)


def _write_case(folder: Path, name: str, arrays: dict[str, np.ndarray], compressed: bool = False) -> Path:
    path = folder / f"{name}.npz"
    if not path.exists():
        (np.savez_compressed if compressed else np.savez)(path, **arrays)
    return path


def _slice(arrays: dict[str, np.ndarray], rows) -> dict[str, np.ndarray]:
    return {key: value[list(rows)] for key, value in arrays.items()}


def diff_cases(args) -> int:
    """Generate, run and compare the requested cases; print the tables; the exit status."""
    generator = load_generator(args.make_batch)
    args.work.mkdir(parents=True, exist_ok=True)
    specs = [(v, s, b) for v in args.variants for s in args.seeds for b in args.sizes]
    for variant, seed, size in specs:
        name = case_name(variant, seed, size, args.objects)
        if not (args.work / f"{name}.npz").exists():
            _write_case(args.work, name, make_case(generator, variant, seed, size, args.objects))
    run_op(args.work, args.op_python, args.isolate)
    names = OUTPUTS
    print("| variant | seed | scenarios | " + " | ".join(names) + " |")
    print("|---|---|---|" + "---|" * len(names))
    worst = {name: np.zeros(9) for name in names}
    report, failed = [], False
    for variant, seed, size in specs:
        name = case_name(variant, seed, size, args.objects)
        with np.load(args.work / f"{name}.npz") as npz:
            arrays = {key: npz[key] for key in npz.files}
        theirs = json.loads((args.work / f"{name}.json").read_text())
        mine = ours(arrays)
        diff = differences(mine, theirs)
        cells = []
        for output in names:
            worst[output] = np.maximum(worst[output], diff[output])
            at = int(np.argmax(diff[output]))
            cells.append(f"{diff[output][at]:.2g} ({theirs['breakdown_names'][at]})" if diff[output][at] else "0")
            failed |= bool(diff[output][at] > args.tolerance)
        print(f"| {variant} | {seed} | {size} | " + " | ".join(cells) + " |", flush=True)
        entry = {"variant": variant, "seed": seed, "scenarios": size, "objects": args.objects,
                 "worst": {output: float(diff[output].max()) for output in names}}
        if args.isolate:
            entry["scenarios_apart"] = _isolate(arrays, theirs["per_scenario"], args.tolerance)
        report.append(entry)
    breakdowns = theirs["breakdown_names"]
    print("\nWorst over all batches, per output and breakdown:\n")
    print("| output | " + " | ".join(breakdowns) + " |")
    print("|---|" + "---|" * len(breakdowns))
    for output in names:
        print(f"| {output} | " + " | ".join(f"{v:.2g}" for v in worst[output]) + " |")
    if args.isolate:
        print("\nScenarios where ours differs from the op run on that scenario alone:")
        for entry in report:
            print(f"  {entry['variant']} seed {entry['seed']} B={entry['scenarios']}: {entry['scenarios_apart']}")
    if args.json:
        args.json.write_text(json.dumps({"op": OP_VERSION, "tolerance": args.tolerance, "cases": report,
                                         "worst": {k: v.tolist() for k, v in worst.items()},
                                         "breakdown_names": breakdowns}, indent=1))
    return int(failed)


def _isolate(arrays: dict[str, np.ndarray], per_scenario: list[dict], tolerance: float) -> dict[int, list[str]]:
    """Per scenario row whose outputs differ, the outputs that differ."""
    apart = {}
    for row, theirs in enumerate(per_scenario):
        diff = differences(ours(_slice(arrays, [row])), theirs)
        bad = [output for output, d in diff.items() if d.max() > tolerance]
        if bad:
            apart[row] = bad
    return apart


def write_fixtures(args) -> int:
    """Write :data:`FIXTURES` and the op's outputs for them into ``args.write_fixtures``."""
    generator = load_generator(args.make_batch)
    folder = args.write_fixtures
    folder.mkdir(parents=True, exist_ok=True)
    for variant, seed, size, objects, rows in FIXTURES:
        arrays = make_case(generator, variant, seed, size, objects)
        if rows is not None:
            arrays = _slice(arrays, rows)
        _write_case(folder, case_name(variant, seed, size, objects, rows), arrays, compressed=True)
    run_op(folder, args.op_python, per_scenario=False)
    expected = {"op": OP_VERSION, "generator": "shared/tools/womd_metrics_diff/make_batch.py + tools/womd_diff/cases.py",
                "cases": {}}
    for variant, seed, size, objects, rows in FIXTURES:
        name = case_name(variant, seed, size, objects, rows)
        outputs = json.loads((folder / f"{name}.json").read_text())
        expected["cases"][f"{name}.npz"] = {
            "variant": variant, "seed": seed, "scenarios": size, "objects": objects,
            "rows": None if rows is None else list(rows), **outputs,
        }
        (folder / f"{name}.json").unlink()
    (folder / "expected.json").write_text(json.dumps(expected, indent=1))
    return 0


def main() -> None:
    """Parse the arguments and run the comparison or write the fixtures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 7])
    parser.add_argument("--sizes", type=int, nargs="+", default=[16, 128, 1000])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--objects", type=int, default=64)
    parser.add_argument("--work", type=Path, default=Path("/tmp/womd_diff"))
    parser.add_argument("--op-python", default="/work/womd_venv/bin/python")
    parser.add_argument("--make-batch", type=Path, default=DEFAULT_GENERATOR)
    parser.add_argument("--tolerance", type=float, default=1e-4)
    parser.add_argument("--isolate", action="store_true", help="also compare scenario by scenario")
    parser.add_argument("--json", type=Path, help="write the report as JSON too")
    parser.add_argument("--write-fixtures", type=Path, help="write the committed regression set here instead")
    args = parser.parse_args()
    sys.exit(write_fixtures(args) if args.write_fixtures else diff_cases(args))


if __name__ == "__main__":
    main()
