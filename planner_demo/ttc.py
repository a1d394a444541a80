"""Time-to-collision after nuPlan's ``time_to_collision_within_bound``, and the near-miss test.

At one instant, for the ego (centre, heading, speed, footprint) and the other vehicles:

1. **No TTC while the ego is stopped** (speed <= ``stopped_speed_mps``, nuPlan's 5e-3 m/s): every
   agent's TTC is infinite.
2. **Only agents in the ego's path**: an agent is a candidate when it is *ahead* (the bearing of its
   centre from the ego's rear axle is within ``ahead_angle_deg`` = 20 deg of the ego's heading), or,
   while the ego is between lanes or inside an intersection, when it is *not behind* (bearing at most
   ``behind_angle_deg`` = 150 deg). Agents closing in from behind never count: the fault would be
   theirs.
3. **Constant-velocity projection of both footprints**: the ego's and each candidate's oriented box
   move along their current headings at their current speeds; the TTC is the first time
   ``k * time_step_s`` (k = 1, 2, ... while below ``horizon_s``; nuPlan: 0.1 s steps, 3 s horizon)
   at which the two boxes overlap (touching counts), infinite when they never do. A prefilter keeps only
   agents whose swept box (the box elongated by its travel over the horizon) overlaps the ego's: a
   translating box never leaves its swept box, so the prefilter changes no answer.

The rear axle is taken at the ego's rear bumper, as in `planner_demo.closed_loop.classify_collision`
(the same point for both rules).

A **near-miss** (`NearMissConfig`) at a step: a candidate of rule 2 with TTC below ``ttc_s``
(0.5 s), or a candidate closer than ``gap_m`` (1 m, box to box) with which a collision would be the
ego's fault by the nuPlan rules of `planner_demo.closed_loop.classify_collision` (its front bumper
extended by ``gap_m``). nuPlan's candidate rule is itself its fault rule for TTC (agents ahead, or not
behind while the ego straddles lanes or is in a junction), so the TTC part needs no second test.

Shapes: N agents, T projection steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat
from planner_demo.geometry import box_corners, boxes_overlap


@dataclass(frozen=True)
class TTCConfig:
    """nuPlan's time-to-collision settings (``time_to_collision_within_bound``).

    Attributes:
        time_step_s: projection step [s].
        horizon_s: projection horizon [s] (steps strictly below it are checked).
        stopped_speed_mps: the ego at or below this speed has no TTC.
        ahead_angle_deg: an agent whose bearing from the ego's rear axle is below this is ahead.
        behind_angle_deg: an agent whose bearing exceeds this is behind.
    """

    time_step_s: float = 0.1
    horizon_s: float = 3.0
    stopped_speed_mps: float = 5e-3
    ahead_angle_deg: float = 20.0
    behind_angle_deg: float = 150.0

    def __post_init__(self) -> None:
        if not (self.time_step_s > 0 and self.horizon_s > self.time_step_s):
            raise ValueError(f"TTCConfig: need 0 < time_step_s < horizon_s, got {self.time_step_s}, {self.horizon_s}")

    @property
    def times_s(self) -> NDArrayFloat:
        """(T,) projection times: ``k * time_step_s`` for k = 1 .. below the horizon."""
        n = int(math.ceil(self.horizon_s / self.time_step_s - 1e-9)) - 1
        return self.time_step_s * np.arange(1, n + 1, dtype=np.float64)


@dataclass(frozen=True)
class NearMissConfig:
    """What counts as a near-miss (the module docstring).

    Attributes:
        ttc_s: TTC below this is a near-miss.
        gap_m: a box gap below this to an agent the ego would be at fault with is a near-miss [m].
    """

    ttc_s: float = 0.5
    gap_m: float = 1.0


DEFAULT_TTC: Final = TTCConfig()
"""nuPlan's settings."""
DEFAULT_NEAR_MISS: Final = NearMissConfig()
"""The study's near-miss thresholds."""


def rear_axle_xy(xy: NDArrayFloat, heading_rad: float, length_m: float) -> NDArrayFloat:
    """The point the nuPlan bearing rules measure from (the rear bumper's centre).

    Args:
        xy: (2,) box centre [m].
        heading_rad: heading [rad].
        length_m: box length [m].

    Returns:
        (2,) the point [m].
    """
    return np.asarray(xy, dtype=np.float64) - 0.5 * length_m * np.array([math.cos(heading_rad), math.sin(heading_rad)])


