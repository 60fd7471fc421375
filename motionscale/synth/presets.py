"""Scenario presets: the random distributions a simulation run's network, demand and drivers come from.

A :class:`RunParams` is everything one simulation run needs, drawn from a preset with a seeded
``numpy`` generator, so a run is a pure function of its seed:

- ``city``: grid or spider networks, blocks of 100-250 m, 1-3 lanes per edge, 30-60 km/h, mostly
  signalised junctions (some all-way stop or priority), sidewalks and crossings; cars, trucks,
  buses, motorcycles, bicycles and pedestrians.
- ``highway``: one long straight multi-lane road (2-3 lanes, 80-120 km/h) with signalised
  side-road junctions every 400-800 m (an expressway-like arterial; netgenerate makes no ramps);
  cars, trucks and buses only.
- ``mixed``: per run one of city-grid, city-spider, a random planar network
  (``netgenerate --rand``) or highway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motionscale.errors import ConfigError

PRESETS: tuple[str, ...] = ("city", "highway", "mixed")

# SUMO's default geometry per vehicle class (length, width, height in metres), jittered per run.
_VCLASS_GEOMETRY = {
    "passenger": (4.6, 1.8, 1.5),
    "truck": (8.5, 2.4, 3.2),
    "bus": (12.0, 2.5, 3.4),
    "motorcycle": (2.2, 0.9, 1.5),
    "bicycle": (1.6, 0.65, 1.7),
}

# Departures per hour per km of road. With trips of a minute or two this keeps city streets
# busy but flowing (queues form at red lights, and clear).
_DENSITY = {"city": (150.0, 400.0), "corridor": (100.0, 300.0), "pedestrian": (40.0, 150.0)}


@dataclass(frozen=True)
class VehicleType:
    """One SUMO ``vType`` of a run's type distribution, with its driver (Krauss / LC2013) parameters."""

    type_id: str
    vclass: str
    probability: float
    length: float
    width: float
    height: float
    sigma: float  # car-following imperfection (Krauss dawdling)
    tau: float  # desired time headway (reaction), s
    speed_factor: float  # mean multiplier of the speed limit
    speed_dev: float  # per-vehicle spread of that multiplier
    lc_assertive: float  # accepted gap scaling when changing lanes
    lc_speed_gain: float  # eagerness to change lanes for speed


@dataclass(frozen=True)
class RunParams:
    """Everything one simulation run needs; drawn by :func:`sample_run_params`."""

    seed: int
    network: str  # "grid" | "spider" | "rand" | "corridor"
    netgenerate_args: tuple[str, ...]
    vehicle_types: tuple[VehicleType, ...]
    vehicle_density: float  # vehicle departures per hour per km of road (randomTrips --insertion-density)
    pedestrian_density: float  # pedestrian departures per hour per km of road; 0 = no pedestrians
    warmup_seconds: float
    lanechange_duration: float  # s; SUMO's continuous lane-change so positions never jump sideways


def _uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(rng.uniform(low, high))


def _city_network(rng: np.random.Generator, kind: str) -> tuple[str, ...]:
    if kind == "grid":
        block_x, block_y = _uniform(rng, 100, 250), _uniform(rng, 100, 250)
        shape = ("--grid", "--grid.x-number", str(int(rng.integers(3, 6))), "--grid.y-number",
                 str(int(rng.integers(3, 6))), "--grid.x-length", f"{block_x:.1f}",
                 "--grid.y-length", f"{block_y:.1f}", "--grid.attach-length", f"{_uniform(rng, 0, 150):.1f}")
    elif kind == "spider":
        shape = ("--spider", "--spider.arm-number", str(int(rng.integers(4, 8))), "--spider.circle-number",
                 str(int(rng.integers(2, 4))), "--spider.space-radius", f"{_uniform(rng, 70, 160):.1f}",
                 "--spider.omit-center")
    else:
        low = _uniform(rng, 70, 120)
        shape = ("--rand", "--rand.iterations", str(int(rng.integers(25, 60))), "--rand.min-distance",
                 f"{low:.1f}", "--rand.max-distance", f"{low + _uniform(rng, 60, 150):.1f}",
                 "--rand.connectivity", f"{_uniform(rng, 0.8, 0.95):.2f}")
    junction = str(rng.choice(["traffic_light", "priority", "allway_stop", "priority_stop"], p=[0.6, 0.15, 0.15, 0.1]))
    return shape + (
        "--default.lanenumber", str(int(rng.integers(1, 4))), "--random-lanenumber",
        "--default.speed", f"{_uniform(rng, 8.33, 16.67):.2f}",
        "--default.junctions.type", junction,
        "--tls.cycle.time", str(int(rng.integers(50, 90))),
        "--sidewalks.guess", "--sidewalks.guess.max-speed", "40", "--crossings.guess",
    )


