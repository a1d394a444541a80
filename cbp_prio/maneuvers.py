"""Ego maneuver plans from the ego's state and the lanes around it: the queries that span the ego's options.

The ego's own top marginal modes are poor conditional queries for "who reacts to the ego": on a
highway they are all "keep the lane at some speed". `ego_maneuvers` builds, in the model's ego frame
(origin at the ego, +x its heading, +y to its left), plans that differ in what they ask of the others:

- ``keep``: the current speed, straight ahead;
- ``brake``: a hard brake to a stop at ``brake_decel_mps2``, then standing;
- ``accelerate``: ``accel_mps2`` up to the current speed plus ``accel_delta_mps``;
- ``lane_change_left`` / ``lane_change_right``: the current speed, shifting sideways onto the
  neighbour lane's centre over ``lane_change_s`` (smooth-step profile), only where such a lane exists:
  lane points within ``neighbour_ahead_m`` ahead, ``neighbour_lateral_m`` to that side, running in the
  ego's direction within ``heading_tolerance_rad``;
- ``stop_before_junction``: a stop ``stop_margin_m`` before the nearest junction lane point in the
  ego's corridor ahead (``|y| <= corridor_half_width_m``), only when it needs at most
  ``stop_max_decel_mps2`` and lies more than 1 m ahead.

`agent_maneuvers` builds the mirror queries for the other direction (how much an agent moves the ego):
``keep``, ``brake`` and ``accelerate`` of every candidate agent from its own current position, heading
and speed, straight along its heading (`AGENT_MANEUVERS`).

Only the agents' states (current position, heading and speed) and the scene's lane features are used; no
simulator knowledge. Straight lines are enough: following the lane centre instead changed the
"reacts to ego" AUROC of the causal benchmark by at most 0.006 (docs/interactivity.md).

Shapes: P plans, F future steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayInt
from cbp_prio.features import SceneFeatures

MANEUVERS: Final = (
    "keep", "brake", "accelerate", "lane_change_left", "lane_change_right", "stop_before_junction",
)
"""Every maneuver `ego_maneuvers` may build, in this order (the conditional ones only where possible)."""

AGENT_MANEUVERS: Final = ("keep", "brake", "accelerate")
"""The plans `agent_maneuvers` builds for every candidate agent, in this order."""


@dataclass(frozen=True)
class ManeuverConfig:
    """How the ego maneuver plans are built (SI units in the names).

    Attributes:
        brake_decel_mps2: deceleration of the hard brake.
        accel_mps2: acceleration of ``accelerate``.
        accel_delta_mps: ``accelerate`` stops gaining speed this much above the current speed.
        lane_change_s: duration of the sideways shift of a lane change.
        neighbour_lateral_m: (min, max) lateral offset of a neighbour lane's centre.
        neighbour_ahead_m: (min, max) longitudinal window in which the neighbour lane is looked for.
        heading_tolerance_rad: a neighbour lane runs within this angle of the ego's heading.
        corridor_half_width_m: junction points ahead within this lateral distance bound the stop.
        stop_margin_m: ``stop_before_junction`` stops this far before the junction point.
        stop_max_decel_mps2: ``stop_before_junction`` only when it needs at most this deceleration.
    """

    brake_decel_mps2: float = 6.0
    accel_mps2: float = 2.0
    accel_delta_mps: float = 5.0
    lane_change_s: float = 3.0
    neighbour_lateral_m: tuple[float, float] = (2.0, 5.5)
    neighbour_ahead_m: tuple[float, float] = (-5.0, 25.0)
    heading_tolerance_rad: float = 0.35
    corridor_half_width_m: float = 2.0
    stop_margin_m: float = 2.0
    stop_max_decel_mps2: float = 4.5

    def __post_init__(self) -> None:
        if min(self.brake_decel_mps2, self.accel_mps2, self.lane_change_s, self.stop_max_decel_mps2) <= 0:
            raise ValueError(f"ManeuverConfig: decelerations, accelerations and durations must be > 0, got {self}")


@dataclass(frozen=True, eq=False)
class Maneuvers:
    """Ego plans in the ego frame.

    Attributes:
        names: (P,) the maneuver of each plan (`MANEUVERS` entries, in that order).
        xy: (P, F, 2) float64 ego-frame positions [m] at steps 1..F.
    """

    names: tuple[str, ...]
    xy: NDArrayFloat

    def index(self, name: str) -> int:
        """Plan index of a maneuver, or -1 when the scene does not allow it.

        Args:
            name: a `MANEUVERS` entry.

        Returns:
            The index into ``names``.
        """
        return self.names.index(name) if name in self.names else -1


def _distance_profile(speed_mps: NDArrayFloat) -> NDArrayFloat:
    """(..., F) travelled distance at steps 1..F from speeds (..., F + 1) at steps 0..F (trapezoid), per unit dt."""
    return np.cumsum(0.5 * (speed_mps[..., 1:] + speed_mps[..., :-1]), axis=-1)


def _speed_limited(v0: float | NDArrayFloat, accel: float, cap: float | NDArrayFloat, t: NDArrayFloat) -> NDArrayFloat:
    """(..., F + 1) speed from v0 changing at ``accel`` [m/s^2] towards ``cap`` (never past it); arrays broadcast."""
    v = v0 + accel * t
    return np.minimum(v, cap) if accel > 0 else np.maximum(v, cap)


def _neighbour_offset(features: SceneFeatures, side: int, cfg: ManeuverConfig, scale_m: float) -> float | None:
    """Median lateral offset [m] of the neighbour lane on ``side`` (+1 left, -1 right), None when there is none."""
    if features.num_lanes == 0:
        return None
    pts = features.lane_points[..., 0:2].astype(np.float64).reshape(-1, 2) * scale_m
    direction = features.lane_points[..., 2:4].astype(np.float64).reshape(-1, 2)
    valid = features.lane_valid.reshape(-1)
    lateral = side * pts[:, 1]
    aligned = direction[:, 0] >= np.cos(cfg.heading_tolerance_rad)
    near = ((pts[:, 0] >= cfg.neighbour_ahead_m[0]) & (pts[:, 0] <= cfg.neighbour_ahead_m[1])
            & (lateral >= cfg.neighbour_lateral_m[0]) & (lateral <= cfg.neighbour_lateral_m[1]))
    hit = valid & aligned & near
    if not hit.any():
        return None
    return float(side * np.median(lateral[hit]))


def _junction_ahead_m(features: SceneFeatures, cfg: ManeuverConfig, scale_m: float) -> float | None:
    """Distance [m] to the nearest junction lane point in the ego's corridor ahead, None when there is none."""
    if features.num_lanes == 0 or features.lane_points.shape[-1] < 9:
        return None
    pts = features.lane_points[..., 0:2].astype(np.float64) * scale_m
    junction = (features.lane_points[..., 8] > 0.5) & features.lane_valid
    ahead = junction & (pts[..., 0] > 1.0) & (np.abs(pts[..., 1]) <= cfg.corridor_half_width_m)
    if not ahead.any():
        return None
    return float(pts[..., 0][ahead].min())


