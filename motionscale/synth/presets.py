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
- ``urban`` (the default): streets shaped like real driving logs (WOMD): irregular grids, random
  and spider networks with curved streets, roundabouts, fast arterials and a freeway with ramps;
  cars parked along kerbs and in perpendicular bays (some pull out or in while recorded),
  signal queues, routes with more turns and U-turns, few cyclists and pedestrians. Every knob
  is a field of :class:`UrbanLevers` (``motionscale data synth --set NAME=VALUE``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from motionscale.errors import ConfigError
from motionscale.synth.network import NetworkPlan

PRESETS: tuple[str, ...] = ("urban", "city", "highway", "mixed")
DEFAULT_PRESET = "urban"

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
    # SUMO's per-class defaults where None (only an AV fleet's driver sets them, :func:`with_av_fleet`)
    accel: float | None = None  # m/s^2
    decel: float | None = None  # m/s^2, comfortable braking
    lc_cooperative: float | None = None  # willingness to make room for others' lane changes, 0-1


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
    urban: UrbanRun | None = None  # the urban preset's network plan, parking and routing draws


@dataclass(frozen=True)
class UrbanLevers:
    """The knobs of the ``urban`` preset; each one's measured effect is in docs/synth.md.

    Ranges are ``(low, high)`` drawn uniformly per run; shares are probabilities.
    """

    # Network shape
    corridor_share: float = 0.0  # runs on a fast multi-lane road with side-road junctions (as ``highway``)
    grid_share: float = 0.6  # of the other runs on an irregular grid (else random planar 70%, spider 30%)
    block_length: tuple[float, float] = (80.0, 180.0)  # m between grid junctions
    node_jitter: float = 2.0  # m, standard deviation of the junction offsets
    curvature: float = 0.025  # largest sideways sag of a street as a share of its length
    roundabout_share: float = 0.5  # chance of each of up to two roundabouts per grid run
    street_speed: tuple[float, float] = (11.1, 15.6)  # m/s (40-56 km/h, 25-35 mph)
    arterial_speed: tuple[float, float] = (19.4, 25.0)  # m/s (70-90 km/h), one row and column of a grid
    freeway_share: float = 0.6  # runs (not corridor) with a freeway and ramps along one side
    freeway_speed: tuple[float, float] = (25.0, 30.6)  # m/s (90-110 km/h)
    freeway_flow: tuple[float, float] = (600.0, 1500.0)  # through vehicles per hour on each freeway carriageway
    # Junction control and signal phasing
    signal_share: float = 0.55  # of junctions with 3+ arms; the rest: priority / stop / all-way stop
    actuated_share: float = 0.5  # signalised runs with vehicle-actuated (gap-out) programs
    cycle_seconds: tuple[float, float] = (60.0, 110.0)
    left_green_seconds: tuple[float, float] = (0.0, 8.0)  # protected left-turn phase (0 = none)
    # Parking
    kerb_parking_share: float = 0.5  # of the slow streets (<= 16 m/s) with a parking lane instead of a sidewalk
    bay_share: float = 0.25  # of those parking areas laid out as perpendicular bays (a lot)
    parking_occupancy: tuple[float, float] = (0.4, 0.8)
    parking_turnover: float = 0.06  # of parked cars that pull out during the recording
    parking_arrivals: float = 0.04  # of moving cars whose trip ends in a free parking space
    # Demand and route choice
    vehicle_density: tuple[float, float] = (180.0, 420.0)  # departures per hour per km of road
    via_edges: int = 1  # random intermediate edges per trip: routes with more turns
    uturns: bool = True  # turnarounds allowed at junctions (route choice uses them)
    route_random_factor: float = 2.0  # SUMO --weights.random-factor: less shortest-path routing
    # Drivers and agent mix
    lc_speed_gain: tuple[float, float] = (1.0, 5.0)  # LC2013 eagerness to change lanes for speed
    passenger_share: float = 0.88
    truck_share: float = 0.05
    bus_share: float = 0.02
    motorcycle_share: float = 0.02
    bicycle_share: float = 0.03
    pedestrian_density: tuple[float, float] = (75.0, 190.0)  # departures per hour per km of road
    warmup_seconds: tuple[float, float] = (45.0, 90.0)  # before recording: parked cars are in place by then
    # Scene cutting
    predict_parked_max: int = 3  # parked cars among the tracks_to_predict (WOMD picks mostly moving ones)


@dataclass(frozen=True)
class UrbanRun:
    """One urban run's draws beyond :class:`RunParams`: its levers, network plan, parking occupancy
    and the through traffic of its freeway (vehicles per hour on each carriageway; 0 = none)."""

    levers: UrbanLevers
    plan: NetworkPlan
    parking_occupancy: float
    freeway_flow: float


def lever_names() -> tuple[str, ...]:
    """Names of the :class:`UrbanLevers` fields."""
    return tuple(f.name for f in fields(UrbanLevers))


def parse_lever(text: str) -> tuple[str, object]:
    """``"NAME=VALUE"`` (``VALUE`` a number, ``true``/``false`` or ``LOW,HIGH``) -> ``(name, value)``.

    Raises :class:`ConfigError` naming the lever for an unknown name or a value of the wrong kind.
    """
    name, sep, raw = text.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or name not in lever_names():
        raise ConfigError(f"--set {text!r}: expected NAME=VALUE with NAME one of {', '.join(lever_names())}")
    default = getattr(UrbanLevers(), name)
    try:
        if isinstance(default, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError(raw)
            value: object = raw.lower() in ("true", "1")
        elif isinstance(default, tuple):
            low, high = (float(v) for v in raw.split(","))
            value = (low, high)
        elif isinstance(default, int):
            value = int(raw)
        else:
            value = float(raw)
    except ValueError:
        kind = "LOW,HIGH" if isinstance(default, tuple) else type(default).__name__
        raise ConfigError(f"--set {name}: {raw!r} is not a {kind} value") from None
    _check_lever(name, value)
    return name, value


def _check_lever(name: str, value: object) -> None:
    """Check of one lever value: of the lever's kind (a bool, an int, a number, a ``(low, high)``
    range with ``low <= high``), finite and not negative; shares and occupancies at most 1."""
    default = getattr(UrbanLevers(), name)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"lever {name}: {value!r} is not a bool value")
        return
    ranged = isinstance(default, tuple)
    values = value if ranged and isinstance(value, tuple) else (value,)
    if (ranged and len(values) != 2) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values) \
            or (isinstance(default, int) and not isinstance(value, int)):
        kind = "LOW,HIGH" if ranged else type(default).__name__
        raise ConfigError(f"lever {name}: {value!r} is not a {kind} value")
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(f"lever {name}: {value!r} must be finite")
    if any(v < 0 for v in values):
        raise ConfigError(f"lever {name}: {value!r} must not be negative")
    if ranged and values[0] > values[1]:
        raise ConfigError(f"lever {name}: {value!r} is not a LOW,HIGH range (LOW is above HIGH)")
    if (name.endswith("_share") or name == "parking_occupancy") and any(v > 1 for v in values):
        raise ConfigError(f"lever {name}: {value!r} is a share, at most 1")


