"""The ego's route (the path it is expected to follow) and progress along it.

The route is the scene's :class:`~motionscale.data.scene.Route` (:func:`motionscale.data.route.route_of`:
the map lanes the AV's logged track follows, or its logged path), the same polyline the planner's
``route`` input modality reads. For measuring progress it is extended straight ahead along its
last direction by :data:`EXTENSION` metres, so a policy that drives farther than the route reaches
still has a route to progress along.

Progress along a route is the arc length of the route point nearest to a position
(:func:`motionscale.data.route.arc_length`); the progress of a trajectory is the arc length of its last point minus
that of its start.
"""

from __future__ import annotations

import numpy as np

from motionscale.data.route import polyline_length, route_of
from motionscale.data.scene import Scene

EXTENSION = 300.0
"""Metres the route is extended beyond its end for measuring progress."""


def scene_route(scene: Scene) -> np.ndarray:
    """The progress route ``[P, 2]`` (world frame, P >= 2) of the scene's AV; see the module doc."""
    return extend_route(route_of(scene).points[:, :2])


def extend_route(points: np.ndarray, extension: float = EXTENSION) -> np.ndarray:
    """Polyline ``points [P >= 2, 2]`` extended by ``extension`` metres along its last non-zero
    segment."""
    points = np.asarray(points, np.float64)
    steps = np.diff(points, axis=0)
    moving = np.flatnonzero(np.hypot(steps[:, 0], steps[:, 1]) > 1e-9)
    direction = steps[moving[-1]] if moving.size else np.array([1.0, 0.0])
    direction = direction / np.hypot(*direction)
    return np.concatenate([points, points[-1:] + extension * direction[None]])


def point_at(route: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position ``[..., 2]`` and tangent heading ``[...]`` at arc length ``s`` along ``route``
    (clipped to the route's length)."""
    route = np.asarray(route, np.float64)
    seg = np.diff(route, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    cumulative = polyline_length(route)
    s = np.clip(np.asarray(s, np.float64), 0.0, cumulative[-1])
    index = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(length) - 1)
    u = (s - cumulative[index]) / np.maximum(length[index], 1e-12)
    xy = route[index] + u[..., None] * seg[index]
    return xy, np.arctan2(seg[index, 1], seg[index, 0])
