"""A study folder: the place of every file of a study, and what the folder records.

Layout::

    spec.toml            the resolved spec (a later run with another spec is refused)
    spec_record.json     its fields and digest as the study started (an edited spec.toml is refused)
    plan.json            the current plan (the window runs plus any widening)
    widenings.json       sizes added to bands whose vertex fell outside their sizes
    calibration.json     measured seconds per training step per shape and precision
    timing.json          wall time of every `study run` session (data, total) and the load average
    data/                the shared data, made once: data/sumo (the synthesised scenarios), data/shards,
                         data/ready.json (the data spec's digest)
    runs/<id>/           one run folder per planned run (its files: train.run_paths.RunPaths)
    runs.csv, runs.parquet   the runs table (``study collect``)
    report/              ``study report``: report.html, fits.json, figures/
    slurm/               submitit's files, when the slurm executor runs the study
    inference/, transfer/, ablations/, closedloop/   the follow-up analyses' results (study.analyses)
    .lock                held by the command writing the folder

A folder of runs inside a study (``transfer/``: its own plan.json and runs/) is a
:class:`StudyFolder` too. Importable without torch; nothing is read or created until asked.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from motionscale.errors import ConfigError
from motionscale.io import atomic_write, differing_keys, exclusive_lock, json_safe, plain_name, read_json, write_json
from motionscale.scaling.table import RunsTable, read_runs
from motionscale.study.plan import PlannedRun, estimate_seconds, plan_study
from motionscale.study.spec import StudySpec, load_spec
from motionscale.train.run_paths import RunPaths

def read_record(path: Path, default):
    """A JSON record's value, or ``default`` when the file is absent (a damaged one is a
    :class:`~motionscale.errors.DataError` naming it)."""
    if not path.exists():
        return default
    return read_json(path, f"the study's {path.name}")


class StudyFolder:
    """The study folder ``root``: its paths (module docstring) and its records."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.spec_file = self.root / "spec.toml"
        self.spec_record = self.root / "spec_record.json"
        self.plan_file = self.root / "plan.json"
        self.widenings_file = self.root / "widenings.json"
        self.calibration_file = self.root / "calibration.json"
        self.timing_file = self.root / "timing.json"
        self.data = self.root / "data"
        self.sumo = self.data / "sumo"
        self.shards = self.data / "shards"
        self.data_ready = self.data / "ready.json"
        self.runs_dir = self.root / "runs"
        self.runs_csv = self.root / "runs.csv"
        self.runs_parquet = self.root / "runs.parquet"
        self.report = self.root / "report"
        self.report_html = self.report / "report.html"
        self.report_fits = self.report / "fits.json"
        self.report_figures = self.report / "figures"
        self.slurm = self.root / "slurm"
        self.lock_file = self.root / ".lock"
        self.inference = self.root / "inference"
        self.transfer = self.root / "transfer"
        self.ablations = self.root / "ablations"
        self.closedloop = self.root / "closedloop"

    def __repr__(self) -> str:
        return f"StudyFolder({str(self.root)!r})"

    def run(self, run_id: str) -> RunPaths:
        """The files of run ``run_id``'s folder, ``runs/<id>/``; an id that is not a plain name
        (a tampered plan or runs table: ``..``, a separator, an absolute path) is refused."""
        return RunPaths(self.runs_dir / plain_name(run_id, "run id", path=self.plan_file))

    def spec(self) -> StudySpec:
        """The spec recorded in the folder; a ``spec.toml`` edited since the study started (its
        fields against ``spec_record.json``, written with it) is refused, naming the fields, as
        its runs, plan and table were made from the recorded one."""
        if not self.spec_file.exists():
            raise ConfigError(f"{self.root}: not a study folder (no {self.spec_file.name}; "
                              "`motionscale study run` makes one)")
        spec = load_spec(self.spec_file)
        if self.spec_record.exists():
            recorded = read_json(self.spec_record, "the study's recorded spec")
            if not isinstance(recorded, dict) or not isinstance(recorded.get("fields"), dict):
                raise ConfigError(f"{self.spec_record}: not a recorded study spec (no 'fields' table)")
            if recorded.get("digest") != spec.digest():
                fields = differing_keys(recorded["fields"], _fields(spec))
                raise ConfigError(f"{self.spec_file}: edited since the study started (differing from "
                                  f"{self.spec_record.name}: {', '.join(fields) or 'the digest'}); restore those "
                                  "settings, or start a new study folder with the edited spec")
        return spec

    def bind(self, spec: StudySpec) -> None:
        """Record ``spec`` in the folder, or refuse a spec other than the recorded one, naming
        the fields that differ (the study's name and preset do not count)."""
        if not self.spec_file.exists():
            with atomic_write(self.spec_file, "w") as handle:
                handle.write(spec.to_toml())
        recorded = self.spec()
        if not self.spec_record.exists():  # a study folder made before the record existed gets it now
            write_json(self.spec_record, {"digest": recorded.digest(), "fields": _fields(recorded)})
        if recorded.digest() != spec.digest():
            fields = differing_keys(_fields(recorded), _fields(spec))
            raise ConfigError(f"{self.spec_file}: this folder holds a study of another spec (differing: "
                              f"{', '.join(fields)}); give that spec, or none (`study run --out {self.root}` "
                              "resumes with the recorded one), or a new --out")

    def widenings(self) -> dict[str, list]:
        """The sizes added to bands so far (``widenings.json``: budget -> shapes)."""
        return read_record(self.widenings_file, {})

    def current_plan(self, spec: StudySpec) -> list[PlannedRun]:
        """The plan of ``spec`` with the widenings recorded in the folder (what ``study run``
        writes to ``plan.json``)."""
        return plan_study(spec, widenings=self.widenings())

    def write_plan(self, runs: list[PlannedRun], unique_train_examples: int, validation_examples: int) -> None:
        """Record the plan and the data's sizes in ``plan.json``."""
        write_json(self.plan_file, {"runs": [r.to_dict() for r in runs], "unique_train_examples": unique_train_examples,
                                    "validation_examples": validation_examples})

    def plan(self) -> list[PlannedRun]:
        """The runs recorded in ``plan.json`` (refused under an edited spec: :meth:`spec`)."""
        if self.spec_file.exists():
            self.spec()
        plan = read_record(self.plan_file, None)
        if plan is None:
            raise ConfigError(f"{self.root}: no {self.plan_file.name} (not a study folder, or `study run` never "
                              "started)")
        return [PlannedRun(**fields) for fields in plan["runs"]]

    def run_state(self, run: PlannedRun) -> str:
        """``done`` (summary, and evaluation when the run gets open-loop metrics), ``failed``
        (an error record), ``partial`` (a checkpoint to resume, or an evaluation missing) or
        ``pending``."""
        paths = self.run(run.id)
        if paths.error.exists():
            return "failed"
        if paths.summary.exists() and (not run.open_loop or paths.evaluation.exists()):
            return "done"
        if paths.checkpoint.exists() or paths.summary.exists():
            return "partial"
        return "pending"

    def run_states(self, runs: list[PlannedRun]) -> dict[str, str]:
        """:meth:`run_state` of each run, by id."""
        return {r.id: self.run_state(r) for r in runs}

    def measured_factor(self, runs: list[PlannedRun], timings: dict[str, dict[str, float]],
                        validation_examples: int | None, batch: int) -> tuple[float, int] | None:
        """``(measured / estimated training time, runs)`` over the finished ``runs`` of the folder:
        the bare calibrated step leaves out the loader, the loss bookkeeping and logging, which
        this ratio brings back into later estimates. None before any run has finished."""
        measured = estimated = 0.0
        count = 0
        for run in runs:
            paths = self.run(run.id)
            try:
                summary = json.loads(paths.summary.read_text())
                precision = json.loads(paths.job.read_text())["train"]["precision"]
            except (OSError, ValueError, KeyError):
                continue
            estimate = estimate_seconds(run, timings, precision, validation_examples, batch)
            if estimate:
                measured += summary["wall_time_s"]
                estimated += estimate
                count += 1
        return (measured / estimated, count) if estimated else None

    def lock(self):
        """Hold the folder's lock (:func:`motionscale.io.exclusive_lock`): a second command
        writing the folder gets a one-line :class:`~motionscale.errors.LockedError` naming the
        holder; a killed holder leaves no stale lock."""
        return exclusive_lock(self.root, "study folder")

    def runs_table(self) -> RunsTable:
        """The collected runs table (``runs.csv``)."""
        if not self.runs_csv.exists():
            raise ConfigError(f"{self.root}: no {self.runs_csv.name} (`motionscale study collect` writes it)")
        return read_runs(self.runs_csv)


def _fields(spec: StudySpec) -> dict:
    """``section.field -> value`` of a spec (what its digest covers), as JSON holds them."""
    return json_safe({f"{section}.{name}": value for section, table in spec.to_dict().items()
                      if isinstance(table, dict) for name, value in table.items()})
