"""The closed loop: one SUMO process (libsumo), the ego driven by the planner, SUMO drivers around it.

Per SUMO step (``sim_step_s`` = 0.1 s): the ego is placed on its current plan with
``vehicle.moveToXY(ego, "", -1, x, y, angle, keepRoute=2)`` (SUMO's safety checks and lane changes
off for the ego: speed mode 0, lane-change mode 0); every ``history_dt_s`` all vehicles are
recorded into the history ring buffer; every ``replan_every_steps`` steps the planner runs on the
scene of the vehicles within ``scene_radius_m``. Collisions are SUMO's collision list entries that
involve the ego plus a geometric overlap test of the ego box against the others.

Metrics of an episode (`EpisodeMetrics`): collision, minimum gap distance and time-to-collision
to any vehicle, progress along the route and route completion, mean absolute jerk, planner cycle
time p50/p99, fallback and IPOPT-failure counts.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.config import TrafficLightState
from cbp_prio.sources.sumo.networks import sumo_binary
from planner_demo.config import LoopConfig, PlannerConfig
from planner_demo.geometry import box_corners, box_distance, boxes_overlap
from planner_demo.lanes import LaneGraph, project_on_polyline
from planner_demo.planner import PlannerRunTimeWrapper, PredictivePlanner
from planner_demo.predictions import PredictionProvider, make_provider
from planner_demo.scenarios import EGO_ROUTE, EGO_TYPE, ScenarioFiles, build_scenario
from planner_demo.scene_builder import AgentSnapshot, HistoryBuffer, sumo_angle, sumo_heading
from planner_demo.state import EgoState, PlannedTrajectory, PlannerInput, PlannerOutput

EGO_ID: Final = "ego"
_METRIC_RADIUS_M: Final = 60.0
_STOP_CHARS: Final = frozenset("rRyYu")
_GRAPHS: dict[Path, LaneGraph] = {}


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
        min_ttc_s: smallest time-to-collision (gap over closing speed; inf: never closing).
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
        predicted_mean: mean number of predicted agents.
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


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """What one planner cycle saw and chose (for the picture).

    Attributes:
        time_s: time since the ego's insertion.
        ego: the ego state.
        ego_size_lw: (2,) ego length and width.
        others: the other vehicles (snapshot without the ego).
        selected: SUMO ids of the predicted agents.
        pred_probs: (N, K) predictions (for the chosen candidate).
        pred_means: (N, K, F, 2).
        candidates_xy: (P, F, 2).
        plan_xy: (F + 1, 2) the executed plan.
        fallback: fallback used ("" if none).
        lane_xy: (L, P, 2) lane pieces around the ego.
        scene_agents: agents in the scene besides the ego.
        label: label of the chosen candidate (or the fallback).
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


@dataclass(frozen=True, eq=False)
class EpisodeResult:
    """Metrics and (optionally) the recorded frames of one episode.

    Attributes:
        metrics: the figures.
        frames: one record per planner cycle when recording, else empty.
        cycle_times_ms: wall time of every planner cycle.
    """

    metrics: EpisodeMetrics
    frames: tuple[FrameRecord, ...] = ()
    cycle_times_ms: tuple[float, ...] = ()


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
            c = np.array([fx, fy]) - 0.5 * length * np.array([np.cos(h), np.sin(h)])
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


