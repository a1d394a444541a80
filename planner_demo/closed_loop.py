"""The closed loop: one SUMO process (libsumo), the ego driven by the planner, SUMO drivers around it.

An episode is simulated first and measured afterwards (`run_episode` = `simulate` then `measure`):

- `simulate` runs SUMO. Per SUMO step (``sim_step_s`` = 0.1 s) the ego is placed on its current plan
  with ``vehicle.moveToXY(ego, "", -1, x, y, angle, keepRoute=2)`` (SUMO's safety checks and lane
  changes off for the ego: speed mode 0, lane-change mode 0); every ``history_dt_s`` all vehicles
  are recorded into the history ring buffer; every ``replan_every_steps`` steps the planner runs on
  the scene of the vehicles within ``scene_radius_m``. Each step leaves a `StepRecord` (ego state,
  the vehicles within ``metric_radius_m``, SUMO's collisions of the ego, geometric overlaps, the
  ego's lane), each planner cycle a `CycleRecord` (what each prediction tier covered, query-head
  rows, agents in range no tier covered). Together: an `EpisodeTrace`.
- `measure` turns a trace into `EpisodeMetrics` with no SUMO: collision and its classification,
  minimum gap, nuPlan's time-to-collision and near-misses (`planner_demo.ttc`), progress, jerk, cycle
  times, accounting, and how stable the selected set was.

Collisions are SUMO's collision list entries that involve the ego plus a geometric overlap test of
the ego box against the others. The first one is classified (`classify_collision`) after nuPlan's
``no_ego_at_fault_collisions``: ego stopped (speed <= 0.05 m/s) -> not at fault; other stopped ->
at fault; other behind the ego (bearing from the ego's rear axle more than 150 deg off its heading)
-> not at fault; the ego's front bumper (a 0.2 m strip) touches the other -> at fault; otherwise a
lateral collision, at fault when the ego is in more than one lane (its box crosses its lane's edge,
or it is inside a junction, where SUMO's internal lanes overlap). The kind names what happened:
``ego_rear_ends`` (the other is ahead, same direction), ``rear_ended`` (the other is behind, same
direction: the ego was braking or stopped in front of it), ``side_junction`` (everything else).

Per step, `step_safety` gives nuPlan's TTC (`planner_demo.ttc.time_to_collision` of the agents in the
ego's path; 0 at a step with an at-fault collision, as nuPlan sets it; vehicles the ego collided
with leave the later steps) and whether the step is a near-miss (TTC below 0.5 s, or a gap below 1 m
to an agent in the path that the ego would be at fault with: `classify_collision` with the front
bumper reaching 1 m further). The episode's ``min_ttc_s`` is the smallest over its steps,
``near_miss`` whether any step was one. ``min_closing_ttc_s`` keeps the gap-over-closing-speed TTC of
every vehicle (any direction), the figure of the first study.

Selection stability (`selection_stability`): between consecutive planner cycles, a *change* is an
agent present in both cycles' scenes that entered or left the top tier; ``selection_changes_per_10s``
counts them per 10 s of cycles, ``selection_dwell_s_mean`` is the mean time an agent stays in the
top tier once it entered (a stay cut by the episode's end counts as it is).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.config import TrafficLightState
from cbp_prio.geometry import wrap_angle
from cbp_prio.scene import Scene
from cbp_prio.sources.sumo.networks import sumo_binary
from planner_demo import hard_suite  # noqa: F401 - registers the hard suite's families (run_episode by name)
from planner_demo.config import LoopConfig, PlannerConfig
from planner_demo.geometry import box_corners, box_distance, boxes_overlap
from planner_demo.lanes import LaneGraph, LanePath, project_on_polyline
from planner_demo.planner import PlannerRunTimeWrapper, PredictivePlanner
from planner_demo.predictions import PredictionProvider, make_provider, observed_others
from planner_demo.scenarios import (
    EGO_ROUTE,
    EGO_TYPE,
    BrakeAhead,
    CutIn,
    ScenarioFiles,
    ScriptedEvent,
    build_scenario,
)
from planner_demo.scene_builder import AgentSnapshot, HistoryBuffer, sumo_angle, sumo_heading
from planner_demo.state import EgoState, PlannedTrajectory, PlannerInput, PlannerOutput
from planner_demo.stateful import reset_provider
from planner_demo.ttc import (
    DEFAULT_NEAR_MISS,
    DEFAULT_TTC,
    NearMissConfig,
    TTCConfig,
    bearing_deg,
    in_path,
    rear_axle_xy,
    time_to_collision,
)

EGO_ID: Final = "ego"
_STOP_CHARS: Final = frozenset("rRyYu")
_GRAPHS: dict[Path, LaneGraph] = {}
STOPPED_SPEED_MPS: Final = 0.05
"""nuPlan's threshold below which a vehicle counts as stopped."""
BEHIND_ANGLE_DEG: Final = 150.0
"""nuPlan's ``is_agent_behind`` tolerance: bearing off the ego's heading beyond this = behind."""
FRONT_BUMPER_M: Final = 0.2
"""Depth of the strip at the ego's front that counts as its front bumper."""
SAME_DIRECTION_DEG: Final = 45.0
"""Headings closer than this count as driving the same way (collision kinds)."""
COLLISION_KINDS: Final = ("ego_rear_ends", "rear_ended", "side_junction")
SPEED_MODE_DEFAULT: Final = 31
"""SUMO's default speed mode (all checks on)."""
SPEED_MODE_MAX_DECEL: Final = 4
"""Its bit 2: regard the driver's maximum deceleration."""
LANE_CHANGE_MODE_DEFAULT: Final = 1621
"""SUMO's default lane-change mode."""
LANE_CHANGE_MODE_FORCED: Final = 1365
"""The default with bits 9-8 = 01: a TraCI lane change only avoids immediate collisions."""
NEIGHBOURS_RIGHT: Final = 1
"""``vehicle.getNeighbors`` mode bit 0: the lane to the right (0: to the left)."""
NEIGHBOURS_LEADERS: Final = 2
"""``vehicle.getNeighbors`` mode bit 1: leaders (0: followers)."""
EVENT_PREFIX: Final = "event_"
"""Prefix of the trace counters of started scripted events."""
METRICS_VERSION: Final = 2
"""`EpisodeMetrics.metrics_version` of new episodes: 2 = ``min_ttc_s`` is nuPlan's TTC, with the
near-miss and stability figures; 1 = a record of the first study (``min_ttc_s`` = gap over closing
speed, no near-miss figures), as `EpisodeMetrics.from_json` reads it back."""


