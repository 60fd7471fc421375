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
    """Whether oriented boxes A and B intersect (separating-axis test), broadcast over ``[...]``.

    Centres are ``[..., 2]``; headings (rad) and full lengths/widths (m) are ``[...]``. Boxes that
    only touch count as overlapping (a measure-zero case).
    """
    offset = np.asarray(center_b, dtype=np.float64) - np.asarray(center_a, dtype=np.float64)
    ca, sa = np.cos(heading_a), np.sin(heading_a)
    cb, sb = np.cos(heading_b), np.sin(heading_b)
    hla, hwa = 0.5 * np.asarray(length_a, np.float64), 0.5 * np.asarray(width_a, np.float64)
    hlb, hwb = 0.5 * np.asarray(length_b, np.float64), 0.5 * np.asarray(width_b, np.float64)
    # Relative rotation: |cos|, |sin| of the heading difference give each box's extent on the other's axes.
    cos_ab = np.abs(ca * cb + sa * sb)
    sin_ab = np.abs(sa * cb - ca * sb)
    ox, oy = offset[..., 0], offset[..., 1]
    # Axes of A (its length, then its width direction), then of B.
    separated = np.abs(ca * ox + sa * oy) > hla + hlb * cos_ab + hwb * sin_ab
    separated |= np.abs(-sa * ox + ca * oy) > hwa + hlb * sin_ab + hwb * cos_ab
    separated |= np.abs(cb * ox + sb * oy) > hlb + hla * cos_ab + hwa * sin_ab
    separated |= np.abs(-sb * ox + cb * oy) > hwb + hla * sin_ab + hwa * cos_ab
    return ~separated
