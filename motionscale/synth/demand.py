"""Parking and route choice of the ``urban`` preset: parking areas, parked cars, and trips that turn.

Real driving logs are full of parked cars (WOMD's median vehicle speed is 0). Here every slow
street drawn without a sidewalk (see :mod:`~motionscale.synth.network`) gets a SUMO
``parkingArea`` beside its rightmost lane: parallel spaces along the kerb or, for a share of
them, perpendicular bays (a roadside lot). A share of its spaces is taken by cars that are
inserted during the warm-up and drive into their space (so they are parked when the recording
starts); some of them pull out during the recording, and some moving cars end their trip by
parking in a free space, so parking manoeuvres happen on camera.

Route choice: ``randomTrips --intermediate`` adds random via edges to every trip, so routes turn
more often than shortest paths between two fringe edges would; with turnarounds in the network
the router also uses U-turns to reach a via edge behind the vehicle.

Freeway through traffic: random trips start and end on every street, so nearly every car that
enters the freeway leaves it again at its one off-ramp and the freeway carries little traffic,
most of it queuing for the ramp. Real expressways carry long-distance traffic at 25-30 m/s, so
each carriageway also gets a Poisson stream of trips from its first edge to its last.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from motionscale.synth.network import FREEWAY_THROUGH, PARKING_MAX_SPEED
from motionscale.synth.presets import RunParams

KERB_SPACE = 6.5  # m of kerb per parallel space
BAY_SPACE = 2.7  # m of kerb per perpendicular bay
KERB_DEPTH = 2.2  # m a parallel space reaches beyond the lane
BAY_DEPTH = 5.2  # m a perpendicular bay reaches beyond the lane
MIN_PARKING_EDGE = 40.0  # m: shorter streets are all junction approach
JUNCTION_CLEARANCE = 10.0  # m kept free of parking at both ends of a street
UNTIL_NEVER = 1.0e6  # s: a stop that outlasts any run


@dataclass(frozen=True)
class ParkingArea:
    """One parking area: ``capacity`` spaces on ``lane`` between ``start`` and ``end``."""

    id: str
    edge: str
    lane: str
    start: float
    end: float
    capacity: int
    bays: bool


def _drivable_lanes(net: Path) -> dict[str, tuple[str, float, float, bool]]:
    """``edge -> (rightmost car lane, length, speed, has_sidewalk)`` for the network's normal edges."""
    out = {}
    for edge in ET.parse(net).getroot().iter("edge"):
        if edge.get("function"):
            continue
        lanes = edge.findall("lane")
        sidewalk = any(lane.get("allow") == "pedestrian" for lane in lanes)
        cars = [lane for lane in lanes if lane.get("allow") not in ("pedestrian", "bicycle")
                and "passenger" not in (lane.get("disallow") or "").split()]
        if cars:
            lane = cars[0]
            out[edge.get("id")] = (lane.get("id"), float(lane.get("length")), float(lane.get("speed")), sidewalk)
    return out