@dataclass(frozen=True)
class EpisodeMetrics:
    """Figures of one episode.

    Attributes:
        scenario: scenario name.
        seed: episode seed.
        strategy: prediction strategy.
        budget: predicted agents at most (-1: all).
        collided: the ego collided (SUMO or geometric).
        sumo_collisions: SUMO collision entries involving the ego.
        overlap_steps: steps with a geometric overlap of the ego and another box.
        first_collision_s: time of the first collision after insertion (nan: none).
        min_distance_m: smallest box gap to any vehicle.
        min_ttc_s: smallest nuPlan time-to-collision over the steps (the module docstring; inf: none
            within the horizon). In a version-1 record: ``min_closing_ttc_s``.
        progress_m: distance along the route.
        route_completion: progress over the route length, in [0, 1].
        mean_abs_jerk_mps3: mean |jerk| of the ego.
        mean_speed_mps: mean ego speed.
        cycle_ms_p50: median planner cycle time.
        cycle_ms_p99: 99th percentile planner cycle time.
        cycles: planner cycles.
        fallbacks: cycles that used a fallback.
        fallback_reasons: count per reason.
        ipopt_failures: failed IPOPT solves.
        sim_time_s: simulated time with the ego.
        wall_time_s: wall time of the episode.
        agents_mean: mean number of agents in the scenes.
        predicted_mean: mean number of top-tier (conditionally predicted) agents.
        at_fault: the first collision was the ego's fault (nuPlan's convention; False without one).
        collision_kind: one of `COLLISION_KINDS`, or None without a collision.
        collision_type: nuPlan's collision type of the first collision, or None.
        unaccounted_agents: largest number, over the cycles, of agents within ``accounting_radius_m``
            of the ego that no prediction tier covered (must be 0).
        conditional_rows_mean: query-head rows spent on conditionals per cycle (P * N), mean.
        marginal_rows_mean: query-head rows whose marginals the cheap tier used per cycle, mean.
        select_rows_mean: query-head rows ``select`` computed per cycle (all its stages), mean.
        in_range_mean: agents within ``accounting_radius_m`` per cycle, mean.
        top_in_range_mean: of those, covered by the top (conditional) tier, mean.
        cheap_in_range_mean: of those, covered by the cheap tier, mean.
        min_closing_ttc_s: smallest gap over closing speed to any vehicle (inf: never closing).
        near_miss: some step was a near-miss (the module docstring); None in a version-1 record.
        near_miss_s: time of the first near-miss step (None: none).
        selection_changes_per_10s: top-tier entries and exits of agents present in consecutive cycles,
            per 10 s (None: fewer than two cycles).
        selection_dwell_s_mean: mean stay of an agent in the top tier [s] (None: nobody selected).
        prediction_ms_mean: the provider's time per cycle, mean [ms] (None: not measured).
        metrics_version: `METRICS_VERSION` of the code that measured the episode.
        events_fired: scripted events that started, per kind (``brake_ahead``, ``cut_in``, ``close_gap_left``,
            ``close_gap_right``).
    """

    scenario: str
    seed: int
    strategy: str
    budget: int
    collided: bool
    sumo_collisions: int
    overlap_steps: int
    first_collision_s: float
    min_distance_m: float
    min_ttc_s: float
    progress_m: float
    route_completion: float
    mean_abs_jerk_mps3: float
    mean_speed_mps: float
    cycle_ms_p50: float
    cycle_ms_p99: float
    cycles: int
    fallbacks: int
    fallback_reasons: dict[str, int] = field(default_factory=dict)
    ipopt_failures: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    agents_mean: float = 0.0
    predicted_mean: float = 0.0
    at_fault: bool = False
    collision_kind: str | None = None
    collision_type: str | None = None
    unaccounted_agents: int = 0
    conditional_rows_mean: float = 0.0
    marginal_rows_mean: float = 0.0
    in_range_mean: float = 0.0
    top_in_range_mean: float = 0.0
    cheap_in_range_mean: float = 0.0
    select_rows_mean: float = 0.0
    min_closing_ttc_s: float = float("inf")
    near_miss: bool | None = None
    near_miss_s: float | None = None
    selection_changes_per_10s: float | None = None
    selection_dwell_s_mean: float | None = None
    prediction_ms_mean: float | None = None
    metrics_version: int = METRICS_VERSION
    events_fired: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (non-finite floats become None).

        Returns:
            The dict.
        """
        out = asdict(self)
        for k, v in out.items():
            if isinstance(v, float) and not np.isfinite(v):
                out[k] = None
        return out

    @staticmethod
    def from_json(data: dict[str, Any]) -> EpisodeMetrics:
        """Inverse of `to_json` (None becomes inf for the minima, nan otherwise).

        A record without ``metrics_version`` is version 1 (the first study): its ``min_ttc_s`` was the
        gap over closing speed, so it is kept as is and also becomes ``min_closing_ttc_s``;
        ``near_miss`` stays None (not measured).

        Args:
            data: a dict written by `to_json`.

        Returns:
            The metrics.
        """
        m = dict(data)
        if "metrics_version" not in m:
            m["metrics_version"] = 1
            m["min_closing_ttc_s"] = m.get("min_ttc_s")
        minima = ("min_distance_m", "min_ttc_s", "min_closing_ttc_s")
        for key in ("first_collision_s", *minima, "cycle_ms_p50", "cycle_ms_p99"):
            if key in m and m[key] is None:
                m[key] = float("inf") if key in minima else float("nan")
        return EpisodeMetrics(**m)


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """What one planner cycle saw and chose (for the picture).

    Attributes:
        time_s: time since the ego's insertion.
        ego: the ego state.
        ego_size_lw: (2,) ego length and width.
        others: the other vehicles (snapshot without the ego).
        selected: SUMO ids of the top-tier (conditionally predicted) agents, best first.
        pred_probs: (N, K) predictions (for the chosen candidate).
        pred_means: (N, K, F, 2).
        candidates_xy: (P, F, 2).
        plan_xy: (F + 1, 2) the executed plan.
        fallback: fallback used ("" if none).
        lane_xy: (L, P, 2) lane pieces around the ego.
        scene_agents: agents in the scene besides the ego.
        label: label of the chosen candidate (or the fallback).
        cheap: SUMO ids of the cheap-tier agents (one prediction shared by all plans).
    """

    time_s: float
    ego: EgoState
    ego_size_lw: NDArrayFloat
    others: AgentSnapshot
    selected: tuple[str, ...]
    pred_probs: NDArrayFloat
    pred_means: NDArrayFloat
    candidates_xy: NDArrayFloat
    plan_xy: NDArrayFloat
    fallback: str
    lane_xy: NDArrayFloat
    scene_agents: int = 0
    label: str = ""
    cheap: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class StepRecord:
    """What one SUMO step left behind (after the step).

    Attributes:
        time_s: time since the ego's insertion.
        ego: the ego state.
        others: vehicles within the metric radius of the ego (the ego excluded).
        sumo_partners: SUMO ids the ego collided with in SUMO's collision list this step.
        overlap_ids: SUMO ids whose box overlaps the ego's box.
        ego_lane_id: SUMO lane the ego is mapped to ("" when unknown).
        ego_lateral_m: the ego's lateral offset from that lane's centre [m].
        lane_width_m: that lane's width [m] (nan when unknown).
        progress_m: arc length reached along the route so far [m].
    """

    time_s: float
    ego: EgoState
    others: AgentSnapshot
    sumo_partners: tuple[str, ...]
    overlap_ids: tuple[str, ...]
    ego_lane_id: str
    ego_lateral_m: float
    lane_width_m: float
    progress_m: float

    @property
    def collided(self) -> bool:
        """SUMO or the box test saw a collision of the ego this step."""
        return bool(self.sumo_partners or self.overlap_ids)


@dataclass(frozen=True)
class CycleRecord:
    """What one planner cycle predicted for whom.

    Attributes:
        time_s: time since the ego's insertion.
        scene_agents: agents in the scene besides the ego.
        top_agents: N, agents in the top (conditional) tier.
        cheap_agents: M, agents in the cheap tier.
        rows_conditional: query-head rows spent on conditionals.
        rows_marginal: query-head rows whose marginals the cheap tier used.
        in_range: vehicles within the accounting radius (SUMO's truth, the ego excluded).
        top_in_range: of those, covered by the top tier.
        cheap_in_range: of those, covered by the cheap tier.
        unaccounted: SUMO ids of vehicles in range that no tier covered.
        fallback: fallback used ("" if none).
        rows_select: query-head rows ``select`` computed in all.
        top_ids: scene ids of the top-tier agents, best first.
        scene_ids: scene ids of the agents observed now (the ego excluded).
        prediction_ms: the provider's time this cycle [ms] (nan: it did not run).
    """

    time_s: float
    scene_agents: int
    top_agents: int
    cheap_agents: int
    rows_conditional: int
    rows_marginal: int
    in_range: int
    top_in_range: int
    cheap_in_range: int
    unaccounted: tuple[str, ...]
    fallback: str
    rows_select: int = 0
    top_ids: tuple[int, ...] = ()
    scene_ids: tuple[int, ...] = ()
    prediction_ms: float = float("nan")


@dataclass(frozen=True, eq=False)
class EpisodeTrace:
    """Everything `simulate` recorded; `measure` needs nothing else.

    Attributes:
        scenario: scenario name.
        seed: episode seed.
        strategy: prediction strategy.
        budget: top-tier agents at most (None: all).
        dt_s: SUMO step [s].
        ego_size_lw: (2,) ego length and width [m].
        route_length_m: length of the ego's route path (nan when it could not be located).
        steps: one record per simulated step.
        cycles: one record per planner cycle.
        cycle_times_ms: wall time of every planner cycle.
        counters: the planner's counters (fallback reasons, IPOPT failures, ...).
        wall_time_s: wall time of the simulation.
        frames: one picture record per cycle when recording, else empty.
    """

    scenario: str
    seed: int
    strategy: str
    budget: int | None
    dt_s: float
    ego_size_lw: tuple[float, float]
    route_length_m: float
    steps: tuple[StepRecord, ...]
    cycles: tuple[CycleRecord, ...]
    cycle_times_ms: tuple[float, ...]
    counters: dict[str, int]
    wall_time_s: float
    frames: tuple[FrameRecord, ...] = ()


@dataclass(frozen=True, eq=False)
class EpisodeResult:
    """Metrics and (optionally) the recorded frames of one episode.

    Attributes:
        metrics: the figures.
        frames: one record per planner cycle when recording, else empty.
        cycle_times_ms: wall time of every planner cycle.
        cycle_rows: conditional query-head rows of every planner cycle.
        cycle_prediction_ms: the provider's time of every planner cycle [ms].
    """

    metrics: EpisodeMetrics
    frames: tuple[FrameRecord, ...] = ()
    cycle_times_ms: tuple[float, ...] = ()
    cycle_rows: tuple[int, ...] = ()
    cycle_prediction_ms: tuple[float, ...] = ()


def lane_graph(net_file: Path) -> LaneGraph:
    """The lane graph of a network, cached per process.

    Args:
        net_file: ``.net.xml``.

    Returns:
        The graph.
    """
    key = Path(net_file).resolve()
    if key not in _GRAPHS:
        _GRAPHS[key] = LaneGraph(key)
    return _GRAPHS[key]


def _snapshot(traci: Any, t: float, sizes: dict[str, tuple[float, float]], ego: EgoState | None) -> AgentSnapshot:
    ids = tuple(traci.vehicle.getIDList())
    n = len(ids)
    xy = np.zeros((n, 2))
    heading = np.zeros(n)
    vel = np.zeros((n, 2))
    size = np.zeros((n, 2))
    for i, vid in enumerate(ids):
        if vid not in sizes:
            sizes[vid] = (traci.vehicle.getLength(vid), traci.vehicle.getWidth(vid))
        length, width = sizes[vid]
        if vid == EGO_ID and ego is not None:
            h, v = ego.heading_rad, ego.speed_mps
            c = ego.xy
        else:
            fx, fy = traci.vehicle.getPosition(vid)
            h = sumo_heading(traci.vehicle.getAngle(vid))
            v = traci.vehicle.getSpeed(vid)
            c = np.array([fx, fy]) - 0.5 * length * np.array([math.cos(h), math.sin(h)])
        xy[i] = c
        heading[i] = h
        vel[i] = v * np.array([np.cos(h), np.sin(h)])
        size[i] = (length, width)
    return AgentSnapshot(time_s=t, ids=ids, xy=xy, heading=heading, velocity=vel, size_lw=size)


class _TrafficLights:
    """Traffic-light state per incoming lane (the controlled links are read once)."""

    def __init__(self, traci: Any) -> None:
        self.tls = list(traci.trafficlight.getIDList())
        self.links = {t: traci.trafficlight.getControlledLinks(t) for t in self.tls}

    def read(self, traci: Any) -> tuple[dict[str, int], frozenset[str]]:
        """Current states.

        Args:
            traci: the libsumo module.

        Returns:
            `TrafficLightState` per controlled incoming lane, and the lanes whose every link shows red
            or yellow (the ego must stop at their end).
        """
        chars: dict[str, set[str]] = {}
        for t in self.tls:
            state = traci.trafficlight.getRedYellowGreenState(t)
            for i, links in enumerate(self.links[t]):
                if i >= len(state):
                    break
                for link in links:
                    chars.setdefault(link[0], set()).add(state[i])
        lane_state: dict[str, int] = {}
        stop: set[str] = set()
        for lane, cs in chars.items():
            if cs & set("Gg"):
                lane_state[lane] = int(TrafficLightState.GREEN)
            elif cs & set("yY"):
                lane_state[lane] = int(TrafficLightState.YELLOW)
            else:
                lane_state[lane] = int(TrafficLightState.RED)
            if cs <= _STOP_CHARS:
                stop.add(lane)
        return lane_state, frozenset(stop)


@dataclass(frozen=True)
class CollisionClass:
    """A classified collision.

    Attributes:
        kind: one of `COLLISION_KINDS`.
        nuplan_type: nuPlan's collision type (``STOPPED_EGO``, ``STOPPED_TRACK``, ``ACTIVE_REAR``,
            ``ACTIVE_FRONT``, ``ACTIVE_LATERAL``).
        at_fault: the ego is at fault under nuPlan's convention.
    """

    kind: str
    nuplan_type: str
    at_fault: bool


def classify_collision(
    ego: EgoState,
    ego_size_lw: tuple[float, float],
    other_xy: NDArrayFloat,
    other_heading_rad: float,
    other_speed_mps: float,
    other_size_lw: NDArrayFloat,
    ego_in_multiple_lanes: bool,
    front_reach_m: float = 0.0,
) -> CollisionClass:
    """Kind and fault of a collision of the ego with one vehicle (the module docstring's rules).

    Args:
        ego: the ego at the collision.
        ego_size_lw: ego length and width [m].
        other_xy: (2,) the other vehicle's centre [m].
        other_heading_rad: its heading [rad].
        other_speed_mps: its speed [m/s].
        other_size_lw: (2,) its length and width [m].
        ego_in_multiple_lanes: the ego straddles lanes or is inside a junction.
        front_reach_m: the front-bumper strip reaches this much further ahead of the ego [m] (0 for a
            collision; the near-miss gap for "would be at fault" at a distance).

    Returns:
        The classification.
    """
    length, width = ego_size_lw
    fwd = np.array([math.cos(ego.heading_rad), math.sin(ego.heading_rad)])
    other = np.asarray(other_xy, dtype=np.float64).reshape(1, 2)
    centre_bearing = float(bearing_deg(ego.xy, ego.heading_rad, other)[0])
    same_way = abs(math.degrees(wrap_angle(other_heading_rad - ego.heading_rad))) < SAME_DIRECTION_DEG
    if same_way and centre_bearing > 90.0:
        kind = "rear_ended"
    elif same_way and centre_bearing < 60.0:
        kind = "ego_rear_ends"
    else:
        kind = "side_junction"
    axle_bearing = float(bearing_deg(rear_axle_xy(ego.xy, ego.heading_rad, length), ego.heading_rad, other)[0])
    other_box = box_corners(other, np.array([other_heading_rad]),
                            np.array([other_size_lw[0]]), np.array([other_size_lw[1]]))
    depth = FRONT_BUMPER_M + max(0.0, front_reach_m)
    bumper = box_corners((ego.xy + (0.5 * length - FRONT_BUMPER_M + 0.5 * depth) * fwd)[None],
                         np.array([ego.heading_rad]), np.array([depth]), np.array([width]))[0]
    if ego.speed_mps <= STOPPED_SPEED_MPS:
        return CollisionClass(kind, "STOPPED_EGO", False)
    if other_speed_mps <= STOPPED_SPEED_MPS:
        return CollisionClass(kind, "STOPPED_TRACK", True)
    if axle_bearing > BEHIND_ANGLE_DEG:
        return CollisionClass(kind, "ACTIVE_REAR", False)
    if bool(boxes_overlap(bumper, other_box)[0]):
        return CollisionClass(kind, "ACTIVE_FRONT", True)
    return CollisionClass(kind, "ACTIVE_LATERAL", bool(ego_in_multiple_lanes))


def in_multiple_lanes(step: StepRecord, ego_width_m: float) -> bool:
    """Whether the ego straddles lanes (its box crosses its lane's edge) or is inside a junction.

    Args:
        step: the step.
        ego_width_m: ego width [m].

    Returns:
        True when nuPlan would see the ego in more than one lane (unknown lane: True).
    """
    if not step.ego_lane_id or step.ego_lane_id.startswith(":") or not math.isfinite(step.lane_width_m):
        return True
    return bool(abs(step.ego_lateral_m) + 0.5 * ego_width_m > 0.5 * step.lane_width_m)


def gap_and_ttc(ego: EgoState, ego_size_lw: tuple[float, float], others: AgentSnapshot) -> tuple[float, float]:
    """Smallest box gap and time-to-collision of the ego to the given vehicles.

    Args:
        ego: the ego.
        ego_size_lw: ego length and width [m].
        others: the vehicles.

    Returns:
        Gap [m] (inf without vehicles) and TTC [s] (gap over closing speed; inf when none closes in).
    """
    if not others.ids:
        return float("inf"), float("inf")
    length, width = ego_size_lw
    ego_box = box_corners(ego.xy[None], np.array([ego.heading_rad]), np.array([length]), np.array([width]))[0]
    boxes = box_corners(others.xy, others.heading, others.size_lw[:, 0], others.size_lw[:, 1])
    gap = box_distance(ego_box, boxes)
    rel_p = others.xy - ego.xy
    rel_v = others.velocity - ego.speed_mps * np.array([math.cos(ego.heading_rad), math.sin(ego.heading_rad)])
    closing = -(rel_p * rel_v).sum(1) / np.maximum(np.linalg.norm(rel_p, axis=1), 1e-6)
    ttc = np.where(closing > 0.1, gap / np.maximum(closing, 1e-6), np.inf)
    return float(gap.min()), float(ttc.min())


@dataclass(frozen=True)
class StepSafety:
    """nuPlan's TTC and the near-miss test at one step (the module docstring).

    Attributes:
        ttc_s: smallest TTC of the agents in the ego's path (0 at an at-fault collision; inf: none).
        near_miss: the step is a near-miss.
        partner: SUMO id of the agent that made it one ("" when it is none).
    """

    ttc_s: float
    near_miss: bool
    partner: str = ""


def step_safety(
    step: StepRecord, ego_size_lw: tuple[float, float], excluded: frozenset[str] = frozenset(),
    at_fault_collision: bool = False, ttc_cfg: TTCConfig = DEFAULT_TTC, near: NearMissConfig = DEFAULT_NEAR_MISS,
) -> StepSafety:
    """TTC and near-miss of one step.

    Args:
        step: the step.
        ego_size_lw: ego length and width [m].
        excluded: SUMO ids left out (vehicles the ego collided with at an earlier step).
        at_fault_collision: the ego is in an at-fault collision at this step (TTC 0, a near-miss).
        ttc_cfg: TTC settings.
        near: near-miss thresholds.

    Returns:
        The step's figures.
    """
    if at_fault_collision:
        partner = (step.overlap_ids or step.sumo_partners or ("",))[0]
        return StepSafety(0.0, True, partner)
    others = step.others
    rows = [i for i, vid in enumerate(others.ids) if vid not in excluded]
    if not rows:
        return StepSafety(float("inf"), False)
    ego = step.ego
    length, width = ego_size_lw
    xy, heading, size = others.xy[rows], others.heading[rows], others.size_lw[rows]
    speed = np.linalg.norm(others.velocity[rows], axis=1)
    between = in_multiple_lanes(step, width)
    cand = in_path(ego.xy, ego.heading_rad, length, xy, between, ttc_cfg)
    ttc = time_to_collision(ego.xy, ego.heading_rad, ego.speed_mps, ego_size_lw, xy, heading, speed, size, cand,
                            ttc_cfg)
    best = int(np.argmin(ttc))
    if ttc[best] < near.ttc_s:
        return StepSafety(float(ttc[best]), True, others.ids[rows[best]])
    ego_box = box_corners(ego.xy[None], np.array([ego.heading_rad]), np.array([length]), np.array([width]))[0]
    gap = box_distance(ego_box, box_corners(xy, heading, size[:, 0], size[:, 1]))
    for j in np.flatnonzero(cand & (gap < near.gap_m))[np.argsort(gap[cand & (gap < near.gap_m)], kind="stable")]:
        cls = classify_collision(ego, ego_size_lw, xy[j], float(heading[j]), float(speed[j]), size[j], between,
                                 front_reach_m=near.gap_m)
        if cls.at_fault:
            return StepSafety(float(ttc[best]), True, others.ids[rows[j]])
    return StepSafety(float(ttc[best]), False)


def selection_stability(cycles: Sequence[CycleRecord]) -> tuple[float | None, float | None]:
    """Top-tier changes per 10 s and the mean stay in the top tier (the module docstring).

    Args:
        cycles: the planner cycles, in time order.

    Returns:
        Changes per 10 s and the mean dwell [s]; None with fewer than two cycles (or no time between
        them), the dwell None when nobody was selected.
    """
    if len(cycles) < 2:
        return None, None
    changes = 0
    for prev, cur in zip(cycles[:-1], cycles[1:], strict=True):
        both = set(prev.scene_ids) & set(cur.scene_ids)
        changes += len((set(prev.top_ids) ^ set(cur.top_ids)) & both)
    span_s = cycles[-1].time_s - cycles[0].time_s
    if span_s <= 0:
        return None, None
    per_10s = 10.0 * changes / span_s
    period_s = float(np.median(np.diff([c.time_s for c in cycles])))
    stays: list[int] = []
    run: dict[int, int] = {}
    for cur in cycles:
        now = set(cur.top_ids)
        stays += [n for i, n in run.items() if i not in now]
        run = {i: run.get(i, 0) + 1 for i in cur.top_ids}
    stays += list(run.values())
    return per_10s, (period_s * float(np.mean(stays)) if stays else None)


def account_cycle(
    snapshot: AgentSnapshot, ego_xy: NDArrayFloat, radius_m: float, scene: Scene, out: PlannerOutput
) -> tuple[int, int, int, tuple[str, ...]]:
    """Which vehicles near the ego each prediction tier covered in one cycle.

    Args:
        snapshot: SUMO's vehicles at the scene's current time (the ego included, as ``EGO_ID``).
        ego_xy: (2,) ego position [m].
        radius_m: the accounting radius.
        scene: the scene the planner saw (maps its integer ids to SUMO ids via ``id_names``).
        out: the planner's output.

    Returns:
        Vehicles in range, of those covered by the top tier, by the cheap tier, and the SUMO ids of
        the ones no tier covered.
    """
    names = scene.id_names if scene.id_names is not None else scene.ids.astype(str)
    name_of = {int(i): str(n) for i, n in zip(scene.ids, names, strict=True)}
    top = {name_of.get(int(i), "") for i in out.predictions.top.ids}
    cheap = {name_of.get(int(i), "") for i in out.predictions.cheap.ids}
    d = np.linalg.norm(snapshot.xy - np.asarray(ego_xy, dtype=np.float64), axis=1) if snapshot.ids else np.zeros(0)
    near = [vid for vid, dist in zip(snapshot.ids, d, strict=True) if vid != EGO_ID and dist <= radius_m]
    missing = tuple(v for v in near if v not in top and v not in cheap)
    return len(near), sum(v in top for v in near), sum(v in cheap for v in near), missing


def _percentile(x: Sequence[float], q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def _mean(x: Sequence[float]) -> float:
    return float(np.mean(x)) if len(x) else 0.0


def _classify_step(step: StepRecord, ego_size_lw: tuple[float, float]) -> CollisionClass:
    """The classification of a collided step's collision (its first partner)."""
    partner = (step.overlap_ids or step.sumo_partners)[0]
    if partner not in step.others.ids:  # never seen in practice: SUMO partners are adjacent
        return CollisionClass("side_junction", "UNKNOWN", True)
    i = step.others.ids.index(partner)
    return classify_collision(
        step.ego, ego_size_lw, step.others.xy[i], float(step.others.heading[i]),
        float(np.linalg.norm(step.others.velocity[i])), step.others.size_lw[i],
        in_multiple_lanes(step, ego_size_lw[1]),
    )


def episode_safety(
    trace: EpisodeTrace, ttc_cfg: TTCConfig = DEFAULT_TTC, near: NearMissConfig = DEFAULT_NEAR_MISS
) -> tuple[list[StepSafety], CollisionClass | None, float]:
    """`step_safety` of every step, the first collision's classification and its time.

    Args:
        trace: from `simulate`.
        ttc_cfg: TTC settings.
        near: near-miss thresholds.

    Returns:
        One `StepSafety` per step, the first collision's class (None without one) and its time (nan).
    """
    out: list[StepSafety] = []
    excluded: set[str] = set()
    first: CollisionClass | None = None
    first_s = float("nan")
    for step in trace.steps:
        cls = _classify_step(step, trace.ego_size_lw) if step.collided else None
        if cls is not None and first is None:
            first, first_s = cls, step.time_s
        out.append(step_safety(step, trace.ego_size_lw, frozenset(excluded), cls is not None and cls.at_fault,
                               ttc_cfg, near))
        excluded.update(step.overlap_ids, step.sumo_partners)
    return out, first, first_s


def measure(trace: EpisodeTrace) -> EpisodeMetrics:
    """The figures of a simulated episode (no SUMO needed).

    Args:
        trace: from `simulate`.

    Returns:
        The metrics.
    """
    gaps = [gap_and_ttc(s.ego, trace.ego_size_lw, s.others) for s in trace.steps]
    safety, cls, first_s = episode_safety(trace)
    near_s = next((st.time_s for st, sf in zip(trace.steps, safety, strict=True) if sf.near_miss), None)
    pred_ms = [c.prediction_ms for c in trace.cycles if math.isfinite(c.prediction_ms)]
    changes_10s, dwell_s = selection_stability(trace.cycles)
    accels = np.array([s.ego.accel_mps2 for s in trace.steps])
    jerk = np.abs(np.diff(accels)) / trace.dt_s if accels.size > 1 else np.zeros(1)
    progress = trace.steps[-1].progress_m if trace.steps else 0.0
    route_len = trace.route_length_m
    reasons = {k[len("fallback_reason_"):]: int(v) for k, v in trace.counters.items()
               if k.startswith("fallback_reason_")}
    cyc = trace.cycles
    times = trace.cycle_times_ms
    return EpisodeMetrics(
        scenario=trace.scenario,
        seed=trace.seed,
        strategy=trace.strategy,
        budget=-1 if trace.budget is None else int(trace.budget),
        collided=any(s.collided for s in trace.steps),
        sumo_collisions=sum(len(s.sumo_partners) for s in trace.steps),
        overlap_steps=sum(bool(s.overlap_ids) for s in trace.steps),
        first_collision_s=first_s,
        min_distance_m=min((g for g, _ in gaps), default=float("inf")),
        min_ttc_s=min((sf.ttc_s for sf in safety), default=float("inf")),
        progress_m=float(progress),
        route_completion=float(min(1.0, progress / route_len)) if math.isfinite(route_len) and route_len > 0 else 0.0,
        mean_abs_jerk_mps3=float(jerk.mean()),
        mean_speed_mps=_mean([s.ego.speed_mps for s in trace.steps]),
        cycle_ms_p50=_percentile(times, 50),
        cycle_ms_p99=_percentile(times, 99),
        cycles=len(times),
        fallbacks=int(sum(reasons.values())),
        fallback_reasons=reasons,
        ipopt_failures=int(trace.counters.get("ipopt_failed", 0)),
        sim_time_s=float(trace.steps[-1].time_s) if trace.steps else 0.0,
        wall_time_s=trace.wall_time_s,
        agents_mean=_mean([c.scene_agents for c in cyc]),
        predicted_mean=_mean([c.top_agents for c in cyc]),
        at_fault=bool(cls is not None and cls.at_fault),
        collision_kind=None if cls is None else cls.kind,
        collision_type=None if cls is None else cls.nuplan_type,
        unaccounted_agents=max((len(c.unaccounted) for c in cyc), default=0),
        conditional_rows_mean=_mean([c.rows_conditional for c in cyc]),
        marginal_rows_mean=_mean([c.rows_marginal for c in cyc]),
        in_range_mean=_mean([c.in_range for c in cyc]),
        top_in_range_mean=_mean([c.top_in_range for c in cyc]),
        cheap_in_range_mean=_mean([c.cheap_in_range for c in cyc]),
        select_rows_mean=_mean([c.rows_select for c in cyc]),
        min_closing_ttc_s=min((t for _, t in gaps), default=float("inf")),
        near_miss=any(sf.near_miss for sf in safety),
        near_miss_s=near_s,
        selection_changes_per_10s=changes_10s,
        selection_dwell_s_mean=dwell_s,
        prediction_ms_mean=_mean(pred_ms) if pred_ms else None,
        events_fired={k[len(EVENT_PREFIX):]: int(v) for k, v in trace.counters.items() if k.startswith(EVENT_PREFIX)},
    )


def _sumo_command(files: ScenarioFiles, seed: int, lc: LoopConfig) -> list[str]:
    return [
        sumo_binary("sumo"), "-n", str(files.net_file),
        "-r", ",".join(str(p) for p in files.route_files),
        "-a", ",".join(str(p) for p in files.additional_files),
        "--step-length", f"{lc.sim_step_s}", "--seed", str(seed % (2**31 - 1)),
        "--collision.action", "warn", "--collision.check-junctions", "true",
        "--collision.mingap-factor", "0", "--no-step-log", "true", "--no-warnings", "true",
        "--time-to-teleport", "-1", "--ignore-route-errors", "true", "--xml-validation", "never",
    ]


def run_episode(
    scenario: str | ScenarioFiles,
    seed: int,
    strategy: str,
    budget: int | None,
    workdir: Path,
    loop_cfg: LoopConfig | None = None,
    planner_cfg: PlannerConfig | None = None,
    record: bool = False,
    provider: PredictionProvider | None = None,
) -> EpisodeResult:
    """Run one closed-loop episode: `simulate` in SUMO, then `measure`.

    Args:
        scenario: scenario name (built with ``seed``) or prebuilt files.
        seed: episode seed (scenario, SUMO ``--seed``).
        strategy: prediction strategy (a key of ``planner_demo.predictions.PROVIDERS``).
        budget: top-tier agents at most (None: all).
        workdir: folder for the scenario files.
        loop_cfg: loop settings.
        planner_cfg: planner settings.
        record: keep a `FrameRecord` per planner cycle.
        provider: a prebuilt provider (else ``make_provider(strategy)``).

    Returns:
        The episode's metrics (and frames).
    """
    import libsumo as traci

    lc = loop_cfg or LoopConfig()
    files = scenario if isinstance(scenario, ScenarioFiles) else build_scenario(scenario, seed, Path(workdir))
    graph = lane_graph(files.net_file)
    planner = PredictivePlanner(graph, provider or make_provider(strategy), planner_cfg or PlannerConfig())
    reset_provider(planner.provider)  # a stateful selection starts afresh every episode
    with contextlib.suppress(Exception):  # a previous run left one open
        traci.close()
    traci.start(_sumo_command(files, seed, lc))
    try:
        trace = simulate(traci, files, strategy, budget, lc, planner, record)
    finally:
        traci.close()
    return EpisodeResult(metrics=measure(trace), frames=trace.frames, cycle_times_ms=trace.cycle_times_ms,
                         cycle_rows=tuple(c.rows_conditional for c in trace.cycles),
                         cycle_prediction_ms=tuple(c.prediction_ms for c in trace.cycles))


def _insert_ego(traci: Any, files: ScenarioFiles, lc: LoopConfig) -> tuple[EgoState, tuple[float, float]]:
    """Warm the network up, insert the ego and hand it to the planner; its state and size."""
    warmup_s = lc.warmup_s if files.warmup_s is None else files.warmup_s
    for _ in range(int(round(warmup_s / lc.sim_step_s))):
        traci.simulationStep()
    first_lane = traci.edge.getLaneNumber(files.ego_route[0]) if files.ego_route else 1
    traci.vehicle.add(
        EGO_ID, EGO_ROUTE, typeID=EGO_TYPE, depart="now",
        departLane=str(min(files.ego_depart_lane, first_lane - 1)),
        departPos=f"{files.ego_depart_pos_m:.1f}", departSpeed=f"{lc.ego_start_speed_mps:.1f}",
    )
    for _ in range(100):
        traci.simulationStep()
        if EGO_ID in traci.vehicle.getIDList():
            break
    else:
        raise RuntimeError(f"{files.name} seed {files.seed}: the ego could not be inserted")
    traci.vehicle.setSpeedMode(EGO_ID, 0)
    traci.vehicle.setLaneChangeMode(EGO_ID, 0)
    length, width = traci.vehicle.getLength(EGO_ID), traci.vehicle.getWidth(EGO_ID)
    fx, fy = traci.vehicle.getPosition(EGO_ID)
    h = sumo_heading(traci.vehicle.getAngle(EGO_ID))
    c = np.array([fx, fy]) - 0.5 * length * np.array([math.cos(h), math.sin(h)])
    return EgoState(float(c[0]), float(c[1]), h, float(traci.vehicle.getSpeed(EGO_ID))), (length, width)


class _RouteProgress:
    """Arc length reached along the ego's route path (monotone; projected on a window around it)."""

    def __init__(self, path: LanePath | None) -> None:
        self.path = path
        self.s_m = 0.0

    @property
    def length_m(self) -> float:
        return self.path.length_m if self.path is not None else float("nan")

    def update(self, xy: NDArrayFloat) -> float:
        if self.path is not None:
            lo = max(int(np.searchsorted(self.path.arc_m, self.s_m - 20.0)) - 1, 0)
            hi = int(np.searchsorted(self.path.arc_m, self.s_m + 60.0)) + 2
            if self.path.xy[lo:hi].shape[0] >= 2:
                s_now, _ = project_on_polyline(self.path.xy[lo:hi], self.path.arc_m[lo:hi], xy)
                self.s_m = max(self.s_m, s_now)
        return self.s_m

    def done(self) -> bool:
        return self.path is not None and self.s_m >= self.path.length_m - 2.0


class _EventRun:
    """One scripted event at run time: who it controls, until when (`planner_demo.scenarios`)."""

    def __init__(self, event: ScriptedEvent) -> None:
        self.event = event
        self.vid: str | None = None
        self.until_s = 0.0

    def _pick(self, traci: Any) -> str | None:
        ev = self.event
        if isinstance(ev, BrakeAhead):
            vid = EGO_ID
            for _ in range(ev.rank):
                leader = traci.vehicle.getLeader(vid, ev.look_m)
                if not (leader and leader[0]):
                    return None
                vid = leader[0]
            return str(vid)
        # getNeighbors' mode: bit 0 the side (0 left, 1 right), bit 1 the direction (0 followers, 1 leaders)
        if isinstance(ev, CutIn):
            near = [n for mode in (NEIGHBOURS_LEADERS, NEIGHBOURS_LEADERS | NEIGHBOURS_RIGHT)
                    for n in traci.vehicle.getNeighbors(EGO_ID, mode)]
            ok = [(float(d), str(v)) for v, d in near if ev.min_gap_m <= d <= ev.max_gap_m]
        else:
            near = list(traci.vehicle.getNeighbors(EGO_ID, NEIGHBOURS_RIGHT if ev.side == "right" else 0))
            ok = [(float(d), str(v)) for v, d in near if 0.0 <= d <= ev.max_gap_m]
        return min(ok)[1] if ok else None

    def update(self, traci: Any, t_s: float, fired: Counter[str]) -> None:
        """Start the event when it is due and its vehicle exists, release the vehicle when it is over.

        Args:
            traci: the libsumo module.
            t_s: time since the ego's insertion [s].
            fired: started events per kind (``brake_ahead``, ``cut_in``, ``close_gap_left``,
                ``close_gap_right``), updated.
        """
        ev = self.event
        if self.vid is None:
            window = getattr(ev, "window_s", float("inf"))
            if not ev.at_s <= t_s <= ev.at_s + window:
                return
            vid = self._pick(traci)
            if vid is None:
                return
            self.vid, self.until_s = vid, t_s + ev.hold_s
            ego_speed = float(traci.vehicle.getSpeed(EGO_ID))
            if isinstance(ev, BrakeAhead):
                if ev.hard:
                    traci.vehicle.setSpeedMode(vid, SPEED_MODE_DEFAULT & ~SPEED_MODE_MAX_DECEL)
                traci.vehicle.slowDown(vid, ev.speed_mps, ev.slow_down_s)
                fired["brake_ahead"] += 1
            elif isinstance(ev, CutIn):
                traci.vehicle.setLaneChangeMode(vid, LANE_CHANGE_MODE_FORCED)
                traci.vehicle.changeLane(vid, int(traci.vehicle.getLaneIndex(EGO_ID)), ev.hold_s)
                traci.vehicle.setSpeed(vid, max(0.0, ego_speed - ev.speed_delta_mps))
                fired["cut_in"] += 1
            else:
                traci.vehicle.setSpeed(vid, ego_speed + ev.speed_delta_mps)
                fired[f"close_gap_{ev.side}"] += 1
        elif t_s >= self.until_s and self.vid in traci.vehicle.getIDList():
            traci.vehicle.setSpeed(self.vid, -1)
            if isinstance(ev, BrakeAhead) and ev.hard:
                traci.vehicle.setSpeedMode(self.vid, SPEED_MODE_DEFAULT)
            if isinstance(ev, CutIn):
                traci.vehicle.setLaneChangeMode(self.vid, LANE_CHANGE_MODE_DEFAULT)
            self.until_s = float("inf")


def _advance(plan: PlannedTrajectory, t_plan_s: float, ego: EgoState, dt_s: float, t_s: float) -> EgoState:
    """The ego state ``t_plan_s`` into its plan (curvature from the heading change over one step)."""
    x, y, hd, v, a = plan.state_at(t_plan_s)
    dh = wrap_angle(hd - ego.heading_rad)
    kappa = dh / max(v * dt_s, 1e-3) if v > 0.5 else 0.0
    return EgoState(x, y, wrap_angle(hd), max(v, 0.0), a, float(kappa), t_s)


def _observe(
    traci: Any, t_s: float, ego: EgoState, sizes: dict[str, tuple[float, float]], lc: LoopConfig,
    progress: _RouteProgress,
) -> StepRecord:
    """The step's record: SUMO's collisions of the ego, the vehicles near it, overlaps, its lane."""
    partners = tuple(
        col.victim if col.collider == EGO_ID else col.collider
        for col in traci.simulation.getCollisions() if EGO_ID in (col.collider, col.victim)
    )
    snap = _snapshot(traci, t_s, sizes, ego)
    keep = [i for i, vid in enumerate(snap.ids)
            if vid != EGO_ID and float(np.linalg.norm(snap.xy[i] - ego.xy)) < lc.metric_radius_m]
    others = AgentSnapshot(time_s=t_s, ids=tuple(snap.ids[i] for i in keep), xy=snap.xy[keep],
                           heading=snap.heading[keep], velocity=snap.velocity[keep], size_lw=snap.size_lw[keep])
    overlap: tuple[str, ...] = ()
    if others.ids:
        length, width = sizes[EGO_ID]
        ego_box = box_corners(ego.xy[None], np.array([ego.heading_rad]), np.array([length]), np.array([width]))[0]
        boxes = box_corners(others.xy, others.heading, others.size_lw[:, 0], others.size_lw[:, 1])
        overlap = tuple(v for v, hit in zip(others.ids, boxes_overlap(ego_box, boxes), strict=True) if hit)
    lane = str(traci.vehicle.getLaneID(EGO_ID))
    lateral = float(traci.vehicle.getLateralLanePosition(EGO_ID)) if lane else float("nan")
    width_m = float(traci.lane.getWidth(lane)) if lane else float("nan")
    return StepRecord(time_s=t_s, ego=ego, others=others, sumo_partners=partners, overlap_ids=overlap,
                      ego_lane_id=lane, ego_lateral_m=lateral, lane_width_m=width_m,
                      progress_m=progress.update(ego.xy))


def simulate(
    traci: Any,
    files: ScenarioFiles,
    strategy: str,
    budget: int | None,
    lc: LoopConfig,
    planner: PredictivePlanner,
    record: bool = False,
) -> EpisodeTrace:
    """Run the loop of the module docstring in a started SUMO and record it.

    Args:
        traci: the libsumo module, with SUMO started on ``files``.
        files: the scenario.
        strategy: the prediction strategy's name (recorded).
        budget: top-tier agents at most (None: all).
        lc: loop settings.
        planner: the planner.
        record: keep a `FrameRecord` per planner cycle.

    Returns:
        The trace.
    """
    wall0 = time.perf_counter()
    timed = PlannerRunTimeWrapper(planner)
    dt = lc.sim_step_s
    ego, size = _insert_ego(traci, files, lc)
    lights = _TrafficLights(traci)
    buffer = HistoryBuffer(lc.history_steps, lc.history_dt_s)
    buffer.int_id(EGO_ID)
    sizes: dict[str, tuple[float, float]] = {EGO_ID: size}
    graph = planner.graph
    start_lane = graph.locate(ego.xy, ego.heading_rad, files.ego_route)
    route_len_guess = sum(traci.lane.getLength(f"{e}_0") for e in files.ego_route) + 50.0
    progress = _RouteProgress(
        graph.path_ahead(start_lane, ego.xy, files.ego_route, route_len_guess) if start_lane else None)
    events = [_EventRun(e) for e in files.all_events]
    fired: Counter[str] = Counter()
    record_every = max(1, int(round(lc.history_dt_s / dt)))
    plan: PlannedTrajectory | None = None
    plan_t0 = 0.0
    steps: list[StepRecord] = []
    cycles: list[CycleRecord] = []
    frames: list[FrameRecord] = []
    for k in range(int(round(lc.duration_s / dt))):
        t_rel = k * dt
        if k % record_every == 0:
            buffer.push(_snapshot(traci, t_rel, sizes, ego))
        if k % lc.replan_every_steps == 0 or plan is None:
            lane_tl, stop_lanes = lights.read(traci)
            scene, _ = buffer.build_scene(EGO_ID, lc.scene_radius_m, graph.network_map, lc.lane_radius_m, lane_tl)
            out: PlannerOutput = timed.compute_planner_trajectory(
                PlannerInput(ego=ego, scene=scene, route_edges=files.ego_route, budget=budget,
                             stop_lane_ids=stop_lanes, iteration=len(timed.runtimes_ms))
            )
            plan, plan_t0 = out.trajectory, t_rel
            cycles.append(_cycle_record(t_rel, buffer.latest, ego, lc, scene, out))
            if record:
                frames.append(_frame(t_rel, ego, size, buffer, scene, out))
        for ev in events:
            ev.update(traci, t_rel, fired)
        ego = _advance(plan, t_rel + dt - plan_t0, ego, dt, t_rel + dt)
        front = ego.xy + 0.5 * size[0] * np.array([math.cos(ego.heading_rad), math.sin(ego.heading_rad)])
        traci.vehicle.moveToXY(
            EGO_ID, "", -1, float(front[0]), float(front[1]), sumo_angle(ego.heading_rad), keepRoute=2
        )
        traci.vehicle.setSpeed(EGO_ID, ego.speed_mps)
        traci.simulationStep()
        if EGO_ID not in traci.vehicle.getIDList():
            break
        steps.append(_observe(traci, t_rel + dt, ego, sizes, lc, progress))
        if (steps[-1].collided and lc.end_on_collision) or progress.done():
            break
    return EpisodeTrace(
        scenario=files.name, seed=files.seed, strategy=strategy, budget=budget, dt_s=dt, ego_size_lw=size,
        route_length_m=progress.length_m, steps=tuple(steps), cycles=tuple(cycles),
        cycle_times_ms=tuple(timed.runtimes_ms),
        counters={**planner.counters, **{f"{EVENT_PREFIX}{k}": v for k, v in fired.items()}},
        wall_time_s=float(time.perf_counter() - wall0), frames=tuple(frames),
    )


def _cycle_record(
    t_s: float, snapshot: AgentSnapshot, ego: EgoState, lc: LoopConfig, scene: Scene, out: PlannerOutput
) -> CycleRecord:
    in_range, top_in, cheap_in, missing = account_cycle(snapshot, ego.xy, lc.accounting_radius_m, scene, out)
    preds = out.predictions
    return CycleRecord(
        time_s=t_s, scene_agents=int(scene.num_agents - 1), top_agents=preds.top.num_agents,
        cheap_agents=preds.cheap.num_agents, rows_conditional=preds.rows_conditional,
        rows_marginal=preds.rows_marginal, in_range=in_range, top_in_range=top_in, cheap_in_range=cheap_in,
        unaccounted=missing, fallback=out.fallback, rows_select=preds.rows_select,
        top_ids=tuple(int(i) for i in preds.top.ids),
        scene_ids=tuple(int(i) for i in scene.ids[observed_others(scene)]),
        prediction_ms=float(out.timings_ms.get("predict", float("nan"))),
    )


def _frame(
    t: float, ego: EgoState, size: tuple[float, float], buffer: HistoryBuffer, scene: Scene, out: PlannerOutput
) -> FrameRecord:
    snap = buffer.latest
    keep = [i for i, vid in enumerate(snap.ids) if vid != EGO_ID]
    others = AgentSnapshot(
        time_s=snap.time_s, ids=tuple(snap.ids[i] for i in keep), xy=snap.xy[keep], heading=snap.heading[keep],
        velocity=snap.velocity[keep], size_lw=snap.size_lw[keep],
    )
    names = {v: k for k, v in buffer.int_ids.items()}
    probs, means, _ = out.predictions.top.for_plan(max(out.chosen, 0))
    return FrameRecord(
        time_s=t, ego=ego, ego_size_lw=np.array(size), others=others,
        selected=tuple(names.get(int(i), str(i)) for i in out.predictions.top.ids),
        pred_probs=probs, pred_means=means, candidates_xy=out.candidates_xy, plan_xy=out.trajectory.xy,
        fallback=out.fallback, lane_xy=np.asarray(scene.lane_xy), scene_agents=int(scene.num_agents - 1),
        label=out.candidate_labels[out.chosen] if out.chosen >= 0 else out.fallback,
        cheap=tuple(names.get(int(i), str(i)) for i in out.predictions.cheap.ids),
    )