def _percentile(x: list[float], q: float) -> float:
    return float(np.percentile(x, q)) if x else float("nan")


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
    """Run one closed-loop episode.

    Args:
        scenario: scenario name (built with ``seed``) or prebuilt files.
        seed: episode seed (scenario, SUMO ``--seed``).
        strategy: prediction strategy (a key of ``planner_demo.predictions.PROVIDERS``).
        budget: predicted agents at most (None: all).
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
    pc = planner_cfg or PlannerConfig()
    files = scenario if isinstance(scenario, ScenarioFiles) else build_scenario(scenario, seed, Path(workdir))
    graph = lane_graph(files.net_file)
    prov = provider or make_provider(strategy)
    inner = PredictivePlanner(graph, prov, pc)
    planner = PlannerRunTimeWrapper(inner)
    wall0 = time.perf_counter()
    cmd = [
        sumo_binary("sumo"), "-n", str(files.net_file),
        "-r", ",".join(str(p) for p in files.route_files),
        "-a", ",".join(str(p) for p in files.additional_files),
        "--step-length", f"{lc.sim_step_s}", "--seed", str(seed % (2**31 - 1)),
        "--collision.action", "warn", "--collision.check-junctions", "true",
        "--collision.mingap-factor", "0", "--no-step-log", "true", "--no-warnings", "true",
        "--time-to-teleport", "-1", "--ignore-route-errors", "true", "--xml-validation", "never",
    ]
    with contextlib.suppress(Exception):  # a previous run left one open
        traci.close()
    traci.start(cmd)
    frames: list[FrameRecord] = []
    try:
        return _loop(traci, files, seed, strategy, budget, lc, pc, graph, inner, planner, record, frames, wall0)
    finally:
        traci.close()


def _loop(
    traci: Any, files: ScenarioFiles, seed: int, strategy: str, budget: int | None, lc: LoopConfig,
    pc: PlannerConfig, graph: LaneGraph, inner: PredictivePlanner, planner: PlannerRunTimeWrapper,
    record: bool, frames: list[FrameRecord], wall0: float,
) -> EpisodeResult:
    dt = lc.sim_step_s
    for _ in range(int(round(lc.warmup_s / dt))):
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
        raise RuntimeError(f"{files.name} seed {seed}: the ego could not be inserted")
    traci.vehicle.setSpeedMode(EGO_ID, 0)
    traci.vehicle.setLaneChangeMode(EGO_ID, 0)
    length, width = traci.vehicle.getLength(EGO_ID), traci.vehicle.getWidth(EGO_ID)
    fx, fy = traci.vehicle.getPosition(EGO_ID)
    h = sumo_heading(traci.vehicle.getAngle(EGO_ID))
    c = np.array([fx, fy]) - 0.5 * length * np.array([np.cos(h), np.sin(h)])
    ego = EgoState(float(c[0]), float(c[1]), h, float(traci.vehicle.getSpeed(EGO_ID)))
    lights = _TrafficLights(traci)
    buffer = HistoryBuffer(lc.history_steps, lc.history_dt_s)
    buffer.int_id(EGO_ID)
    sizes: dict[str, tuple[float, float]] = {EGO_ID: (length, width)}
    start_lane = graph.locate(ego.xy, ego.heading_rad, files.ego_route)
    route_len_guess = sum(traci.lane.getLength(f"{e}_0") for e in files.ego_route) + 50.0
    route_path = graph.path_ahead(start_lane, ego.xy, files.ego_route, route_len_guess) if start_lane else None
    record_every = max(1, int(round(lc.history_dt_s / dt)))
    steps = int(round(lc.duration_s / dt))
    plan: PlannedTrajectory | None = None
    plan_t0 = 0.0
    accels: list[float] = []
    speeds: list[float] = []
    min_dist, min_ttc = float("inf"), float("inf")
    sumo_collisions, overlap_steps = 0, 0
    first_collision = float("nan")
    progress, s_prev = 0.0, 0.0
    agents_count: list[int] = []
    predicted_count: list[int] = []
    brake_id: str | None = None
    brake_until = 0.0
    k = 0
    for k in range(steps):
        t_rel = k * dt
        if k % record_every == 0:
            buffer.push(_snapshot(traci, t_rel, sizes, ego))
        if k % lc.replan_every_steps == 0 or plan is None:
            lane_tl, stop_lanes = lights.read(traci)
            scene, _ = buffer.build_scene(EGO_ID, lc.scene_radius_m, graph.network_map, lc.lane_radius_m, lane_tl)
            out: PlannerOutput = planner.compute_planner_trajectory(
                PlannerInput(ego=ego, scene=scene, route_edges=files.ego_route, budget=budget,
                             stop_lane_ids=stop_lanes, iteration=len(planner.runtimes_ms))
            )
            plan, plan_t0 = out.trajectory, t_rel
            agents_count.append(scene.num_agents - 1)
            predicted_count.append(out.predictions.num_agents)
            if record:
                frames.append(_frame(t_rel, ego, (length, width), buffer, scene, out))
        if files.leader_brake_at_s is not None:
            if brake_id is None and t_rel >= files.leader_brake_at_s:
                leader = traci.vehicle.getLeader(EGO_ID, 120.0)
                if leader and leader[0]:
                    brake_id, brake_until = leader[0], t_rel + 6.0
                    traci.vehicle.slowDown(brake_id, 2.0, 2.0)
            elif brake_id is not None and t_rel >= brake_until and brake_id in traci.vehicle.getIDList():
                traci.vehicle.setSpeed(brake_id, -1)
                brake_until = float("inf")
        x, y, hd, v, a = plan.state_at(t_rel + dt - plan_t0)
        dh = float(np.arctan2(np.sin(hd - ego.heading_rad), np.cos(hd - ego.heading_rad)))
        kappa = dh / max(v * dt, 1e-3) if v > 0.5 else 0.0
        ego = EgoState(x, y, float(np.arctan2(np.sin(hd), np.cos(hd))), v, a, float(kappa), t_rel + dt)
        front = ego.xy + 0.5 * length * np.array([np.cos(ego.heading_rad), np.sin(ego.heading_rad)])
        traci.vehicle.moveToXY(
            EGO_ID, "", -1, float(front[0]), float(front[1]), sumo_angle(ego.heading_rad), keepRoute=2
        )
        traci.vehicle.setSpeed(EGO_ID, max(v, 0.0))
        traci.simulationStep()
        accels.append(a)
        speeds.append(v)
        collided_now = False
        for col in traci.simulation.getCollisions():
            if EGO_ID in (col.collider, col.victim):
                sumo_collisions += 1
                collided_now = True
        if EGO_ID not in traci.vehicle.getIDList():
            break
        snap = _snapshot(traci, t_rel + dt, sizes, ego)
        mask = np.array([vid != EGO_ID for vid in snap.ids], dtype=bool)
        near = mask & (np.linalg.norm(snap.xy - ego.xy, axis=1) < _METRIC_RADIUS_M)
        if near.any():
            ego_box = box_corners(ego.xy[None], np.array([ego.heading_rad]), np.array([length]), np.array([width]))[0]
            boxes = box_corners(snap.xy[near], snap.heading[near], snap.size_lw[near, 0], snap.size_lw[near, 1])
            if boxes_overlap(ego_box, boxes).any():
                overlap_steps += 1
                collided_now = True
            gap = box_distance(ego_box, boxes)
            min_dist = min(min_dist, float(gap.min()))
            rel_p = snap.xy[near] - ego.xy
            rel_v = snap.velocity[near] - ego.speed_mps * np.array([np.cos(ego.heading_rad), np.sin(ego.heading_rad)])
            closing = -(rel_p * rel_v).sum(1) / np.maximum(np.linalg.norm(rel_p, axis=1), 1e-6)
            ttc = np.where(closing > 0.1, gap / np.maximum(closing, 1e-6), np.inf)
            min_ttc = min(min_ttc, float(ttc.min()))
        if collided_now and not np.isfinite(first_collision):
            first_collision = t_rel + dt
        if route_path is not None:
            lo = np.searchsorted(route_path.arc_m, s_prev - 20.0)
            hi = np.searchsorted(route_path.arc_m, s_prev + 60.0) + 2
            seg_xy, seg_arc = route_path.xy[max(lo - 1, 0) : hi], route_path.arc_m[max(lo - 1, 0) : hi]
            if seg_xy.shape[0] >= 2:
                s_now, _ = project_on_polyline(seg_xy, seg_arc, ego.xy)
                s_prev = max(s_prev, s_now)
                progress = s_prev
        if collided_now and lc.end_on_collision:
            break
        if route_path is not None and progress >= route_path.length_m - 2.0:
            break
    times = planner.runtimes_ms
    acc = np.asarray(accels)
    jerk = np.abs(np.diff(acc)) / dt if acc.size > 1 else np.zeros(1)
    reasons = {k_[len("fallback_reason_"):]: int(v_) for k_, v_ in inner.counters.items()
               if k_.startswith("fallback_reason_")}
    route_len = route_path.length_m if route_path is not None else float("nan")
    metrics = EpisodeMetrics(
        scenario=files.name,
        seed=seed,
        strategy=strategy,
        budget=-1 if budget is None else int(budget),
        collided=bool(sumo_collisions > 0 or overlap_steps > 0),
        sumo_collisions=sumo_collisions,
        overlap_steps=overlap_steps,
        first_collision_s=first_collision,
        min_distance_m=min_dist,
        min_ttc_s=min_ttc,
        progress_m=float(progress),
        route_completion=float(min(1.0, progress / route_len)) if np.isfinite(route_len) and route_len > 0 else 0.0,
        mean_abs_jerk_mps3=float(jerk.mean()),
        mean_speed_mps=float(np.mean(speeds)) if speeds else 0.0,
        cycle_ms_p50=_percentile(times, 50),
        cycle_ms_p99=_percentile(times, 99),
        cycles=len(times),
        fallbacks=int(sum(reasons.values())),
        fallback_reasons=reasons,
        ipopt_failures=int(inner.counters.get("ipopt_failed", 0)),
        sim_time_s=float((k + 1) * dt),
        wall_time_s=float(time.perf_counter() - wall0),
        agents_mean=float(np.mean(agents_count)) if agents_count else 0.0,
        predicted_mean=float(np.mean(predicted_count)) if predicted_count else 0.0,
    )
    return EpisodeResult(metrics=metrics, frames=tuple(frames), cycle_times_ms=tuple(times))


def _frame(
    t: float, ego: EgoState, size: tuple[float, float], buffer: HistoryBuffer, scene: Any, out: PlannerOutput
) -> FrameRecord:
    snap = buffer.latest
    keep = [i for i, vid in enumerate(snap.ids) if vid != EGO_ID]
    others = AgentSnapshot(
        time_s=snap.time_s, ids=tuple(snap.ids[i] for i in keep), xy=snap.xy[keep], heading=snap.heading[keep],
        velocity=snap.velocity[keep], size_lw=snap.size_lw[keep],
    )
    names = {v: k for k, v in buffer.int_ids.items()}
    probs, means, _ = out.predictions.for_plan(max(out.chosen, 0))
    return FrameRecord(
        time_s=t, ego=ego, ego_size_lw=np.array(size), others=others,
        selected=tuple(names.get(int(i), str(i)) for i in out.predictions.ids),
        pred_probs=probs, pred_means=means, candidates_xy=out.candidates_xy, plan_xy=out.trajectory.xy,
        fallback=out.fallback, lane_xy=np.asarray(scene.lane_xy), scene_agents=int(scene.num_agents - 1),
        label=out.candidate_labels[out.chosen] if out.chosen >= 0 else out.fallback,
    )
