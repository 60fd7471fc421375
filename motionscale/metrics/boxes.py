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
    the case pinned by tests/data/womd_metrics_overlap), so such a box never overlaps here.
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
    # Axes of A (its length, then its width direction), then of B; a zero gap is a touch.
    separated = np.abs(ca * ox + sa * oy) >= hla + hlb * cos_ab + hwb * sin_ab
    separated |= np.abs(-sa * ox + ca * oy) >= hwa + hlb * sin_ab + hwb * cos_ab
    separated |= np.abs(cb * ox + sb * oy) >= hlb + hla * cos_ab + hwa * sin_ab
    separated |= np.abs(-sb * ox + cb * oy) >= hwb + hla * sin_ab + hwa * cos_ab
    # Positive product: both dimensions non-zero and of one sign (counter-clockwise corners).
    has_area = (length_a * width_a > 0) & (length_b * width_b > 0)
    return ~separated & has_area
