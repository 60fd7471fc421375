"""Oriented 2-D boxes: the intersection test the WOMD overlap rate uses, vectorised."""

from __future__ import annotations

import numpy as np


def boxes_overlap(
    center_a: np.ndarray,
    heading_a: np.ndarray,
    length_a: np.ndarray,
    width_a: np.ndarray,
    center_b: np.ndarray,
    heading_b: np.ndarray,
    length_b: np.ndarray,
    width_b: np.ndarray,
) -> np.ndarray:
    """Whether oriented boxes A and B intersect with a positive area, broadcast over ``[...]``.

    Centres are ``[..., 2]``; headings (rad) and full lengths/widths (m) are ``[...]``. This is
    the official op's test (``ComputeIntersectionArea(...) > 0`` of the two box polygons), done
    with separating axes: the boxes overlap when their projections overlap by a positive amount
    on all four axes, so boxes that only touch (along an edge or at a corner) do **not** overlap,
    and a box with a zero length or width (a segment or a point: no area) never does. A box whose
    length and width are both negative — what a state stored as -1 in every column becomes — is
    the box of their absolute values, as the op's corner construction makes it; one with exactly
    one of them negative gets its corners clockwise there, and the op finds no overlap for it (in
    the case pinned by tests/data/womd_metrics_rules), so such a box never overlaps here.
    Like the op, an intersection of at most 5e-11 m^2 counts as none: pairs that penetrate by
    less than 0.1 mm have their intersection area measured (:func:`intersection_area`).
    """
    offset = np.asarray(center_b, dtype=np.float64) - np.asarray(center_a, dtype=np.float64)
    ca, sa = np.cos(heading_a), np.sin(heading_a)
    cb, sb = np.cos(heading_b), np.sin(heading_b)
    length_a, width_a = np.asarray(length_a, np.float64), np.asarray(width_a, np.float64)
    length_b, width_b = np.asarray(length_b, np.float64), np.asarray(width_b, np.float64)
    hla, hwa = 0.5 * np.abs(length_a), 0.5 * np.abs(width_a)
    hlb, hwb = 0.5 * np.abs(length_b), 0.5 * np.abs(width_b)
    # Relative rotation: |cos|, |sin| of the heading difference give each box's extent on the other's axes.
    cos_ab = np.abs(ca * cb + sa * sb)
    sin_ab = np.abs(sa * cb - ca * sb)
    ox, oy = offset[..., 0], offset[..., 1]
    # Penetration on the axes of A (its length, then its width direction), then of B.
    depth = np.minimum.reduce([
        hla + hlb * cos_ab + hwb * sin_ab - np.abs(ca * ox + sa * oy),
        hwa + hlb * sin_ab + hwb * cos_ab - np.abs(-sa * ox + ca * oy),
        hlb + hla * cos_ab + hwa * sin_ab - np.abs(cb * ox + sb * oy),
        hwb + hla * sin_ab + hwa * cos_ab - np.abs(-sb * ox + cb * oy),
    ])
    # Positive product: both dimensions non-zero and of one sign (counter-clockwise corners).
    has_area = (length_a * width_a > 0) & (length_b * width_b > 0)
    shape = np.shape(depth)
    depth = np.atleast_1d(depth)
    overlap = np.atleast_1d((depth > 0) & has_area)
    # A penetration below 0.1 mm can leave less area than the op's zero threshold; measure those.
    shallow = np.nonzero(overlap & (depth < _SHALLOW_DEPTH))
    if shallow[0].size:
        def pick(value):
            return np.broadcast_to(value, depth.shape)[shallow]

        area = intersection_area(
            np.zeros((shallow[0].size, 2)), pick(heading_a), pick(hla), pick(hwa),
            np.broadcast_to(offset, depth.shape + (2,))[shallow], pick(heading_b), pick(hlb), pick(hwb),
        )
        overlap[shallow] = area > _MIN_AREA
    return overlap.reshape(shape)


# The op's polygon area is zero at or below 1e-10 for twice the area (Polygon2d::kEpsilon).
_MIN_AREA = 0.5e-10
# Boxes penetrating each other by at least this much intersect over at least its square (~1e-8 m^2).
_SHALLOW_DEPTH = 1e-4


def intersection_area(center_a, heading_a, half_length_a, half_width_a, center_b, heading_b, half_length_b,
                      half_width_b) -> np.ndarray:
    """Area of the intersection of oriented boxes A and B, ``[P]`` pairs (centres ``[P, 2]``, half
    sizes), by clipping A's corners against B's four edges (Sutherland-Hodgman), pair by pair —
    meant for the few pairs whose overlap is in doubt."""
    areas = np.zeros(len(heading_a))
    for i in range(len(heading_a)):
        polygon = _corners(center_a[i], heading_a[i], half_length_a[i], half_width_a[i])
        clip = _corners(center_b[i], heading_b[i], half_length_b[i], half_width_b[i])
        for j in range(4):
            polygon = _clip(polygon, clip[j], clip[(j + 1) % 4])
            if len(polygon) < 3:
                break
        else:
            x, y = polygon[:, 0] - polygon[0, 0], polygon[:, 1] - polygon[0, 1]
            areas[i] = 0.5 * float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))
    return areas


def _corners(center, heading, half_length, half_width) -> np.ndarray:
    """The four corners of a box, counter-clockwise, ``[4, 2]``."""
    forward = np.array([np.cos(heading), np.sin(heading)]) * half_length
    left = np.array([-np.sin(heading), np.cos(heading)]) * half_width
    return np.asarray(center) + np.array([-forward - left, forward - left, forward + left, -forward + left])


def _clip(polygon: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """The part of a convex polygon left of the directed line start -> end."""
    edge = end - start
    side = edge[0] * (polygon[:, 1] - start[1]) - edge[1] * (polygon[:, 0] - start[0])
    kept = []
    for k in range(len(polygon)):
        here, there = polygon[k], polygon[(k + 1) % len(polygon)]
        s_here, s_there = side[k], side[(k + 1) % len(polygon)]
        if s_here >= 0:
            kept.append(here)
        if (s_here >= 0) != (s_there >= 0):
            kept.append(here + (there - here) * (s_here / (s_here - s_there)))
    return np.array(kept).reshape(-1, 2)
