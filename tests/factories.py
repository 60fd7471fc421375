"""Synthetic tracks shared by the tests (one factory each, instead of a copy per test file)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from motionscale.data.scene import State


def straight_state(steps: int, current: int, at: tuple[float, float], heading: float, speed: float,
                   z: float = 0.0, size: tuple[float, float, float] = (4.5, 2.0, 1.6)) -> np.ndarray:
    """``[steps, 9]`` states at 10 Hz moving at ``speed`` along ``heading``, at ``at`` at step ``current``."""
    t = (np.arange(steps) - current) * 0.1
    direction = np.array([np.cos(heading), np.sin(heading)])
    state = np.zeros((steps, 9))
    state[:, State.XY] = np.asarray(at) + speed * t[:, None] * direction
    state[:, 2] = z
    state[:, State.BOX] = size
    state[:, State.HEADING] = heading
    state[:, State.VELOCITY] = speed * direction
    return state


def sumo_shards(root: Path, *, scenarios: int, seed: int, name: str = "") -> Path:
    """WOMD-preset training shards of ``scenarios`` fresh SUMO scenes of 9.1 s (``root/sumo<name>``
    prepared into ``root/shards<name>``, a quarter of the scenarios for validation), made through
    the command line as a user makes them; returns the shards folder."""
    from motionscale.cli import main

    sumo, shards = root / f"sumo{name}", root / f"shards{name}"
    assert main(["data", "synth", "--out", str(sumo), "--scenarios", str(scenarios), "--seed", str(seed),
                 "--segment-seconds", "9.1"]) == 0
    assert main(["data", "prepare", str(sumo), "--preset", "womd", "--out", str(shards), "--val-fraction", "0.25"]) == 0
    return shards