def urban_levers(overrides: tuple[tuple[str, object], ...] = ()) -> UrbanLevers:
    """The urban preset's levers with ``overrides`` (``(name, value)`` pairs) applied."""
    values = {}
    for name, value in overrides:
        if name not in lever_names():
            raise ConfigError(f"unknown lever {name!r}; choose one of {', '.join(lever_names())}")
        default = getattr(UrbanLevers(), name)
        values[name] = tuple(value) if isinstance(default, tuple) else value
        _check_lever(name, values[name])
    return replace(UrbanLevers(), **values)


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


def _vehicle_types_with(rng: np.random.Generator, vclasses: dict[str, float],
                        lc_speed_gain: tuple[float, float]) -> tuple[VehicleType, ...]:
    """:func:`_vehicle_types` with lane-change eagerness from ``lc_speed_gain``; zero-weight classes dropped."""
    types = _vehicle_types(rng, {c: w for c, w in vclasses.items() if w > 0})
    return tuple(replace(t, lc_speed_gain=_uniform(rng, *lc_speed_gain)) for t in types)


AV_TYPE_ID = "av"
"""The ``vType`` id of the AV fleet's cars (:func:`with_av_fleet`); scenes pick their AV among them."""

AV_DRIVER_LIMITS: dict[str, tuple[float, float]] = {
    "speed_factor": (0.3, 2.0), "speed_dev": (0.0, 1.0), "sigma": (0.0, 1.0), "tau": (0.05, 10.0),
    "accel": (0.1, 10.0), "decel": (0.1, 10.0), "lc_speed_gain": (0.0, 100.0), "lc_assertive": (0.1, 10.0),
    "lc_cooperative": (0.0, 1.0),
}
"""The AV fleet's driver settings (``data synth --av-driver NAME=VALUE``) and the range each must be in:
Krauss car following (speed factor of the limit and its spread, dawdling ``sigma``, headway
``tau``, acceleration, comfortable deceleration) and LC2013 lane changing (speed gain,
assertiveness, cooperation)."""


