"""Irregular road networks for the ``urban`` preset: netgenerate's topology, reshaped, rebuilt by netconvert.

``netgenerate`` only makes straight edges between nodes on a grid, a spider web or random points.
Real streets bend, meet at odd angles, have roundabouts, fast arterials and freeway ramps. So the
topology is written as plain XML (``--plain-output-prefix``), reshaped here and turned into a
network by ``netconvert``:

- **node jitter**: every node moves by a normal offset (junctions meet at uneven angles);
- **curved roads**: each street (both directions share one centre line) bends sideways by a
  sine-shaped sag of up to ``curvature`` x its length;
- **roundabouts**: an interior 4-arm junction becomes a one-way ring of 4 nodes (netconvert's
  roundabout detection gives the ring priority over the arms);
- **arterials**: one row and one column of a grid get more lanes and a higher speed limit;
- **ramps**: a freeway (two one-way carriageways) runs along the south side of the network with
  an off-ramp to and an on-ramp from one junction: a bottom-row one in a grid, else the
  southernmost (``--ramps.guess`` adds the acceleration / deceleration lanes).

Everything is a pure function of the :class:`NetworkPlan` drawn by
:func:`~motionscale.synth.presets.sample_run_params`.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

_GRID_NODE = re.compile(r"^([A-Z]+)(\d+)$")
PARKING_MAX_SPEED = 16.0  # m/s: faster streets (arterials, ramps, freeways) have no parking or sidewalk
FREEWAY_THROUGH = (("fwE0", "fwE2"), ("fwW0", "fwW2"))
"""First and last edge of each freeway carriageway (:func:`_freeway`): through traffic drives from one to the other."""
SIDEWALK_WIDTH = 2.0  # m


@dataclass(frozen=True)
class NetworkPlan:
    """The drawn shape of one run's network (all lengths in metres, speeds in m/s)."""

    kind: str  # "grid" | "rand" | "spider" | "corridor"
    netgenerate_args: tuple[str, ...]
    node_jitter: float  # standard deviation of the node offsets
    curvature: float  # largest sideways sag as a share of the street length
    junction_types: tuple[tuple[str, float], ...]  # netconvert node types of junctions with 3+ arms, and weights
    roundabouts: int  # interior junctions turned into roundabouts (grid only)
    roundabout_radius: float
    arterial_speed: float  # speed limit of the arterial row / column (grid only; 0 = none)
    arterial_lanes: int
    freeway_speed: float  # speed limit of the freeway with ramps (0 = none)
    kerb_parking_share: float  # of the slow streets that get a parking lane instead of a sidewalk
    netconvert_args: tuple[str, ...]


@dataclass
class _Edge:
    id: str
    src: str
    dst: str
    lanes: int
    speed: float
    shape: list[tuple[float, float]] | None = None
    priority: int = -1
    sidewalk: bool = False


def _parse_plain(prefix: Path) -> tuple[dict[str, list], list[_Edge]]:
    nodes = {}
    for node in ET.parse(f"{prefix}.nod.xml").getroot().iter("node"):
        nodes[node.get("id")] = [float(node.get("x")), float(node.get("y")), node.get("type", "priority")]
    edges = [_Edge(e.get("id"), e.get("from"), e.get("to"), int(e.get("numLanes", "1")), float(e.get("speed", "13.89")))
             for e in ET.parse(f"{prefix}.edg.xml").getroot().iter("edge")]
    return nodes, edges


def _jitter(nodes: dict[str, list], sigma: float, rng: np.random.Generator) -> None:
    for name in sorted(nodes):
        nodes[name][0] += float(rng.normal(0.0, sigma))
        nodes[name][1] += float(rng.normal(0.0, sigma))


def _grid_index(name: str) -> tuple[int, int] | None:
    """(column, row) of a netgenerate grid node id such as ``"B3"``."""
    match = _GRID_NODE.match(name)
    if not match:
        return None
    column = 0
    for char in match.group(1):
        column = column * 26 + ord(char) - ord("A")
    return column, int(match.group(2))