def parking_areas(net: Path, bay_share: float, rng: np.random.Generator) -> list[ParkingArea]:
    """A parking area on every slow street of ``net`` without a sidewalk that is long enough."""
    areas = []
    for edge, (lane, length, speed, sidewalk) in sorted(_drivable_lanes(net).items()):
        if sidewalk or speed > PARKING_MAX_SPEED or length < MIN_PARKING_EDGE:
            continue
        bays = bool(rng.uniform() < bay_share)
        start, end = JUNCTION_CLEARANCE, length - JUNCTION_CLEARANCE
        capacity = int((end - start) // (BAY_SPACE if bays else KERB_SPACE))
        if capacity >= 1:
            # The id tells the map reader how far the area reaches beyond the kerb (see parking_depth).
            areas.append(ParkingArea(f"pa{len(areas)}{'b' if bays else 'k'}", edge, lane, start, end, capacity, bays))
    return areas


def write_parking(areas: list[ParkingArea], path: Path) -> None:
    """Write the parking areas as a SUMO additional file."""
    lines = ["<additional>"]
    for a in areas:
        layout = f'angle="90" length="{BAY_SPACE}" width="{BAY_DEPTH}"' if a.bays else \
            f'length="{KERB_SPACE}" width="{KERB_DEPTH}"'
        lines.append(f'    <parkingArea id="{a.id}" lane={quoteattr(a.lane)} startPos="{a.start:.1f}" '
                     f'endPos="{a.end:.1f}" roadsideCapacity="{a.capacity}" {layout}/>')
    lines += ["</additional>", ""]
    path.write_text("\n".join(lines))


def _type_ids(params: RunParams, vclasses: tuple[str, ...]) -> tuple[list[str], np.ndarray]:
    """The run's vehicle types of ``vclasses`` (all types where it has none) and their probabilities."""
    chosen = [t for t in params.vehicle_types if t.vclass in vclasses] or list(params.vehicle_types)
    weights = np.array([t.probability for t in chosen])
    return [t.type_id for t in chosen], weights / weights.sum()


def write_parked_vehicles(params: RunParams, areas: list[ParkingArea], record_start: float, record_end: float,
                          path: Path, rng: np.random.Generator) -> dict[str, int]:
    """Cars that take ``occupancy`` of each area's spaces during the warm-up; returns free spaces per area.

    A share ``parking_turnover`` of them leaves during the recording (a trip to a random street).
    Departures are staggered over the first half of the warm-up: one area's cars enter the
    street at its start, one after the other.
    """
    urban = params.urban
    type_ids, weights = _type_ids(params, ("passenger",))
    edges = sorted({a.edge for a in areas})
    vehicles = []
    free = {}
    for a in areas:
        parked = int(round(a.capacity * urban.parking_occupancy))
        free[a.id] = a.capacity - parked
        for k in range(parked):
            depart = float(rng.uniform(0.0, 0.5 * params.warmup_seconds))
            leaves = rng.uniform() < urban.levers.parking_turnover
            until = float(rng.uniform(record_start, record_end)) if leaves else UNTIL_NEVER
            to = edges[int(rng.integers(len(edges)))] if leaves else a.edge
            vehicles.append((depart, f"park{a.id}_{k}", str(rng.choice(type_ids, p=weights)), a, to, until))
    vehicles.sort(key=lambda v: (v[0], v[1]))
    lines = ["<routes>"]
    for depart, vid, type_id, a, to, until in vehicles:
        lines.append(f'    <trip id="{vid}" type={quoteattr(type_id)} depart="{depart:.1f}" from={quoteattr(a.edge)} '
                     f'to={quoteattr(to)} departLane="{a.lane.rsplit("_", 1)[1]}" departPos="{a.start:.1f}" '
                     f'departSpeed="0">')
        lines.append(f'        <stop parkingArea="{a.id}" until="{until:.1f}"/>')
        lines.append("    </trip>")
    lines += ["</routes>", ""]
    path.write_text("\n".join(lines))
    return free


def write_freeway_trips(params: RunParams, duration: float, path: Path, rng: np.random.Generator) -> int:
    """Through trips along both freeway carriageways, ``params.urban.freeway_flow`` vehicles per
    hour each (Poisson departures over ``duration`` s; motor vehicles only); returns how many."""
    type_ids, weights = _type_ids(params, ("passenger", "truck", "bus", "motorcycle"))
    trips = []
    rate = params.urban.freeway_flow / 3600.0  # vehicles per second
    for side, (first, last) in enumerate(FREEWAY_THROUGH):
        # Twice the expected number of gaps: their sum passes ``duration`` but for a negligible chance.
        departs = np.cumsum(rng.exponential(1.0 / rate, int(2 * rate * duration) + 8))
        for k, depart in enumerate(departs[departs < duration].tolist()):
            trips.append((depart, f"fw{side}_{k}", str(rng.choice(type_ids, p=weights)), first, last))
    trips.sort()
    lines = ["<routes>"] + [
        f'    <trip id="{vid}" type={quoteattr(type_id)} depart="{depart:.1f}" from="{first}" to="{last}" '
        'departLane="best" departSpeed="max"/>' for depart, vid, type_id, first, last in trips] + ["</routes>", ""]
    path.write_text("\n".join(lines))
    return len(trips)


def add_parking_arrivals(trips: Path, areas: list[ParkingArea], free: dict[str, int], share: float,
                         record_start: float, rng: np.random.Generator) -> int:
    """Send ``share`` of the vehicle trips departing after ``record_start`` - 60 s to a free space.

    The trip's destination becomes the area's street and it gains a parking stop there (its via
    edges are kept). Returns how many trips were changed; an area takes no more cars than it has
    free spaces, so no car waits on the street for a space.
    """
    if share <= 0 or not areas:
        return 0
    tree = ET.parse(trips)
    spaces = [a for a in areas for _ in range(free[a.id])]
    order = rng.permutation(len(spaces)).tolist()
    changed = 0
    for trip in tree.getroot().iter("trip"):
        if not order:
            break
        if float(trip.get("depart", "0")) < record_start - 60.0 or rng.uniform() >= share:
            continue
        area = spaces[order.pop()]
        trip.set("to", area.edge)
        ET.SubElement(trip, "stop", parkingArea=area.id, until=f"{UNTIL_NEVER:.1f}")
        changed += 1
    tree.write(trips)
    return changed


def parking_depth(area_id: str) -> float:
    """How far the parking area ``area_id`` (as written by :func:`parking_areas`) reaches beyond its lane (m)."""
    return BAY_DEPTH if area_id.endswith("b") else KERB_DEPTH
