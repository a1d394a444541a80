"""Candidate ego plans from the lane graph: lateral options x speed profiles.

Lateral options: keep the current lane, change to the left or right neighbour lane (when they
exist and the ego is not inside a junction). Each option is a reference path: the lane sequence
ahead along the route (`LaneGraph.path_ahead`), with the ego's current lateral offset blended out
over ``max(min_lane_change_m, v * lane_change_duration_s)`` (a lane change) or ``max(8, 1.5 v)`` metres
(re-centring), using a smoothstep ``w(u) = 3u^2 - 2u^3``:

    path(s) = lane(s) + (1 - w(s / L_blend)) * (p_ego - lane(0)).

Speed profiles along each path, integrated at ``dt_s`` with ``a`` clipped to the vehicle limits:

- ``keep``: a = 0;
- ``acc1``/``acc2``: the configured accelerations up to the path's speed limit;
- ``dec1``: the mild deceleration down to half the current speed; ``dec2``: the strong one to a stop;
- ``stop``: cruise, then brake to stop ``stop_gap_m`` before the first conflict point (junction entry,
  stopped leader, end of the lane graph), creeping towards it when slow;
- ``follow``: IDM behind the leader on the path (the agent nearest ahead within
  ``leader_lateral_m`` of it, extrapolated at constant speed);
- ``yield``: at most 4 m/s until 15 m past the next junction entry (within 80 m), then towards the
  limit; with no junction ahead, 70 % of the current speed.

Hard stop points (the end of a dead-end lane, a lane in ``stop_lane_ids`` such as a red light) cap
every profile: whenever stopping there needs more than 1.5 m/s^2 (and at most 4.5 m/s^2), the
profile brakes for it.

Shapes: P candidates, F steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from planner_demo.config import CandidateConfig, VehicleLimits
from planner_demo.lanes import LaneGraph, LanePath, interp_polyline, project_on_polyline
from planner_demo.state import EgoState

PROFILES: Final = ("keep", "acc1", "acc2", "dec1", "dec2", "stop", "follow", "yield")
_BRAKE_TRIGGER_MPS2: Final = 1.5
_MAX_STOP_FOR_HARD_MPS2: Final = 4.5
_YIELD_SPEED_MPS: Final = 4.0
_YIELD_REACH_M: Final = 80.0


@dataclass(frozen=True, eq=False)
class AgentsNow:
    """Current state of the other agents (for leader detection).

    Attributes:
        xy: (A, 2) positions [m].
        velocity: (A, 2) velocities [m/s].
        length_m: (A,) lengths [m].
    """

    xy: NDArrayFloat
    velocity: NDArrayFloat
    length_m: NDArrayFloat

    @staticmethod
    def none() -> AgentsNow:
        """No agents.

        Returns:
            An empty `AgentsNow`.
        """
        return AgentsNow(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))


@dataclass(frozen=True, eq=False)
class CandidateSet:
    """Candidate plans and their reference paths.

    Attributes:
        xy: (P, F, 2) positions [m] at ``dt_s`` steps from now (step 1 .. F).
        heading_rad: (P, F) headings [rad].
        speed_mps: (P, F) speeds [m/s].
        accel_mps2: (P, F) accelerations [m/s^2].
        s_m: (P, F) arc length along the reference path [m].
        labels: "lateral/profile" per candidate.
        path_index: (P,) index into ``paths``.
        paths: the reference paths (one per lateral option).
        hard_stop_m: (P,) arc length the plan must not pass (inf: none).
        on_route: (P,) the path stays on the route.
        lane_change: (P,) the candidate changes lane.
        speed_limit_mps: (P,) speed limit of the path.
        dt_s: step [s].
    """

    xy: NDArrayFloat
    heading_rad: NDArrayFloat
    speed_mps: NDArrayFloat
    accel_mps2: NDArrayFloat
    s_m: NDArrayFloat
    labels: tuple[str, ...]
    path_index: NDArrayInt
    paths: tuple[LanePath, ...]
    hard_stop_m: NDArrayFloat
    on_route: NDArrayBool
    lane_change: NDArrayBool
    speed_limit_mps: NDArrayFloat
    dt_s: float

    @property
    def num(self) -> int:
        """P, the number of candidates."""
        return int(self.xy.shape[0])


def _smoothstep(u: NDArrayFloat) -> NDArrayFloat:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _blend_path(path: LanePath, ego_xy: NDArrayFloat, blend_m: float) -> LanePath:
    """Shift the start of a path onto the ego and blend the offset out over ``blend_m``."""
    offset = ego_xy - path.xy[0]
    # resample densely inside the blend (lane shapes may be two points far apart)
    dense = np.linspace(0.0, min(blend_m, path.length_m), max(2, int(np.ceil(min(blend_m, path.length_m))) + 1))
    arc_in = np.union1d(dense, path.arc_m)
    xy_in = np.stack([np.interp(arc_in, path.arc_m, path.xy[:, 0]), np.interp(arc_in, path.arc_m, path.xy[:, 1])], -1)
    w = 1.0 - _smoothstep(arc_in / max(blend_m, 1e-3))
    xy = xy_in + w[:, None] * offset[None, :]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    return LanePath(
        xy=xy,
        arc_m=arc,
        lane_ids=path.lane_ids,
        on_route=path.on_route,
        junction_entry_m=path.junction_entry_m,
        dead_end_m=path.dead_end_m,
        speed_limit_mps=path.speed_limit_mps,
        lane_end_m=path.lane_end_m,
    )


def _leader(path: LanePath, agents: AgentsNow, lateral_m: float) -> tuple[float, float, float] | None:
    """(arc position, speed along the path, length) of the nearest agent ahead on the path."""
    best: tuple[float, float, float] | None = None
    for i in range(agents.xy.shape[0]):
        s, lat = project_on_polyline(path.xy, path.arc_m, agents.xy[i])
        if s <= 0.5 or s >= path.length_m - 0.5 or abs(lat) > lateral_m:
            continue
        _, tan = interp_polyline(path.xy, path.arc_m, np.asarray([s]))
        v_along = float(agents.velocity[i] @ tan[0])
        if v_along < -1.0:
            continue
        if best is None or s < best[0]:
            best = (s, max(v_along, 0.0), float(agents.length_m[i]))
    return best


AccelLaw = Callable[[float, float, float], float]


def _clamp(x: float, lo: float, hi: float) -> float:
    """``min(max(x, lo), hi)`` for Python floats (``np.clip`` costs ~7 us a call; the integrator calls it
    2 x F times per candidate profile). NaN stays NaN, like ``np.clip``."""
    return min(max(x, lo), hi)


def _integrate(
    law: AccelLaw, v0: float, steps: int, dt_s: float, v_cap: float, limits: VehicleLimits
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    s_out, v_out, a_out = np.zeros(steps), np.zeros(steps), np.zeros(steps)
    s, v = 0.0, v0
    for k in range(steps):
        a = _clamp(float(law(s, v, k * dt_s)), limits.min_accel_mps2, limits.max_accel_mps2)
        v_new = _clamp(v + a * dt_s, 0.0, v_cap)
        a = (v_new - v) / dt_s
        s += 0.5 * (v + v_new) * dt_s
        v = v_new
        s_out[k], v_out[k], a_out[k] = s, v, a
    return s_out, v_out, a_out


def _stop_law(stop_m: float, v_lim: float, creep: bool) -> AccelLaw:
    def law(s: float, v: float, t: float) -> float:
        rem = stop_m - s
        if rem <= 0.05:
            return -1e3 if v > 0 else 0.0
        need = -(v * v) / (2.0 * rem)
        if need < -_BRAKE_TRIGGER_MPS2:
            return need
        if creep:
            v_approach = min(v_lim, math.sqrt(2.0 * _BRAKE_TRIGGER_MPS2 * 0.8 * rem))
            return _clamp(float(v_approach - v), -_BRAKE_TRIGGER_MPS2, 1.0)
        return 0.0

    return law


def _hard_stop_law(stop_m: float) -> AccelLaw | None:
    if not np.isfinite(stop_m):
        return None

    def law(s: float, v: float, t: float) -> float:
        rem = stop_m - s
        if rem <= 0.05:
            return -1e3 if v > 0 else 0.0
        need = -(v * v) / (2.0 * rem)
        return need if need < -_BRAKE_TRIGGER_MPS2 else np.inf

    return law


def _profile_laws(
    path: LanePath, ego: EgoState, leader: tuple[float, float, float] | None, cfg: CandidateConfig,
    limits: VehicleLimits, v_lim: float,
) -> dict[str, AccelLaw]:
    v0 = ego.speed_mps
    laws: dict[str, AccelLaw] = {"keep": lambda s, v, t: 0.0}
    def accelerate(acc: float) -> AccelLaw:
        return lambda s, v, t: min(acc, (v_lim - v) / cfg.dt_s)

    def decelerate(dec: float, target: float) -> AccelLaw:
        return lambda s, v, t: max(dec, (target - v) / cfg.dt_s) if v > target else 0.0

    for name, acc in zip(("acc1", "acc2"), cfg.accel_mps2, strict=False):
        laws[name] = accelerate(acc)
    for name, dec, target in zip(("dec1", "dec2"), cfg.decel_mps2, (0.5 * v0, 0.0), strict=False):
        laws[name] = decelerate(dec, target)
    half = 0.5 * (limits.length_m)
    conflicts = [j for j in path.junction_entry_m if j > 1.0]
    if np.isfinite(path.dead_end_m):
        conflicts.append(path.dead_end_m)
    if leader is not None and leader[1] < 1.0:
        conflicts.append(leader[0] - 0.5 * leader[2] - half + 0.5 * cfg.stop_gap_m)
    stop_m = (min(conflicts) - half - cfg.stop_gap_m) if conflicts else (3.0 * v0 + 8.0)
    laws["stop"] = _stop_law(max(stop_m, 0.0), v_lim, creep=True)

    def follow(s: float, v: float, t: float) -> float:
        free = 1.0 - (v / max(v_lim, 0.1)) ** 4
        a_max, b = limits.max_accel_mps2 * 0.6, 2.0
        if leader is None:
            return a_max * free
        s_l = leader[0] + leader[1] * t
        gap = max(s_l - s - 0.5 * leader[2] - half, 0.1)
        dyn = v * cfg.follow_time_gap_s + v * (v - leader[1]) / (2 * math.sqrt(a_max * b))
        s_star = cfg.follow_min_gap_m + max(0.0, dyn)
        return a_max * (free - (s_star / gap) ** 2)

    laws["follow"] = follow
    junction = next((j for j in path.junction_entry_m if -5.0 < j < _YIELD_REACH_M), None)

    def yield_law(s: float, v: float, t: float) -> float:
        if junction is None:
            target = min(v_lim, 0.7 * v0)
        elif s < junction + 15.0:
            target = min(v_lim, _YIELD_SPEED_MPS)
        else:
            target = v_lim
        return _clamp(float(target - v), -2.5, 1.0)

    laws["yield"] = yield_law
    return laws


def generate_candidates(
    graph: LaneGraph,
    ego: EgoState,
    route_edges: tuple[str, ...],
    agents: AgentsNow,
    cfg: CandidateConfig,
    limits: VehicleLimits,
    stop_lane_ids: frozenset[str] = frozenset(),
) -> CandidateSet | None:
    """Candidate plans around the ego.

    Args:
        graph: lane graph of the network.
        ego: the ego state.
        route_edges: the ego's route.
        agents: other agents now (leader detection).
        cfg: candidate settings.
        limits: vehicle limits.
        stop_lane_ids: lanes whose end must not be passed (red lights).

    Returns:
        The candidates (8 to ``cfg.max_candidates``), or None when the ego is on no lane.
    """
    lane_id = graph.locate(ego.xy, ego.heading_rad, route_edges)
    if lane_id is None:
        return None
    info = graph.lane(lane_id)
    v0 = max(ego.speed_mps, 0.0)
    options: list[tuple[str, str, float]] = [("keep", lane_id, max(8.0, 1.5 * v0))]
    change_m = max(cfg.min_lane_change_m, v0 * cfg.lane_change_duration_s)
    if info.left_id is not None:
        options.append(("left", info.left_id, change_m))
    if info.right_id is not None:
        options.append(("right", info.right_id, change_m))
    reach = max(cfg.lookahead_m, (v0 + limits.max_accel_mps2 * cfg.steps * cfg.dt_s) * cfg.steps * cfg.dt_s + 20.0)
    paths: list[LanePath] = []
    rows: list[tuple[int, str, NDArrayFloat, NDArrayFloat, NDArrayFloat, float]] = []
    for lateral, lid, blend in options:
        raw = graph.path_ahead(lid, ego.xy, route_edges, reach)
        path = _blend_path(raw, ego.xy, blend)
        v_lim = min(max(path.speed_limit_mps, 1.0), limits.max_speed_mps)
        v_cap = max(v_lim, v0)
        leader = _leader(path, agents, cfg.leader_lateral_m)
        hard = float("inf")
        if np.isfinite(path.dead_end_m):
            hard = path.dead_end_m - 0.5 * limits.length_m - 0.5
        for stop_lane in stop_lane_ids:
            end = path.end_of_lane_m(stop_lane)
            if end is not None and end > 0.0:
                need = v0 * v0 / (2.0 * max(end - 0.5 * limits.length_m - 1.0, 0.1))
                if need <= _MAX_STOP_FOR_HARD_MPS2:
                    hard = min(hard, end - 0.5 * limits.length_m - 1.0)
        hard_law = _hard_stop_law(hard)
        paths.append(path)
        for profile, law in _profile_laws(path, ego, leader, cfg, limits, v_lim).items():
            if hard_law is not None:
                law = (lambda base, hl: (lambda s, v, t: min(base(s, v, t), hl(s, v, t))))(law, hard_law)
            s, v, a = _integrate(law, v0, cfg.steps, cfg.dt_s, v_cap, limits)
            rows.append((len(paths) - 1, f"{lateral}/{profile}", s, v, a, hard))
    rows = rows[: cfg.max_candidates]
    xy, heading = [], []
    for pi, _, s, _, _, _ in rows:
        pts, tan = interp_polyline(paths[pi].xy, paths[pi].arc_m, s)
        xy.append(pts)
        heading.append(np.arctan2(tan[:, 1], tan[:, 0]))
    path_index = np.array([r[0] for r in rows], dtype=np.int64)
    return CandidateSet(
        xy=np.stack(xy),
        heading_rad=np.stack(heading),
        speed_mps=np.stack([r[3] for r in rows]),
        accel_mps2=np.stack([r[4] for r in rows]),
        s_m=np.stack([r[2] for r in rows]),
        labels=tuple(r[1] for r in rows),
        path_index=path_index,
        paths=tuple(paths),
        hard_stop_m=np.array([r[5] for r in rows]),
        on_route=np.array([paths[i].on_route for i in path_index], dtype=bool),
        lane_change=np.array([not r[1].startswith("keep") for r in rows], dtype=bool),
        speed_limit_mps=np.array([min(paths[i].speed_limit_mps, limits.max_speed_mps) for i in path_index]),
        dt_s=cfg.dt_s,
    )
