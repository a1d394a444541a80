"""Plane geometry shared by features, scene sources, reports and the planner: angles and polylines.

Numpy only (part of the deployment core). Angles in radians, positions in metres.
"""

from __future__ import annotations

from typing import overload

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayFloat64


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


def resample_polyline(points_xy: NDArrayFloat, segment_m: float, num_points: int) -> list[NDArrayFloat64]:
    """Cut a polyline into pieces of at most ``segment_m`` and resample each to equal spacing.

    Args:
        points_xy: (M, 2) ordered points [m]; consecutive duplicates are allowed.
        segment_m: maximum piece length [m].
        num_points: points per piece.

    Returns:
        List of (num_points, 2) pieces; empty when the polyline has no point. A single point
        (or zero-length polyline) gives one piece of repeated points.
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
    bounds = np.linspace(0.0, total, n_pieces + 1)
    targets = bounds[:-1, None] + (bounds[1:] - bounds[:-1])[:, None] * np.linspace(0.0, 1.0, num_points)
    keep = np.concatenate([[True], step > 1e-9])
    arc_k, pts_k = arc[keep], pts[keep]
    x = np.interp(targets, arc_k, pts_k[:, 0])
    y = np.interp(targets, arc_k, pts_k[:, 1])
    return list(np.stack([x, y], axis=-1))
