"""Oriented boxes: corners, overlap (separating axis test), gap distance; vectorised over N boxes."""

from __future__ import annotations

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat


def box_corners(xy: NDArrayFloat, heading: NDArrayFloat, length: NDArrayFloat, width: NDArrayFloat) -> NDArrayFloat:
    """Corners of oriented boxes (counter-clockwise from front-left).

    Args:
        xy: (N, 2) centres [m].
        heading: (N,) headings [rad].
        length: (N,) lengths [m].
        width: (N,) widths [m].

    Returns:
        (N, 4, 2) corners.
    """
    c, s = np.cos(heading), np.sin(heading)
    fwd = np.stack([c, s], -1) * (0.5 * length)[:, None]
    left = np.stack([-s, c], -1) * (0.5 * width)[:, None]
    return np.stack([xy + fwd + left, xy - fwd + left, xy - fwd - left, xy + fwd - left], axis=1)


def boxes_overlap(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayBool:
    """Whether one box overlaps each of N boxes (separating axis theorem).

    Args:
        a: (4, 2) corners of the first box.
        b: (N, 4, 2) corners of the others.

    Returns:
        (N,) bool.
    """
    n = b.shape[0]
    axes_a = np.broadcast_to(np.stack([a[1] - a[0], a[2] - a[1]]), (n, 2, 2))
    axes_b = np.stack([b[:, 1] - b[:, 0], b[:, 2] - b[:, 1]], axis=1)
    axes = np.concatenate([axes_a, axes_b], axis=1)  # (N, 4, 2)
    pa = np.einsum("nad,kd->nak", axes, a)  # (N, 4 axes, 4 corners)
    pb = np.einsum("nad,nkd->nak", axes, b)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(axis=1)


def _point_segment_distance(p: NDArrayFloat, s0: NDArrayFloat, s1: NDArrayFloat) -> NDArrayFloat:
    d = s1 - s0
    t = np.clip(((p - s0) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (s0 + t[..., None] * d), axis=-1)


def box_distance(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayFloat:
    """Gap between one box and each of N boxes (0 where they overlap).

    Args:
        a: (4, 2) corners.
        b: (N, 4, 2) corners.

    Returns:
        (N,) distances [m].
    """
    if b.shape[0] == 0:
        return np.zeros(0)
    a_edges0, a_edges1 = a, np.roll(a, -1, axis=0)
    b_edges0, b_edges1 = b, np.roll(b, -1, axis=1)
    # corners of a against edges of b: (N, 4 corners, 4 edges)
    d1 = _point_segment_distance(a[None, :, None, :], b_edges0[:, None], b_edges1[:, None]).min(axis=(1, 2))
    d2 = _point_segment_distance(b[:, :, None, :], a_edges0[None, None], a_edges1[None, None]).min(axis=(1, 2))
    return np.where(boxes_overlap(a, b), 0.0, np.minimum(d1, d2))
