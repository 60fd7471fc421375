"""How well the motion tokens reproduce real trajectories: reconstruction error and clipping.

Every agent valid at a scene's current step with at least one valid future target is encoded
(a superset of ``tracks_to_predict``: the tokenizer must serve every modeled agent, and the
"nearest valid" fill-in agents are any agents). The error of a step is the distance between
the decoded position and the ground truth, over steps whose ground truth is valid.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from motionscale.data.scene import Scene
from motionscale.tokens.tokenizer import (
    TokenizerConfig,
    VerletTokenizer,
    action_stride,
    motion_targets,
    step_rate_problem,
)

HORIZONS_S: dict[str, float] = {"3s": 3.0, "5s": 5.0, "8s": 8.0}
"""Named horizons (seconds after the current step); ``last`` (each agent's last valid target)
is added by the report."""


def _scene_targets(scene: Scene, tokenizer: VerletTokenizer, num_future: int, scene_steps_per_second: float):
    tracks = scene.tracks
    stride = action_stride(tokenizer.config, scene_steps_per_second)
    return motion_targets(tracks.xy, tracks.field("heading"), tracks.velocity, tracks.valid,
                          scene.current_index, num_future, stride, 1.0 / scene_steps_per_second)


def _reconstruction(targets, tokenizer: VerletTokenizer) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    encoded = tokenizer.encode(targets.future_xy, targets.future_valid, targets.current_xy,
                               targets.current_heading, targets.previous_delta, targets.current_valid)
    keep = encoded.valid.any(axis=1)
    error = np.linalg.norm(encoded.reconstruction - np.where(encoded.valid[..., None], targets.future_xy, 0.0), axis=-1)
    return error[keep], encoded.valid[keep], encoded.clipped[keep]


def _count_non_finite(scene: Scene, targets) -> int:
    """Agents flagged valid now, with a valid future target, whose current pose or a valid
    target is NaN / infinite (the tokenizer cannot encode those states)."""
    checked = scene.tracks.valid[:, scene.current_index] & targets.future_valid.any(axis=1)
    bad_now = ~targets.current_valid  # motion_targets clears the flag of a non-finite pose
    bad_future = (targets.future_valid & ~np.isfinite(targets.future_xy).all(axis=-1)).any(axis=1)
    return int((checked & (bad_now | bad_future)).sum())


def scene_reconstruction(
    scene: Scene, tokenizer: VerletTokenizer, num_future: int, scene_steps_per_second: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Encode the checked agents of ``scene``; returns ``error [A', T]`` metres, ``valid
    [A', T]`` and ``clipped [A', T]`` for the A' agents valid now with a valid future target
    (agents whose current pose is not finite cannot be encoded and are not among them)."""
    return _reconstruction(_scene_targets(scene, tokenizer, num_future, scene_steps_per_second), tokenizer)


@dataclass
class ReconstructionReport:
    """Accumulates :func:`scene_reconstruction` results over scenes."""

    num_future: int
    steps_per_second: float
    scenes: int = 0
    skipped_scenes: int = 0
    non_finite_agents: int = 0
    agents: int = 0
    valid_steps: int = 0
    clipped_steps: int = 0
    errors: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def add(self, error: np.ndarray, valid: np.ndarray, clipped: np.ndarray) -> None:
        """Add one scene's arrays."""
        self.scenes += 1
        self.agents += error.shape[0]
        self.valid_steps += int(valid.sum())
        self.clipped_steps += int((clipped & valid).sum())
        for name, step in self.horizon_steps().items():
            self.errors.setdefault(name, []).append(error[valid[:, step], step])
        if error.shape[0]:
            last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
            self.errors.setdefault("last", []).append(error[np.arange(error.shape[0]), last])

    def horizon_steps(self) -> dict[str, int]:
        """Target index of each named horizon that the future window reaches."""
        steps = {name: int(round(s * self.steps_per_second)) - 1 for name, s in HORIZONS_S.items()}
        return {name: i for name, i in steps.items() if 0 <= i < self.num_future}

    def summary(self) -> dict:
        """``{"agents", "scenes", "skipped_scenes", "non_finite_agents", "horizons": {name: {"mean",
        "p99", "max", "n"}}, "clipped_fraction"}`` (statistics None where no agent reaches a
        horizon). ``non_finite_agents`` counts the agents valid now with a valid future target
        whose current pose or some valid target is NaN / infinite: those states are left out of
        the errors (the whole agent when its current pose is), and counted here."""
        horizons = {}
        for name in [*HORIZONS_S, "last"]:
            parts = self.errors.get(name, [])
            values = np.concatenate(parts) if parts else np.zeros(0)
            if values.size:
                horizons[name] = {"mean": float(values.mean()), "p99": float(np.percentile(values, 99)),
                                  "max": float(values.max()), "n": int(values.size)}
            else:
                horizons[name] = {"mean": None, "p99": None, "max": None, "n": 0}
        return {
            "agents": self.agents,
            "scenes": self.scenes,
            "skipped_scenes": self.skipped_scenes,
            "non_finite_agents": self.non_finite_agents,
            "horizons": horizons,
            "clipped_fraction": self.clipped_steps / self.valid_steps if self.valid_steps else 0.0,
        }


def check_scenes(
    scenes: Iterable[Scene], config: TokenizerConfig, num_future: int, scene_steps_per_second: float = 10.0
) -> dict:
    """Reconstruction error and clipping of ``num_future`` tokens over all ``scenes``
    (:meth:`ReconstructionReport.summary`); scenes without steps or at another step rate are
    counted in ``skipped_scenes``."""
    tokenizer = VerletTokenizer(config)
    report = ReconstructionReport(num_future=num_future, steps_per_second=config.steps_per_second)
    for scene in scenes:
        if scene.num_steps == 0 or step_rate_problem(scene.timestamps, scene_steps_per_second) is not None:
            report.skipped_scenes += 1
            continue
        targets = _scene_targets(scene, tokenizer, num_future, scene_steps_per_second)
        report.non_finite_agents += _count_non_finite(scene, targets)
        report.add(*_reconstruction(targets, tokenizer))
    return report.summary()