def parse_av_driver(text: str) -> tuple[str, float]:
    """``"NAME=VALUE"`` -> ``(name, value)`` of one AV fleet driver setting (:data:`AV_DRIVER_LIMITS`);
    :class:`ConfigError` naming the setting for an unknown name or a value out of its range."""
    name, sep, raw = text.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or name not in AV_DRIVER_LIMITS:
        raise ConfigError(f"--av-driver {text!r}: expected NAME=VALUE with NAME one of {', '.join(AV_DRIVER_LIMITS)}")
    try:
        value = float(raw)
    except ValueError:
        raise ConfigError(f"--av-driver {name}: {raw!r} is not a number") from None
    check_av_driver(((name, value),))
    return name, value


def parse_av_drivers(texts) -> tuple[tuple[str, float], ...]:
    """``NAME=VALUE`` texts -> the sorted ``(name, value)`` pairs :class:`SynthConfig`'s ``av_driver`` holds."""
    return tuple(sorted(parse_av_driver(text) for text in texts))


def check_av_driver(driver: tuple[tuple[str, float], ...]) -> None:
    """Refuse unknown AV driver settings, repeated ones and values outside :data:`AV_DRIVER_LIMITS`."""
    names = [name for name, _ in driver]
    for name, value in driver:
        if name not in AV_DRIVER_LIMITS:
            raise ConfigError(f"av_driver {name!r}: unknown; choose among {', '.join(AV_DRIVER_LIMITS)}")
        low, high = AV_DRIVER_LIMITS[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high:
            raise ConfigError(f"av_driver {name}: {value!r} is not a number in [{low:g}, {high:g}]")
        if names.count(name) > 1:
            raise ConfigError(f"av_driver {name}: given more than once")


def with_av_fleet(params: RunParams, share: float, driver: tuple[tuple[str, float], ...] = ()) -> RunParams:
    """``params`` with an AV fleet: the type :data:`AV_TYPE_ID`, a passenger car whose geometry and
    driver are drawn like the run's other cars (from a generator of its own, so every other draw
    of the run stays as it is), then ``driver``'s settings applied; it takes ``share`` of the
    passenger cars' probability, the other passenger types keep the rest.

    Without ``driver`` the fleet drives like everyone else (no driver gap); with it, the AV and
    the agents it observes come from different driver models, as two fleets' would.
    """
    check_av_driver(driver)
    if not 0.0 < share < 1.0:
        raise ConfigError(f"av_fleet_share must be in (0, 1), got {share!r}")
    cars = [t for t in params.vehicle_types if t.vclass == "passenger"]
    if not cars:
        raise ConfigError(f"run {params.seed}: the type mix has no passenger cars to make an AV fleet of")
    base = _vehicle_types(np.random.default_rng([params.seed, 0xA5]), {"passenger": 1.0})[0]
    fleet = replace(base, type_id=AV_TYPE_ID, probability=share * sum(t.probability for t in cars), **dict(driver))
    others = tuple(replace(t, probability=t.probability * (1.0 - share)) if t.vclass == "passenger" else t
                   for t in params.vehicle_types)
    return replace(params, vehicle_types=(*others, fleet))


def _urban_params(seed: int, levers: UrbanLevers, rng: np.random.Generator) -> RunParams:
    if rng.uniform() < levers.corridor_share:
        kind = "corridor"
    elif rng.uniform() < levers.grid_share:
        kind = "grid"
    else:
        kind = "rand" if rng.uniform() < 0.7 else "spider"
    if kind == "corridor":
        shape = _corridor_network(rng)
    elif kind == "grid":
        shape = ("--grid", "--grid.x-number", str(int(rng.integers(3, 6))), "--grid.y-number",
                 str(int(rng.integers(3, 6))), "--grid.x-length", f"{_uniform(rng, *levers.block_length):.1f}",
                 "--grid.y-length", f"{_uniform(rng, *levers.block_length):.1f}",
                 "--grid.attach-length", f"{_uniform(rng, 0, 120):.1f}")
    elif kind == "spider":
        shape = ("--spider", "--spider.arm-number", str(int(rng.integers(4, 7))), "--spider.circle-number",
                 str(int(rng.integers(2, 4))), "--spider.space-radius", f"{_uniform(rng, *levers.block_length):.1f}",
                 "--spider.omit-center")
    else:
        low = _uniform(rng, *levers.block_length)
        shape = ("--rand", "--rand.iterations", str(int(rng.integers(15, 35))), "--rand.min-distance",
                 f"{low:.1f}", "--rand.max-distance", f"{low + _uniform(rng, 50, 120):.1f}",
                 "--rand.connectivity", f"{_uniform(rng, 0.8, 0.95):.2f}")
    signal = levers.signal_share
    rest = 1.0 - signal
    plan = NetworkPlan(
        kind=kind,
        netgenerate_args=shape if kind == "corridor" else shape + (
            "--default.lanenumber", str(int(rng.integers(1, 3))), "--random-lanenumber",
            "--default.speed", f"{_uniform(rng, *levers.street_speed):.2f}"),
        node_jitter=levers.node_jitter,
        curvature=levers.curvature,
        junction_types=(("traffic_light", signal), ("priority", 0.45 * rest), ("priority_stop", 0.35 * rest),
                        ("allway_stop", 0.2 * rest)),
        roundabouts=int(rng.binomial(2, min(1.0, levers.roundabout_share))) if levers.roundabout_share > 0 else 0,
        roundabout_radius=_uniform(rng, 12.0, 20.0),
        arterial_speed=_uniform(rng, *levers.arterial_speed) if levers.arterial_speed[1] > 0 else 0.0,
        arterial_lanes=int(rng.integers(2, 4)),
        freeway_speed=_uniform(rng, *levers.freeway_speed)
        if rng.uniform() < levers.freeway_share and kind != "corridor" else 0.0,
        kerb_parking_share=levers.kerb_parking_share,
        netconvert_args=(
            "--tls.default-type", "actuated" if rng.uniform() < levers.actuated_share else "static",
            "--tls.cycle.time", str(int(_uniform(rng, *levers.cycle_seconds))),
            "--tls.left-green.time", str(int(_uniform(rng, *levers.left_green_seconds))),
        ),
    )
    mix = {"passenger": levers.passenger_share, "truck": levers.truck_share, "bus": levers.bus_share,
           "motorcycle": levers.motorcycle_share, "bicycle": levers.bicycle_share}
    if not any(w > 0 for w in mix.values()):
        raise ConfigError("urban levers: every vehicle class share is 0")
    vehicle_types = _vehicle_types_with(rng, mix, levers.lc_speed_gain)
    parking_occupancy = _uniform(rng, *levers.parking_occupancy)
    vehicle_density = _uniform(rng, *levers.vehicle_density)
    pedestrian_density = _uniform(rng, *levers.pedestrian_density)
    warmup_seconds, lanechange_duration = _uniform(rng, *levers.warmup_seconds), _uniform(rng, 2.0, 4.0)
    freeway_flow = _uniform(rng, *levers.freeway_flow) if plan.freeway_speed > 0 else 0.0
    return RunParams(
        seed=int(seed), network=kind, netgenerate_args=plan.netgenerate_args, vehicle_types=vehicle_types,
        vehicle_density=vehicle_density, pedestrian_density=pedestrian_density, warmup_seconds=warmup_seconds,
        lanechange_duration=lanechange_duration,
        urban=UrbanRun(levers=levers, plan=plan, parking_occupancy=parking_occupancy, freeway_flow=freeway_flow),
    )


def sample_run_params(preset: str, seed: int, levers: UrbanLevers | None = None) -> RunParams:
    """Draw one run's parameters from ``preset`` (see the module docstring) with ``seed``.

    ``levers`` replaces the urban preset's defaults (other presets have none).
    """
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    rng = np.random.default_rng(seed)
    if preset == "urban":
        return _urban_params(seed, levers or UrbanLevers(), rng)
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
