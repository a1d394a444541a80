"""Plane geometry shared by features, scene sources, reports and the planner: angles and polylines.

Numpy only (part of the deployment core). Angles in radians, positions in metres.
"""

from __future__ import annotations

from typing import Final, overload

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayFloat64, NDArrayInt


@overload
def wrap_angle(angle_rad: float) -> float: ...


@overload
def wrap_angle(angle_rad: NDArrayFloat) -> NDArrayFloat: ...


def wrap_angle(angle_rad: float | NDArrayFloat) -> float | NDArrayFloat:
    """Wrap angles to [-pi, pi).

    Args:
        angle_rad: an angle or an array of angles [rad], any shape; the dtype of an array is kept.

    Returns:
        The wrapped angle(s): a python float for a scalar input, else an array of the input's shape.
    """
    if isinstance(angle_rad, np.ndarray):
        return (angle_rad + np.pi) % (2 * np.pi) - np.pi
    return float((float(angle_rad) + np.pi) % (2 * np.pi) - np.pi)


NEAR_SEARCH_MIN_PIECES: Final = 16
"""`resample_polyline(within_m=...)` searches for near pieces only above this many pieces."""


def resample_polyline(
    points_xy: NDArrayFloat, segment_m: float, num_points: int, *, within_m: float | None = None
) -> list[NDArrayFloat64]:
    """Cut a polyline into pieces of at most ``segment_m`` and resample each to equal spacing.

    Args:
        points_xy: (M, 2) ordered points [m]; consecutive duplicates are allowed.
        segment_m: maximum piece length [m].
        num_points: points per piece.
        within_m: when given and the polyline has more than `NEAR_SEARCH_MIN_PIECES` pieces, only
            the pieces whose stretch of the polyline comes within this distance of the origin
            (0, 0) are built (plus possibly a neighbour): the same pieces, in the same order, as
            without it, minus far ones; the work is bounded by the polyline's length near the
            origin, not by its total length (a 1e7 m lane is cheap). Shorter polylines give all
            their pieces (searching would cost more than it saves).

    Returns:
        List of (num_points, 2) pieces in arc-length order; empty when the polyline has no point.
        A single point (or zero-length polyline) gives one piece of repeated points.
    """
    pts = np.asarray(points_xy, dtype=np.float64)
    if pts.shape[0] == 0:
        return []
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(step)])
    total = float(arc[-1])
    if total < 1e-6:
        return [np.repeat(pts[:1], num_points, axis=0)]
    n_pieces = max(1, int(np.ceil(total / segment_m - 1e-9)))
    piece_m = total / n_pieces
    near = within_m is not None and n_pieces > NEAR_SEARCH_MIN_PIECES
    index = _pieces_near_origin(pts, arc, piece_m, n_pieces, float(within_m or 0.0)) if near else np.arange(n_pieces)
    # the bounds np.linspace(0, total, n_pieces + 1) would give, for the chosen pieces only
    lo = index * piece_m
    hi = np.where(index + 1 == n_pieces, total, (index + 1) * piece_m)
    targets = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, num_points)
    keep = np.concatenate([[True], step > 1e-9])
    arc_k, pts_k = arc[keep], pts[keep]
    x = np.interp(targets, arc_k, pts_k[:, 0])
    y = np.interp(targets, arc_k, pts_k[:, 1])
    return list(np.stack([x, y], axis=-1))


def _pieces_near_origin(
    pts: NDArrayFloat64, arc: NDArrayFloat64, piece_m: float, n_pieces: int, radius_m: float
) -> NDArrayInt:
    """(K,) sorted indices of the pieces whose arc interval meets a polyline stretch within ``radius_m`` of 0."""
    start, d = pts[:-1], np.diff(pts, axis=0)
    a = (d * d).sum(axis=1)
    b = 2.0 * (start * d).sum(axis=1)
    c = (start * start).sum(axis=1) - radius_m**2
    disc = b * b - 4.0 * a * c
    hit = (disc >= 0.0) & (a > 0.0)
    root = np.sqrt(np.where(hit, disc, 0.0))
    safe_a = np.where(a > 0.0, a, 1.0)
    t0 = np.clip((-b - root) / (2.0 * safe_a), 0.0, 1.0)
    t1 = np.clip((-b + root) / (2.0 * safe_a), 0.0, 1.0)
    hit &= t0 <= t1
    length = np.sqrt(a)
    near_lo = arc[:-1][hit] + t0[hit] * length[hit]
    near_hi = arc[:-1][hit] + t1[hit] * length[hit]
    k_lo = np.clip(np.floor(near_lo / piece_m).astype(np.int64) - 1, 0, n_pieces - 1)
    k_hi = np.clip(np.floor(near_hi / piece_m).astype(np.int64) + 1, 0, n_pieces - 1)
    if k_lo.size == 0:
        return np.zeros(0, dtype=np.int64)
    counts = k_hi - k_lo + 1
    offsets = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    return np.unique(np.repeat(k_lo, counts) + offsets)
