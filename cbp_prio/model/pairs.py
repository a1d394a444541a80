"""Geometric relations between agents of one scene: in-lane leader/follower, crossing paths, braking plans.

numpy only. Used by training (which agents to draw as queries) and by evaluation (pair types,
the brake test). All inputs are ego-frame arrays of `cbp_prio.features.SceneFeatures`.

Definitions (scenes carry no lane ids, so "same lane" is geometric):

- ``leads[i, j]``: j is the in-lane leader of i: j is ahead of i (``min_gap_m`` < dx ≤ ``max_gap_m`` in i's
  frame), their headings differ by less than 30°, and laterally they share a lane: either
  |dy| < ``lane_half_width_m`` in i's frame now, or i's known path (current + future) passes within
  ``lane_half_width_m`` of j's current position (j is where i is going: curved lanes).
- ``crossing[i, j]``: neither leads the other and their paths (current + known future positions,
  any two times) come within ``crossing_m`` of each other. This includes neighbours in adjacent
  lanes that drive side by side, as well as paths that cross at junctions.

Shapes: A agents, F future steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt

PAIR_TYPES: Final = ("leader_follower", "crossing", "other")


@dataclass(frozen=True)
class PairConfig:
    """Thresholds of the pair relations.

    Attributes:
        min_gap_m: nearest in-lane leader, centre to centre [m] (closer is side by side).
        max_gap_m: farthest in-lane leader, centre to centre [m].
        lane_half_width_m: lateral tolerance of "same lane" [m].
        max_heading_diff_rad: headings of a leader and its follower differ by less than this [rad].
        crossing_m: paths closer than this (any two times) are crossing [m].
        path_stride: subsampling of future steps in the path-distance tests.
    """

    min_gap_m: float = 3.0
    max_gap_m: float = 50.0
    lane_half_width_m: float = 1.75
    max_heading_diff_rad: float = np.pi / 6
    crossing_m: float = 5.0
    path_stride: int = 2


def _paths(
    xy: NDArrayFloat, future_xy: NDArrayFloat, future_valid: NDArrayBool, stride: int
) -> tuple[NDArrayFloat, NDArrayBool]:
    """(A, 1 + F', 2) current + subsampled future positions and their (A, 1 + F') validity."""
    pts = np.concatenate([xy[:, None], future_xy[:, stride - 1 :: stride]], axis=1).astype(np.float64)
    ok = np.concatenate([np.ones((xy.shape[0], 1), bool), future_valid[:, stride - 1 :: stride]], axis=1)
    return pts, ok


def leader_matrix(
    xy: NDArrayFloat,
    heading: NDArrayFloat,
    future_xy: NDArrayFloat,
    future_valid: NDArrayBool,
    config: PairConfig | None = None,
) -> NDArrayBool:
    """Which agent leads which in lane (see the module docstring).

    Args:
        xy: (A, 2) current positions [m].
        heading: (A,) current headings [rad].
        future_xy: (A, F, 2) known futures [m] (only valid steps are read).
        future_valid: (A, F) bool.
        config: thresholds.

    Returns:
        (A, A) bool, ``[i, j]`` True where j is i's in-lane leader; the diagonal is False.
    """
    cfg = PairConfig() if config is None else config
    xy = np.asarray(xy, np.float64)
    c, s = np.cos(heading), np.sin(heading)
    d = xy[None, :, :] - xy[:, None, :]  # (i, j, 2): j relative to i
    dx = d[..., 0] * c[:, None] + d[..., 1] * s[:, None]
    dy = -d[..., 0] * s[:, None] + d[..., 1] * c[:, None]
    dh = np.abs(np.angle(np.exp(1j * (heading[None, :] - heading[:, None]))))
    ahead = (dx > cfg.min_gap_m) & (dx <= cfg.max_gap_m) & (dh < cfg.max_heading_diff_rad)
    lateral = np.abs(dy) < cfg.lane_half_width_m
    # else: j's current position within the lane width of i's path (a curved lane); computed only
    # for the pairs where it decides the answer
    ii, jj = np.nonzero(ahead & ~lateral)
    if ii.size:
        pts, ok = _paths(xy, future_xy, future_valid, 1)
        gap = np.linalg.norm(pts[ii] - xy[jj][:, None, :], axis=-1)  # (pairs, 1 + F)
        lateral[ii, jj] = np.where(ok[ii], gap, np.inf).min(axis=-1) < cfg.lane_half_width_m
    out = ahead & lateral
    np.fill_diagonal(out, False)
    return np.asarray(out, bool)


def crossing_matrix(
    xy: NDArrayFloat,
    future_xy: NDArrayFloat,
    future_valid: NDArrayBool,
    leads: NDArrayBool,
    config: PairConfig | None = None,
) -> NDArrayBool:
    """Pairs whose paths come within ``crossing_m`` and that are not leader and follower.

    Args:
        xy, future_xy, future_valid, leads, config: as `crossing_rows`.

    Returns:
        (A, A) symmetric bool; the diagonal is False.
    """
    return crossing_rows(xy, future_xy, future_valid, leads, np.arange(np.asarray(xy).shape[0]), config)


def crossing_rows(
    xy: NDArrayFloat,
    future_xy: NDArrayFloat,
    future_valid: NDArrayBool,
    leads: NDArrayBool,
    rows: NDArrayInt,
    config: PairConfig | None = None,
) -> NDArrayBool:
    """The rows ``rows`` of `crossing_matrix`, computed for those rows only (the same values).

    Args:
        xy: (A, 2) current positions [m].
        future_xy: (A, F, 2) known futures [m].
        future_valid: (A, F) bool.
        leads: (A, A) from `leader_matrix`.
        rows: (R,) int agent indices.
        config: thresholds.

    Returns:
        (R, A) bool, row r is agent ``rows[r]``'s crossing partners (never itself).
    """
    cfg = PairConfig() if config is None else config
    rows = np.asarray(rows, np.int64)
    pts, ok = _paths(np.asarray(xy, np.float64), future_xy, future_valid, cfg.path_stride)
    # bounding boxes of the paths (the current position is always valid): where the boxes are
    # crossing_m apart along x or y, every point pair is too (|dx| <= the distance), so only the
    # other pairs need their (T, T) distances; the result is the same as computing all of them
    lo = np.where(ok[..., None], pts, np.inf).min(axis=1)  # (A, 2)
    hi = np.where(ok[..., None], pts, -np.inf).max(axis=1)
    box_gap = np.maximum(lo[None, :, :] - hi[rows, None, :], lo[rows, None, :] - hi[None, :, :])  # (R, A, 2)
    rr, jj = np.nonzero((box_gap < cfg.crossing_m).all(axis=-1))
    close = np.zeros((rows.size, pts.shape[0]), bool)
    if rr.size:
        ii = rows[rr]
        d = np.linalg.norm(pts[ii][:, :, None, :] - pts[jj][:, None, :, :], axis=-1)  # (pairs, T, T)
        both = ok[ii][:, :, None] & ok[jj][:, None, :]
        close[rr, jj] = np.where(both, d, np.inf).min(axis=(-1, -2)) < cfg.crossing_m
    out = close & ~leads[rows] & ~leads[:, rows].T
    out[np.arange(rows.size), rows] = False
    return np.asarray(out, bool)


def pair_types(
    xy: NDArrayFloat,
    heading: NDArrayFloat,
    future_xy: NDArrayFloat,
    future_valid: NDArrayBool,
    config: PairConfig | None = None,
) -> np.ndarray:
    """Type of every ordered pair as an index into `PAIR_TYPES`.

    Args:
        xy: (A, 2) current positions [m].
        heading: (A,) current headings [rad].
        future_xy: (A, F, 2) known futures [m].
        future_valid: (A, F) bool.
        config: thresholds.

    Returns:
        (A, A) int64: 0 leader_follower (either leads the other), 1 crossing, 2 other.
    """
    leads = leader_matrix(xy, heading, future_xy, future_valid, config)
    cross = crossing_matrix(xy, future_xy, future_valid, leads, config)
    out = np.full(leads.shape, 2, np.int64)
    out[cross] = 1
    out[leads | leads.T] = 0
    return out


def braking_plan(path_xy: NDArrayFloat, speed_mps: float, decel_mps2: float, dt_s: float) -> NDArrayFloat:
    """A braking trajectory along a known path: constant deceleration from the current speed to a stop.

    The distance travelled by step f is ``s_f = v t_f - a t_f^2 / 2`` (held at ``v^2 / 2a`` once
    stopped); the position is the point at arc length ``s_f`` along ``path_xy`` (linearly
    interpolated; extended straight past its end).

    Args:
        path_xy: (1 + F, 2) current position followed by the agent's F known future positions [m].
        speed_mps: current speed [m/s] (≥ 0).
        decel_mps2: deceleration [m/s²] (> 0).
        dt_s: step [s].

    Returns:
        (F, 2) braking trajectory [m].

    Raises:
        ValueError: non-positive deceleration or negative speed.
    """
    if not decel_mps2 > 0 or not speed_mps >= 0:
        raise ValueError(f"braking_plan: need decel_mps2 > 0 and speed_mps >= 0, got {decel_mps2}, {speed_mps}")
    path = np.asarray(path_xy, np.float64)
    steps = path.shape[0] - 1
    t = np.arange(1, steps + 1) * dt_s
    t_stop = speed_mps / decel_mps2
    tt = np.minimum(t, t_stop)
    s = speed_mps * tt - 0.5 * decel_mps2 * tt * tt
    seg = np.diff(path, axis=0)
    seg_len = np.linalg.norm(seg, axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    out = np.empty((steps, 2))
    moving = np.flatnonzero(seg_len > 1e-6)
    if moving.size == 0:
        out[:] = path[0]
        return out
    last_dir = seg[moving[-1]] / seg_len[moving[-1]]
    for f, sf in enumerate(s):
        if sf >= cum[-1]:
            out[f] = path[-1] + last_dir * (sf - cum[-1])
            continue
        k = int(np.searchsorted(cum, sf, side="right") - 1)
        k = min(max(k, 0), steps - 1)
        frac = 0.0 if seg_len[k] <= 1e-6 else (sf - cum[k]) / seg_len[k]
        out[f] = path[k] + frac * seg[k]
    return out


def transplant_motion(
    from_xy: NDArrayFloat, from_now_xy: NDArrayFloat, from_heading: float, to_now_xy: NDArrayFloat, to_heading: float
) -> NDArrayFloat:
    """Another agent's motion, moved to start at this agent's pose (the wrong-query control).

    Args:
        from_xy: (F, 2) the donor's future [m].
        from_now_xy: (2,) the donor's current position [m].
        from_heading: the donor's current heading [rad].
        to_now_xy: (2,) the receiving agent's current position [m].
        to_heading: its current heading [rad].

    Returns:
        (F, 2) the donor's displacements, rotated by the heading difference, from ``to_now_xy``.
    """
    a = to_heading - from_heading
    c, s = np.cos(a), np.sin(a)
    rot = np.array([[c, -s], [s, c]])
    rel = np.asarray(from_xy, np.float64) - np.asarray(from_now_xy, np.float64)
    return np.asarray(rel @ rot.T + np.asarray(to_now_xy, np.float64), np.float64)
