"""The ego's route (the path it is expected to follow) and progress along it.

Until the ``route`` modality lands (its public function gives a scene's route from SUMO's lane
sequence or the logged lanes), the route of a scene is the **logged AV path**: the AV's valid
logged positions from its first valid step on, thinned to points at least
:data:`POINT_SPACING` apart, and extended straight ahead along the last logged direction by
:data:`EXTENSION` metres, so a policy that drives farther than the logged driver still has a
route to progress along. :func:`scene_route` is the one place to switch to the other source.

Progress along a route is the arc length of the route point nearest to a position
(:func:`arc_length`); the progress of a trajectory is the arc length of its last point minus
that of its start.
"""

from __future__ import annotations

import numpy as np

from motionscale.data.scene import Scene, State
from motionscale.errors import DataError

POINT_SPACING = 0.5
"""Metres: logged positions closer than this to the previous kept point are dropped (a standing
AV would otherwise give a route of zero-length segments)."""
EXTENSION = 300.0
"""Metres the route is extended beyond the last logged position."""


def scene_route(scene: Scene) -> np.ndarray:
    """The route ``[P, 2]`` (world frame, P >= 2) of the scene's AV; see the module doc."""
    av = scene.sdc_index
    if av < 0 or not scene.tracks.valid[av].any():
        raise DataError("the scene has no valid AV track to take a route from", path=scene.scenario_id,
                        field="scene.sdc_index")
    valid = scene.tracks.valid[av]
    xy = scene.tracks.xy[av][valid]
    heading = float(scene.tracks.state[av, np.flatnonzero(valid)[-1], State.HEADING])
    return polyline_route(xy, heading)


def polyline_route(xy: np.ndarray, heading: float, extension: float = EXTENSION) -> np.ndarray:
    """Positions ``[N, 2]`` thinned to :data:`POINT_SPACING` and extended by ``extension`` metres
    along the last segment's direction (``heading`` when the positions never move)."""
    xy = np.asarray(xy, np.float64)
    kept = [xy[0]]
    for point in xy[1:]:
        if np.hypot(*(point - kept[-1])) >= POINT_SPACING:
            kept.append(point)
    kept = np.asarray(kept)
    if len(kept) >= 2:
        direction = kept[-1] - kept[-2]
        direction = direction / np.hypot(*direction)
    else:
        direction = np.array([np.cos(heading), np.sin(heading)])
    return np.concatenate([kept, kept[-1:] + extension * direction[None]])


def arc_length(route: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Arc length along ``route [P, 2]`` of the route point nearest to each of ``points [..., 2]``
    (projection onto the nearest segment), ``[...]``."""
    route = np.asarray(route, np.float64)
    points = np.asarray(points, np.float64)
    start, seg = route[:-1], np.diff(route, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    cumulative = np.concatenate([[0.0], np.cumsum(length)])[:-1]
    flat = points.reshape(-1, 2)
    rel = flat[:, None, :] - start[None]
    u = np.clip((rel * seg[None]).sum(-1) / np.maximum(length, 1e-12) ** 2, 0.0, 1.0)
    gap = rel - u[..., None] * seg[None]
    nearest = np.argmin((gap ** 2).sum(-1), axis=1)
    s = cumulative[nearest] + u[np.arange(flat.shape[0]), nearest] * length[nearest]
    return s.reshape(points.shape[:-1])


def point_at(route: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position ``[..., 2]`` and tangent heading ``[...]`` at arc length ``s`` along ``route``
    (clipped to the route's length)."""
    route = np.asarray(route, np.float64)
    seg = np.diff(route, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    cumulative = np.concatenate([[0.0], np.cumsum(length)])
    s = np.clip(np.asarray(s, np.float64), 0.0, cumulative[-1])
    index = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(length) - 1)
    u = (s - cumulative[index]) / np.maximum(length[index], 1e-12)
    xy = route[index] + u[..., None] * seg[index]
    return xy, np.arctan2(seg[index, 1], seg[index, 0])
