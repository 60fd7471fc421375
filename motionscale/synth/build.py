"""Input files of one simulation run: the road network (``netgenerate``) and its demand (``randomTrips``).

Everything is written into a scratch folder and seeded from :class:`~motionscale.synth.presets.RunParams`,
so the same parameters give the same files. Tool failures raise :class:`SimulationError`, which the
engine treats as "retry with the next seed".
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

from motionscale.errors import MotionscaleError
from motionscale.synth.presets import RunParams
from motionscale.synth.runtime import sumo_binary, sumo_home, sumo_tool


class SimulationError(MotionscaleError):
    """A SUMO tool or the simulation failed for one run (the engine retries with another seed)."""


@dataclass(frozen=True)
class RunFiles:
    """The files a run's simulation loads."""

    network: Path
    vehicle_types: Path
    routes: tuple[Path, ...]


def _start(command: list[str], workdir: Path) -> subprocess.Popen:
    env = dict(os.environ, SUMO_HOME=str(sumo_home()))
    return subprocess.Popen(command, cwd=workdir, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def _finish(proc: subprocess.Popen, what: str, output: Path) -> None:
    text, _ = proc.communicate()
    if proc.returncode != 0 or not output.is_file():
        lines = [line for line in text.splitlines() if "Error" in line] or [f"exit status {proc.returncode}"]
        raise SimulationError(f"{what} failed: {lines[-1].strip()}")


def write_vehicle_types(params: RunParams, path: Path) -> None:
    """Write the run's ``vTypeDistribution`` (id ``mix``) as a SUMO additional file."""
    lines = ["<additional>", '    <vTypeDistribution id="mix">']
    for t in params.vehicle_types:
        attrs = {
            "id": t.type_id, "vClass": t.vclass, "probability": f"{t.probability:.4f}",
            "length": f"{t.length}", "width": f"{t.width}", "height": f"{t.height}",
            "sigma": f"{t.sigma:.3f}", "tau": f"{t.tau:.3f}", "speedFactor": f"{t.speed_factor:.3f}",
            "speedDev": f"{t.speed_dev:.3f}", "lcAssertive": f"{t.lc_assertive:.3f}",
            "lcSpeedGain": f"{t.lc_speed_gain:.3f}",
        }
        lines.append("        <vType " + " ".join(f"{k}={quoteattr(v)}" for k, v in attrs.items()) + "/>")
    lines += ["    </vTypeDistribution>", "</additional>", ""]
    path.write_text("\n".join(lines))


def build_run_files(params: RunParams, workdir: Path, duration: float) -> RunFiles:
    """Generate the network and ``duration`` seconds of demand for ``params`` into ``workdir``."""
    workdir.mkdir(parents=True, exist_ok=True)
    network = workdir / "net.net.xml"
    _finish(_start([str(sumo_binary("netgenerate")), *params.netgenerate_args, "--seed", str(params.seed),
                    "--no-turnarounds.except-deadend", "--no-warnings", "--output-file", str(network)], workdir),
            "netgenerate", network)
    vtypes = workdir / "vtypes.add.xml"
    write_vehicle_types(params, vtypes)
    random_trips = str(sumo_tool("randomTrips.py"))
    end = f"{duration:.1f}"
    commands = {
        workdir / "vehicles.trips.xml": [
            "--insertion-density", f"{params.vehicle_density:.1f}", "--prefix", "v", "--fringe-factor", "5",
            "--min-distance", "150",
            "--trip-attributes", 'type="mix" departLane="best" departSpeed="max"',
        ],
    }
    if params.pedestrian_density > 0:
        commands[workdir / "persons.trips.xml"] = [
            "--insertion-density", f"{params.pedestrian_density:.1f}", "--prefix", "p", "--pedestrians",
            "--allow-fringe", "--min-distance", "50",
        ]
    # randomTrips is mostly interpreter start-up and network parsing: run the calls side by side.
    procs = []
    for out, extra in commands.items():
        cmd = [sys.executable, random_trips, "-n", str(network), "-o", str(out), "-b", "0", "-e", end,
               "--seed", str(params.seed), "--no-validate", *extra]
        procs.append((out, _start(cmd, workdir)))
    errors = []
    for out, proc in procs:  # wait for every call before reporting, so none is left running
        try:
            _finish(proc, f"randomTrips ({out.name})", out)
        except SimulationError as exc:
            errors.append(exc)
    if errors:
        raise errors[0]
    return RunFiles(network=network, vehicle_types=vtypes, routes=tuple(commands))