def _arterial(edges: list[_Edge], speed: float, lanes: int, rng: np.random.Generator) -> None:
    """Raise the speed limit and lane count of one interior grid row and column."""
    cells = [(_grid_index(e.src), _grid_index(e.dst)) for e in edges]
    columns = sorted({c[0][0] for c in cells if c[0]})
    rows = sorted({c[0][1] for c in cells if c[0]})
    if len(columns) < 3 or len(rows) < 3:
        return
    column = int(rng.integers(1, len(columns) - 1))
    row = int(rng.integers(1, len(rows) - 1))
    for edge, (a, b) in zip(edges, cells):
        if a and b and ((a[0] == b[0] == columns[column]) or (a[1] == b[1] == rows[row])):
            edge.speed, edge.lanes, edge.priority = speed, max(edge.lanes, lanes), 10


def _bottom_row(nodes: dict[str, list]) -> list[str]:
    """The grid's bottom-row junctions, west to east (where :func:`_freeway` connects)."""
    return sorted((n for n in nodes if (_grid_index(n) or (0, 1))[1] == 0), key=lambda n: nodes[n][0])


def _roundabouts(nodes: dict[str, list], edges: list[_Edge], count: int, radius: float, spare: set[str],
                 rng: np.random.Generator) -> list[_Edge]:
    """Turn ``count`` interior 4-arm priority junctions, none of ``spare``, into one-way rings of ``radius``."""
    neighbours: dict[str, set[str]] = {}
    for e in edges:
        neighbours.setdefault(e.src, set()).add(e.dst)
        neighbours.setdefault(e.dst, set()).add(e.src)
    eligible = sorted(n for n, near in neighbours.items() if len(near) == 4 and n not in spare)
    chosen: list[str] = []
    for name in rng.permutation(eligible).tolist():
        if len(chosen) == count:
            break
        if all(name not in neighbours[c] for c in chosen):  # no two rings share a street
            chosen.append(name)
    ring_edges = []
    for centre in chosen:
        cx, cy, _ = nodes.pop(centre)
        arms = sorted(neighbours[centre], key=lambda n: math.atan2(nodes[n][1] - cy, nodes[n][0] - cx))
        ring = []
        for arm in arms:
            angle = math.atan2(nodes[arm][1] - cy, nodes[arm][0] - cx)
            ring_node = f"{centre}_r{arm}"
            nodes[ring_node] = [cx + radius * math.cos(angle), cy + radius * math.sin(angle), "priority"]
            ring.append((ring_node, angle))
            for e in edges:
                if e.src == centre and e.dst == arm:
                    e.src = ring_node
                elif e.dst == centre and e.src == arm:
                    e.dst = ring_node
        for k, (node, angle) in enumerate(ring):  # counter-clockwise, as in right-hand traffic
            nxt, nxt_angle = ring[(k + 1) % len(ring)]
            sweep = (nxt_angle - angle) % (2 * math.pi)
            arc = [(cx + radius * math.cos(angle + sweep * t), cy + radius * math.sin(angle + sweep * t))
                   for t in np.linspace(0.0, 1.0, 7)]
            ring_edges.append(_Edge(f"{centre}_ring{k}", node, nxt, 1, 8.33, arc, priority=20))
    return edges + ring_edges