def _corridor_network(rng: np.random.Generator) -> tuple[str, ...]:
    """A long straight multi-lane road with signalised side-road junctions every 400-800 m."""
    return (
        "--grid", "--grid.x-number", str(int(rng.integers(3, 6))), "--grid.y-number", "1",
        "--grid.x-length", f"{_uniform(rng, 400, 800):.1f}", "--grid.attach-length", f"{_uniform(rng, 150, 300):.1f}",
        "--default.lanenumber", str(int(rng.integers(2, 4))),
        "--default.speed", f"{_uniform(rng, 22.2, 33.3):.2f}",
        "--default.junctions.type", "traffic_light", "--tls.cycle.time", str(int(rng.integers(60, 120))),
    )


def _vehicle_types(rng: np.random.Generator, vclasses: dict[str, float]) -> tuple[VehicleType, ...]:
    """Jittered types for the given class mix; cars come in two sizes / temperaments."""
    classes = [("passenger", w / 2) if c == "passenger" else (c, w) for c, w in vclasses.items()]
    if "passenger" in vclasses:
        classes.append(("passenger", vclasses["passenger"] / 2))
    weights = np.array([w for _, w in classes]) * rng.uniform(0.6, 1.4, len(classes))
    weights /= weights.sum()
    types = []
    for i, ((vclass, _), weight) in enumerate(zip(classes, weights)):
        length, width, height = _VCLASS_GEOMETRY[vclass]
        scale = rng.uniform(0.9, 1.1)
        types.append(VehicleType(
            type_id=f"{vclass}{i}", vclass=vclass, probability=float(weight),
            length=round(length * scale, 2), width=round(width * rng.uniform(0.95, 1.05), 2),
            height=round(height * rng.uniform(0.95, 1.05), 2),
            sigma=_uniform(rng, 0.1, 0.9), tau=_uniform(rng, 0.7, 1.6),
            speed_factor=_uniform(rng, 0.85, 1.15), speed_dev=_uniform(rng, 0.05, 0.2),
            lc_assertive=_uniform(rng, 0.8, 2.5), lc_speed_gain=_uniform(rng, 0.5, 3.0),
        ))
    return tuple(types)


def sample_run_params(preset: str, seed: int) -> RunParams:
    """Draw one run's parameters from ``preset`` (see the module docstring) with ``seed``."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    rng = np.random.default_rng(seed)
    if preset == "city":
        network = str(rng.choice(["grid", "spider"], p=[0.65, 0.35]))
    elif preset == "highway":
        network = "corridor"
    else:
        network = str(rng.choice(["grid", "spider", "rand", "corridor"], p=[0.35, 0.2, 0.25, 0.2]))
    if network == "corridor":
        args = _corridor_network(rng)
        mix = {"passenger": 0.8, "truck": 0.15, "bus": 0.05}
        pedestrian_density = 0.0
        vehicle_density = _uniform(rng, *_DENSITY["corridor"])
    else:
        args = _city_network(rng, network)
        mix = {"passenger": 0.75, "truck": 0.05, "bus": 0.03, "motorcycle": 0.04, "bicycle": 0.13}
        vehicle_density = _uniform(rng, *_DENSITY["city"])
        pedestrian_density = _uniform(rng, *_DENSITY["pedestrian"])
    return RunParams(
        seed=int(seed), network=network, netgenerate_args=args,
        vehicle_types=_vehicle_types(rng, mix), vehicle_density=vehicle_density,
        pedestrian_density=pedestrian_density, warmup_seconds=_uniform(rng, 60.0, 120.0),
        lanechange_duration=_uniform(rng, 2.0, 4.0),
    )
