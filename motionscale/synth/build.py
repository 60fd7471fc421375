"""Input files of one simulation run: the road network (``netgenerate``) and its demand (``randomTrips``).

Everything is written into a scratch folder and seeded from :class:`~motionscale.synth.presets.RunParams`,
so the same parameters give the same files. Tool failures raise :class:`SimulationError`, which the
engine treats as "retry with the next seed".

A scratch folder is marked with its owner (host and process id): a run killed with SIGKILL cannot
remove its folder, so each new run removes the marked sibling folders whose owner process on this
host is gone.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from motionscale.errors import MotionscaleError
from motionscale.synth.demand import (add_parking_arrivals, parking_areas, write_freeway_trips, write_parked_vehicles,
                                      write_parking)
from motionscale.synth.network import reshape_plain_network
from motionscale.synth.presets import RunParams
from motionscale.synth.runtime import sumo_binary, sumo_home, sumo_tool


class SimulationError(MotionscaleError):
    """A SUMO tool or the simulation failed for one run (the engine retries with another seed)."""


@dataclass(frozen=True)
class RunFiles:
    """The files a run's simulation loads (``additional`` beyond the vehicle types: parking areas)."""

    network: Path
    vehicle_types: Path
    routes: tuple[Path, ...]
    additional: tuple[Path, ...] = ()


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
        optional = {"accel": t.accel, "decel": t.decel, "lcCooperative": t.lc_cooperative}
        attrs.update({k: f"{v:.3f}" for k, v in optional.items() if v is not None})
        lines.append("        <vType " + " ".join(f"{k}={quoteattr(v)}" for k, v in attrs.items()) + "/>")
    lines += ["    </vTypeDistribution>", "</additional>", ""]
    path.write_text("\n".join(lines))


def _urban_network(params: RunParams, workdir: Path) -> Path:
    """netgenerate's topology, reshaped (:mod:`~motionscale.synth.network`), built by netconvert."""
    plan = params.urban.plan
    prefix = workdir / "plain"
    _finish(_start([str(sumo_binary("netgenerate")), *plan.netgenerate_args, "--seed", str(params.seed),
                    "--no-warnings", "--plain-output-prefix", str(prefix)], workdir),
            "netgenerate", Path(f"{prefix}.edg.xml"))
    nodes, edges = reshape_plain_network(plan, prefix, params.seed)
    network = workdir / "net.net.xml"
    turnarounds = [] if params.urban.levers.uturns else ["--no-turnarounds.except-deadend"]
    _finish(_start([str(sumo_binary("netconvert")), "--node-files", str(nodes), "--edge-files", str(edges),
                    "--crossings.guess", "--roundabouts.guess", "--ramps.guess", "--junctions.corner-detail", "5",
                    *plan.netconvert_args, *turnarounds, "--seed", str(params.seed), "--no-warnings",
                    "--output-file", str(network)], workdir),
            "netconvert", network)
    return network


OWNER_FILE = ".motionscale-synth-owner"
"""Marker in a scratch folder: ``host pid`` of the process using it."""


def _owner_gone(marker: Path) -> bool:
    try:
        host, pid_text = marker.read_text().split()
        pid = int(pid_text)
    except (OSError, ValueError):
        return False  # unreadable or being written: leave the folder alone
    if host != socket.gethostname() or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return False


def remove_abandoned_scratch(parent: Path) -> list[Path]:
    """Remove the marked scratch folders in ``parent`` whose owner process (on this host) is gone;
    returns them. A reused process id keeps a folder, never the reverse."""
    removed = []
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        marker = entry / OWNER_FILE
        if marker.is_file() and _owner_gone(marker):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    return removed


def build_run_files(params: RunParams, workdir: Path, duration: float, record_start: float | None = None) -> RunFiles:
    """Generate the network and ``duration`` seconds of demand for ``params`` into ``workdir``.

    ``record_start`` (default: the warm-up's end) is when recording begins; urban runs time their
    parking manoeuvres after it. ``workdir`` is marked as this process's scratch folder, and
    abandoned sibling folders are removed first (:func:`remove_abandoned_scratch`).
    """
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / OWNER_FILE).write_text(f"{socket.gethostname()} {os.getpid()}\n")
    remove_abandoned_scratch(workdir.parent)
    network = workdir / "net.net.xml"
    if params.urban is None:
        _finish(_start([str(sumo_binary("netgenerate")), *params.netgenerate_args, "--seed", str(params.seed),
                        "--no-turnarounds.except-deadend", "--no-warnings", "--output-file", str(network)], workdir),
                "netgenerate", network)
    else:
        network = _urban_network(params, workdir)
    vtypes = workdir / "vtypes.add.xml"
    write_vehicle_types(params, vtypes)
    random_trips = str(sumo_tool("randomTrips.py"))
    end = f"{duration:.1f}"
    via_edges = params.urban.levers.via_edges if params.urban else 0
    via = ["--intermediate", str(via_edges)] if via_edges > 0 else []
    commands = {
        workdir / "vehicles.trips.xml": [
            "--insertion-density", f"{params.vehicle_density:.1f}", "--prefix", "v", "--fringe-factor", "5",
            "--min-distance", "150", *via,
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
    if params.urban is None:
        return RunFiles(network=network, vehicle_types=vtypes, routes=tuple(commands))
    routes = tuple(commands)
    if params.urban.freeway_flow > 0:
        routes += (workdir / "freeway.trips.xml",)
        write_freeway_trips(params, duration, routes[-1], np.random.default_rng([params.seed, 0xF7]))
    return _add_parking(params, workdir, network, vtypes, routes,
                        params.warmup_seconds if record_start is None else record_start, duration)


def _add_parking(params: RunParams, workdir: Path, network: Path, vtypes: Path, routes: tuple[Path, ...],
                 record_start: float, duration: float) -> RunFiles:
    rng = np.random.default_rng(params.seed + 1)
    areas = parking_areas(network, params.urban.levers.bay_share, rng)
    if not areas:
        return RunFiles(network=network, vehicle_types=vtypes, routes=routes)
    parking = workdir / "parking.add.xml"
    write_parking(areas, parking)
    parked = workdir / "parked.rou.xml"
    free = write_parked_vehicles(params, areas, record_start, duration, parked, rng)
    add_parking_arrivals(routes[0], areas, free, params.urban.levers.parking_arrivals, record_start, rng)
    return RunFiles(network=network, vehicle_types=vtypes, routes=(parked, *routes), additional=(parking,))