def _curve(nodes: dict[str, list], edges: list[_Edge], curvature: float, rng: np.random.Generator) -> None:
    """Bend every street without a shape; both directions of a street get the same centre line."""
    sags: dict[tuple[str, str], float] = {}
    for edge in edges:
        if edge.shape is not None:
            continue
        key = tuple(sorted((edge.src, edge.dst)))
        if key not in sags:
            sags[key] = float(rng.uniform(-curvature, curvature))
        a, b = np.array(nodes[key[0]][:2]), np.array(nodes[key[1]][:2])
        length = float(np.hypot(*(b - a)))
        if length < 1e-6 or abs(sags[key]) * length < 0.5:
            continue
        normal = np.array([-(b - a)[1], (b - a)[0]]) / length
        t = np.linspace(0.0, 1.0, max(5, int(length / 15.0) + 2))
        points = a + np.outer(t, b - a) + np.outer(sags[key] * length * np.sin(np.pi * t), normal)
        if edge.src != key[0]:
            points = points[::-1]
        edge.shape = [tuple(p) for p in points.tolist()]


def _freeway_link(nodes: dict[str, list], edges: list[_Edge], grid: bool,
                  rng: np.random.Generator) -> tuple[str, float, float]:
    """Where a freeway's ramps meet the streets, and the freeway's west and east ends' x.

    In a grid: an interior bottom-row junction, the freeway as long as the bottom row; elsewhere
    the southernmost junction of two or more streets, the freeway as wide as the network; both
    ends reach 200 m beyond.
    """
    bottom = _bottom_row(nodes) if grid else []
    if len(bottom) >= 3:
        xs = [nodes[n][0] for n in bottom]
        return bottom[int(rng.integers(1, len(bottom) - 1))], xs[0] - 200.0, xs[-1] + 200.0
    arms: dict[str, set[str]] = {}
    for e in edges:
        arms.setdefault(e.src, set()).add(e.dst)
        arms.setdefault(e.dst, set()).add(e.src)
    junctions = [n for n in sorted(nodes) if len(arms.get(n, ())) >= 2] or sorted(nodes)
    xs = [v[0] for v in nodes.values()]
    return min(junctions, key=lambda n: nodes[n][1]), min(xs) - 200.0, max(xs) + 200.0


def _freeway(nodes: dict[str, list], edges: list[_Edge], speed: float, grid: bool,
             rng: np.random.Generator) -> list[_Edge]:
    """A freeway south of the network with an off-ramp to and an on-ramp from one junction (:func:`_freeway_link`)."""
    y0 = min(v[1] for v in nodes.values()) - float(rng.uniform(50.0, 80.0))
    link, west, east = _freeway_link(nodes, edges, grid, rng)
    lx = nodes[link][0]
    # Eastbound carriageway at y0, westbound 12 m further south; each has one off and one on point.
    for name, x, y in (("fwE0", west, y0), ("fwE1", lx - 180.0, y0), ("fwE2", lx + 180.0, y0), ("fwE3", east, y0),
                       ("fwW0", east, y0 - 12.0), ("fwW1", lx + 180.0, y0 - 12.0), ("fwW2", lx - 180.0, y0 - 12.0),
                       ("fwW3", west, y0 - 12.0)):
        nodes[name] = [x, y, "priority"]
    lanes = int(rng.integers(2, 4))
    for side in "EW":
        for k in range(3):
            edges.append(_Edge(f"fw{side}{k}", f"fw{side}{k}", f"fw{side}{k + 1}", lanes, speed, priority=30))

    def ramp(name: str, src: str, dst: str) -> _Edge:
        a, b = np.array(nodes[src][:2]), np.array(nodes[dst][:2])
        t = np.linspace(0.0, 1.0, 9)[:, None]
        # Leave / join the freeway tangentially: an S-curve whose ends run parallel to it.
        control = np.array([b[0], a[1]]) if abs(a[1] - y0) < 15 else np.array([a[0], b[1]])
        points = (1 - t) ** 2 * a + 2 * t * (1 - t) * control + t ** 2 * b
        return _Edge(name, src, dst, 1, 16.67, [tuple(p) for p in points.tolist()], priority=5)

    edges += [ramp("rampEoff", "fwE1", link), ramp("rampEon", link, "fwE2"),
              ramp("rampWoff", "fwW1", link), ramp("rampWon", link, "fwW2")]
    return edges


