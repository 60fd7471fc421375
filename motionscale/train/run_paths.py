"""The files of one run folder, by name: what training writes and what a study's worker adds.

Importable without torch, so the study, collection and reports name a run's files through
:class:`RunPaths` instead of string literals (``train.checkpoint.RunDirectory`` adds the
checkpoint's reading and writing on top of it).

    config.json          the resolved settings (written once when the run starts)
    metrics.jsonl        one JSON object per logged step / validation pass
    tb/                  TensorBoard event files
    checkpoint.pt        the last good state, written atomically
    summary.json         written when training is complete
    job.json             a study run's job: its TrainConfig and evaluation settings
    evaluation.json      a study run's open-loop evaluation report
    evaluation_wall_s.txt  the seconds that evaluation took
    plots/               pictures of predicted modes of that evaluation
    error.json           why a study run failed (message and traceback tail)
    log.txt              a study run's stdout and stderr
    worker.pid           the process id of a study run's local worker
"""

from __future__ import annotations

import os
from pathlib import Path


class RunPaths:
    """Paths of the files of the run folder ``root`` (nothing is read or created)."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.config = self.root / "config.json"
        self.metrics = self.root / "metrics.jsonl"
        self.tensorboard = self.root / "tb"
        self.checkpoint = self.root / "checkpoint.pt"
        self.summary = self.root / "summary.json"
        self.job = self.root / "job.json"
        self.evaluation = self.root / "evaluation.json"
        self.evaluation_wall = self.root / "evaluation_wall_s.txt"
        self.plots = self.root / "plots"
        self.error = self.root / "error.json"
        self.log = self.root / "log.txt"
        self.worker_pid = self.root / "worker.pid"