def bearing_deg(origin_xy: NDArrayFloat, heading_rad: float, points_xy: NDArrayFloat) -> NDArrayFloat:
    """Unsigned angle between a heading and the direction from ``origin_xy`` to each point.

    Args:
        origin_xy: (2,) origin [m].
        heading_rad: heading [rad].
        points_xy: (N, 2) points [m].

    Returns:
        (N,) angles in [0, 180] degrees (0 for a point at the origin).
    """
    rel = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2) - np.asarray(origin_xy, dtype=np.float64)
    fwd = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    norm = np.linalg.norm(rel, axis=1)
    cos = np.where(norm > 1e-9, rel @ fwd / np.maximum(norm, 1e-9), 1.0)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def in_path(
    ego_xy: NDArrayFloat, ego_heading_rad: float, ego_length_m: float, points_xy: NDArrayFloat,
    ego_between_lanes: bool, cfg: TTCConfig = DEFAULT_TTC,
) -> NDArrayBool:
    """nuPlan's TTC candidates: agents ahead, or not behind while the ego is between lanes or in a junction.

    Args:
        ego_xy: (2,) ego centre [m].
        ego_heading_rad: ego heading [rad].
        ego_length_m: ego length [m].
        points_xy: (N, 2) agent centres [m].
        ego_between_lanes: the ego straddles lanes or is inside an intersection.
        cfg: settings.

    Returns:
        (N,) bool.
    """
    b = bearing_deg(rear_axle_xy(ego_xy, ego_heading_rad, ego_length_m), ego_heading_rad, points_xy)
    ahead = b < cfg.ahead_angle_deg
    return ahead | (bool(ego_between_lanes) & (b <= cfg.behind_angle_deg))


def _swept_boxes(
    xy: NDArrayFloat, heading: NDArrayFloat, speed: NDArrayFloat, size_lw: NDArrayFloat, horizon_s: float
) -> NDArrayFloat:
    """(N, 4, 2) boxes elongated forward by their travel over the horizon."""
    travel = np.maximum(speed, 0.0) * horizon_s
    fwd = np.stack([np.cos(heading), np.sin(heading)], -1)
    return box_corners(xy + 0.5 * travel[:, None] * fwd, heading, size_lw[:, 0] + travel, size_lw[:, 1])


def time_to_collision(
    ego_xy: NDArrayFloat,
    ego_heading_rad: float,
    ego_speed_mps: float,
    ego_size_lw: tuple[float, float],
    xy: NDArrayFloat,
    heading: NDArrayFloat,
    speed_mps: NDArrayFloat,
    size_lw: NDArrayFloat,
    candidates: NDArrayBool | None = None,
    cfg: TTCConfig = DEFAULT_TTC,
) -> NDArrayFloat:
    """Per-agent TTC by constant-velocity projection of both footprints (rules 1 and 3 of the module).

    Args:
        ego_xy: (2,) ego centre [m].
        ego_heading_rad: ego heading [rad].
        ego_speed_mps: ego speed [m/s].
        ego_size_lw: ego length and width [m].
        xy: (N, 2) agent centres [m].
        heading: (N,) agent headings [rad].
        speed_mps: (N,) agent speeds along their headings [m/s].
        size_lw: (N, 2) agent lengths and widths [m].
        candidates: (N,) agents to project (rule 2, `in_path`); None: all.
        cfg: settings.

    Returns:
        (N,) first overlap time [s]; inf for agents that do not collide within the horizon, that are
        no candidates, or for all agents while the ego is stopped.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = xy.shape[0]
    out = np.full(n, np.inf)
    if n == 0 or ego_speed_mps <= cfg.stopped_speed_mps:
        return out
    heading = np.asarray(heading, dtype=np.float64).reshape(n)
    speed = np.asarray(speed_mps, dtype=np.float64).reshape(n)
    size = np.asarray(size_lw, dtype=np.float64).reshape(n, 2)
    keep = np.ones(n, dtype=bool) if candidates is None else np.asarray(candidates, dtype=bool).reshape(n).copy()
    ego_c = np.asarray(ego_xy, dtype=np.float64).reshape(1, 2)
    ego_h = np.array([float(ego_heading_rad)])
    ego_lw = np.array([ego_size_lw], dtype=np.float64)
    ego_v = np.array([float(ego_speed_mps)])
    if keep.any():
        swept_ego = _swept_boxes(ego_c, ego_h, ego_v, ego_lw, cfg.horizon_s)[0]
        idx = np.flatnonzero(keep)
        keep[idx] = boxes_overlap(swept_ego, _swept_boxes(xy[idx], heading[idx], speed[idx], size[idx], cfg.horizon_s))
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return out
    ego_dir = np.array([math.cos(ego_heading_rad), math.sin(ego_heading_rad)])
    dirs = np.stack([np.cos(heading[idx]), np.sin(heading[idx])], -1) * speed[idx, None]
    for t in cfg.times_s:
        ego_box = box_corners(ego_c + ego_speed_mps * t * ego_dir, ego_h, ego_lw[:, 0], ego_lw[:, 1])[0]
        boxes = box_corners(xy[idx] + t * dirs, heading[idx], size[idx, 0], size[idx, 1])
        hit = boxes_overlap(ego_box, boxes) & ~np.isfinite(out[idx])
        out[idx[hit]] = t
        if np.isfinite(out[idx]).all():
            break
    return out