def _junction_types(nodes: dict[str, list], edges: list[_Edge], weights: tuple[tuple[str, float], ...],
                    rng: np.random.Generator) -> None:
    """Draw each junction's control (signal, stop, priority, ...); ends and bends stay plain priority nodes."""
    arms: dict[str, set[str]] = {}
    for e in edges:
        arms.setdefault(e.src, set()).add(e.dst)
        arms.setdefault(e.dst, set()).add(e.src)
    names = [n for n, _ in weights]
    p = np.array([w for _, w in weights], np.float64)
    for node in sorted(nodes):
        nodes[node][2] = str(rng.choice(names, p=p / p.sum())) if len(arms.get(node, ())) >= 3 else "priority"


def _sidewalks(edges: list[_Edge], parking_share: float, rng: np.random.Generator) -> None:
    """Slow streets get a sidewalk, except those drawn for kerb parking (SUMO parks cars beside the
    rightmost lane, where a sidewalk would be: a street has one or the other)."""
    parking: dict[tuple[str, str], bool] = {}
    for edge in edges:
        if edge.speed > PARKING_MAX_SPEED or edge.priority >= 20:
            continue
        key = tuple(sorted((edge.src, edge.dst)))
        if key not in parking:
            parking[key] = bool(rng.uniform() < parking_share)
        edge.sidewalk = not parking[key]


def _write_plain(nodes: dict[str, list], edges: list[_Edge], prefix: Path) -> tuple[Path, Path]:
    node_lines = ["<nodes>"] + [
        f'    <node id={quoteattr(n)} x="{x:.2f}" y="{y:.2f}" type={quoteattr(t)}/>'
        for n, (x, y, t) in sorted(nodes.items())] + ["</nodes>", ""]
    edge_lines = ["<edges>"]
    for e in edges:
        shape = "" if not e.shape else ' shape="' + " ".join(f"{x:.2f},{y:.2f}" for x, y in e.shape) + '"'
        if e.sidewalk:
            shape += f' sidewalkWidth="{SIDEWALK_WIDTH}"'
        edge_lines.append(f'    <edge id={quoteattr(e.id)} from={quoteattr(e.src)} to={quoteattr(e.dst)} '
                          f'priority="{e.priority}" numLanes="{e.lanes}" speed="{e.speed:.2f}"{shape}/>')
    edge_lines += ["</edges>", ""]
    node_file, edge_file = Path(f"{prefix}.shaped.nod.xml"), Path(f"{prefix}.shaped.edg.xml")
    node_file.write_text("\n".join(node_lines))
    edge_file.write_text("\n".join(edge_lines))
    return node_file, edge_file


def reshape_plain_network(plan: NetworkPlan, prefix: Path, seed: int) -> tuple[Path, Path]:
    """Reshape netgenerate's plain files ``prefix.nod.xml`` / ``prefix.edg.xml``; returns the new pair."""
    rng = np.random.default_rng(seed)
    nodes, edges = _parse_plain(prefix)
    _jitter(nodes, plan.node_jitter, rng)
    _junction_types(nodes, edges, plan.junction_types, rng)
    if plan.kind == "grid":
        if plan.arterial_speed > 0:
            _arterial(edges, plan.arterial_speed, plan.arterial_lanes, rng)
        if plan.roundabouts > 0:
            # The freeway's ramps need the bottom row's junctions, so they stay junctions.
            spare = set(_bottom_row(nodes)) if plan.freeway_speed > 0 else set()
            edges = _roundabouts(nodes, edges, plan.roundabouts, plan.roundabout_radius, spare, rng)
    if plan.curvature > 0:
        _curve(nodes, edges, plan.curvature, rng)
    if plan.freeway_speed > 0:
        edges = _freeway(nodes, edges, plan.freeway_speed, plan.kind == "grid", rng)
    _sidewalks(edges, plan.kerb_parking_share, rng)
    return _write_plain(nodes, edges, prefix)