def ego_maneuvers(
    features: SceneFeatures,
    future_steps: int,
    dt_s: float,
    position_scale_m: float,
    config: ManeuverConfig = ManeuverConfig(),  # noqa: B008 - frozen
) -> Maneuvers:
    """The ego's maneuver plans for a scene (module docstring), ego frame.

    Args:
        features: the scene's features (agent 0 is the ego; its frame is the ego frame).
        future_steps: F.
        dt_s: the model's time step [s].
        position_scale_m: the feature config's position scale (lane features are divided by it).
        config: the maneuver knobs.

    Returns:
        The plans: always ``keep``, ``brake`` and ``accelerate``, then the lane changes and the stop
        where the scene allows them.
    """
    v0 = float(features.agent_speed_mps[0])
    t = dt_s * np.arange(future_steps + 1, dtype=np.float64)
    names: list[str] = []
    plans: list[NDArrayFloat] = []

    def add(name: str, speed: NDArrayFloat, lateral_m: NDArrayFloat | None = None) -> None:
        xy = np.zeros((future_steps, 2))
        xy[:, 0] = dt_s * _distance_profile(speed)
        if lateral_m is not None:
            xy[:, 1] = lateral_m
        names.append(name)
        plans.append(xy)

    keep = np.full(future_steps + 1, v0)
    add("keep", keep)
    add("brake", _speed_limited(v0, -config.brake_decel_mps2, 0.0, t))
    add("accelerate", _speed_limited(v0, config.accel_mps2, v0 + config.accel_delta_mps, t))
    u = np.clip(t[1:] / config.lane_change_s, 0.0, 1.0)
    smooth = u * u * (3.0 - 2.0 * u)
    for side, name in ((1, "lane_change_left"), (-1, "lane_change_right")):
        offset = _neighbour_offset(features, side, config, position_scale_m)
        if offset is not None:
            add(name, keep, offset * smooth)
    to_junction = _junction_ahead_m(features, config, position_scale_m)
    if to_junction is not None:
        stop_at = to_junction - config.stop_margin_m
        if stop_at > 1.0 and v0 > 0.0 and v0 * v0 / (2.0 * stop_at) <= config.stop_max_decel_mps2:
            add("stop_before_junction", _speed_limited(v0, -v0 * v0 / (2.0 * stop_at), 0.0, t))
    return Maneuvers(names=tuple(names), xy=np.stack(plans))


def agent_maneuvers(
    features: SceneFeatures,
    candidates: NDArrayInt,
    future_steps: int,
    dt_s: float,
    config: ManeuverConfig = ManeuverConfig(),  # noqa: B008 - frozen
) -> NDArrayFloat:
    """``keep``, ``brake`` and ``accelerate`` (`AGENT_MANEUVERS`) of each candidate agent, ego frame.

    Each plan runs straight along the agent's current heading from its current position, with the speed
    profiles of the ego's plans of the same names (the same knobs).

    Args:
        features: the scene's features (its frame is the ego frame).
        candidates: (C,) agent-axis positions of the agents.
        future_steps: F.
        dt_s: the model's time step [s].
        config: the maneuver knobs.

    Returns:
        (len(AGENT_MANEUVERS), C, F, 2) float64 positions [m] at steps 1..F.
    """
    idx = np.asarray(candidates, dtype=np.int64)
    xy = features.agent_xy.astype(np.float64)[idx]  # (C, 2)
    heading = features.agent_heading.astype(np.float64)[idx]
    v0 = features.agent_speed_mps.astype(np.float64)[idx]
    t = dt_s * np.arange(future_steps + 1, dtype=np.float64)[None, :]  # (1, F + 1)
    v = v0[:, None]
    speeds = (
        np.broadcast_to(v, (idx.size, future_steps + 1)),
        _speed_limited(v, -config.brake_decel_mps2, 0.0, t),
        _speed_limited(v, config.accel_mps2, v + config.accel_delta_mps, t),
    )
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # (C, 2)
    travelled = dt_s * np.stack([_distance_profile(sp) for sp in speeds])  # (3, C, F)
    return xy[None, :, None, :] + travelled[..., None] * direction[None, :, None, :]
