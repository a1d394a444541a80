"""Every setting of the demo planner and its closed loop, as frozen dataclasses (units in names).

Nothing below this module hard-codes a weight or a limit: the solver, the candidate generator, the
ranker and the loop each take one of these and read from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

from cbp_prio.config import DT_S, FUTURE_STEPS

SIM_STEP_S: Final = 0.1
"""SUMO step (10 Hz). Plans and predictions use the model's step and horizon, ``cbp_prio.config.DT_S``
(0.2 s) and ``FUTURE_STEPS`` (F = 40, 8 s)."""


@dataclass(frozen=True)
class CostWeights:
    """Weights of the planner cost (the same terms in the ranker and in the optimiser).

    Attributes:
        progress: reward per metre of progress along the reference path at the horizon end [1/m].
        speed: squared speed error to the candidate's speed profile [1/(m/s)^2].
        accel: squared acceleration [1/(m/s^2)^2].
        jerk: squared jerk [1/(m/s^3)^2].
        curvature_rate: squared curvature change per step [m^2].
        lateral_accel: squared lateral acceleration v^2 kappa [1/(m/s^2)^2].
        lane_offset: squared lateral offset from the candidate's reference path [1/m^2].
        collision: weight of the uncertainty-inflated collision risk (sum over agents, modes, steps).
        stop_violation: squared overshoot of a candidate's stop point [1/m^2].
        lane_change: fixed cost of a lane-change candidate (ranker only).
        off_route: fixed cost of a candidate whose lanes leave the route (ranker only).
    """

    progress: float = 0.2
    speed: float = 0.1
    accel: float = 0.3
    jerk: float = 0.05
    curvature_rate: float = 200.0
    lateral_accel: float = 0.3
    lane_offset: float = 20.0
    collision: float = 1000.0
    stop_violation: float = 50.0
    lane_change: float = 8.0
    off_route: float = 1000.0


@dataclass(frozen=True)
class VehicleLimits:
    """Kinematic limits of the ego.

    Attributes:
        max_speed_mps: speed cap (the lane limit is applied on top by the candidates).
        max_accel_mps2: largest acceleration.
        min_accel_mps2: strongest braking the optimiser may use (negative).
        max_jerk_mps3: largest |jerk|.
        max_curvature_1pm: largest |curvature| [1/m].
        max_lateral_accel_mps2: largest |v^2 kappa|.
        comfort_brake_mps2: deceleration of the comfortable fallback (negative).
        hard_brake_mps2: deceleration of the hard fallback (negative).
        length_m: ego length.
        width_m: ego width.
    """

    max_speed_mps: float = 25.0
    max_accel_mps2: float = 2.5
    min_accel_mps2: float = -7.0
    max_jerk_mps3: float = 6.0
    max_curvature_1pm: float = 0.25
    max_lateral_accel_mps2: float = 4.0
    comfort_brake_mps2: float = -3.0
    hard_brake_mps2: float = -7.0
    length_m: float = 5.0
    width_m: float = 1.8


@dataclass(frozen=True)
class RiskConfig:
    """Collision-risk kernel and the safety test.

    The risk of the ego at position p against one predicted mode (mean mu, isotropic variance s2,
    heading psi, agent size) is ``pi * exp(-0.5 * (dlon^2 / (a^2 + s2) + dlat^2 / (b^2 + s2)))`` with
    (dlon, dlat) = p - mu in the agent's frame, ``a = lon_scale * (L_agent + L_ego) / 2`` and
    ``b = lat_scale * (W_agent + W_ego) / 2``.

    Attributes:
        lon_scale: factor on the summed half lengths.
        lat_scale: factor on the summed half widths.
        max_sigma_m: predicted standard deviations are clipped to this before inflating.
        unsafe_threshold: a plan whose summed per-step risk exceeds this within ``check_horizon_s``
            is unsafe.
        check_horizon_s: horizon of the safety test.
        rear_weight: weight of agents behind the ego in its lane driving the same way (they must keep
            their distance).
        rear_lane_half_width_m: "in its lane": lateral offset below this in the ego frame.
        max_obstacles: agent-mode pairs passed to the optimiser (the riskiest ones).
    """

    lon_scale: float = 0.7
    lat_scale: float = 0.6
    max_sigma_m: float = 4.0
    unsafe_threshold: float = 0.35
    check_horizon_s: float = 4.0
    rear_weight: float = 0.0
    rear_lane_half_width_m: float = 1.6
    max_obstacles: int = 24


@dataclass(frozen=True)
class OptimizerConfig:
    """The CasADi/IPOPT refinement.

    Attributes:
        steps: T, optimiser steps.
        dt_s: optimiser step; ``steps * dt_s`` should match the plan horizon (8 s).
        max_cpu_time_s: IPOPT ``max_cpu_time`` per solve: a safety cap for a pathological solve only,
            far above a normal one, so that ``max_iter`` decides where a solve stops and a closed-loop
            episode does not depend on the machine's load (with a 0.05 s limit, the same episodes
            made 212 m of progress each on an idle machine and 197 m at load 4). Measured on the
            five demo scenarios (mi, budget 8, idle): 10 iterations p50, 15 p90, 29 at most, ~1.2 ms
            an iteration.
        max_iter: IPOPT ``max_iter``: the solve's real budget (a solve that hits it is a failure).
        refine_top: how many of the best-ranked candidates are refined.
        tol: IPOPT ``tol``.
        threads: threads the refinements run in (each with its own solver; CasADi releases the GIL
            while IPOPT runs). Measured on 100 pairs of recorded ``merge`` solves, 2 cores, nothing else
            running (load average 1.54, decaying): 25 ms a pair in 2 threads vs 33-42 ms one after the other,
            identical solutions. 1: one by one.
    """

    steps: int = 20
    dt_s: float = 0.4
    max_cpu_time_s: float = 2.0
    max_iter: int = 60
    refine_top: int = 2
    tol: float = 1e-3
    threads: int = 2

    def __post_init__(self) -> None:
        if self.threads < 1 or self.refine_top < 1 or self.max_iter < 1:
            raise ValueError(f"OptimizerConfig: threads, refine_top and max_iter must be >= 1, got {self.threads}, "
                             f"{self.refine_top} and {self.max_iter}")


@dataclass(frozen=True)
class CandidateConfig:
    """Candidate ego plans from the lane graph.

    Attributes:
        steps: F, plan steps.
        dt_s: plan step.
        lane_change_duration_s: time over which a lane change blends to the neighbour lane.
        min_lane_change_m: shortest lane-change blend distance.
        accel_mps2: accelerations of the "accelerate" profiles.
        decel_mps2: decelerations of the "decelerate" profiles (negative).
        stop_gap_m: distance kept before a stop point (lane end, junction, stopped leader).
        follow_time_gap_s: IDM time gap of the "follow" profile.
        follow_min_gap_m: IDM standstill gap.
        leader_lateral_m: an agent this close to the path (laterally) is a leader.
        max_candidates: cap on P.
        lookahead_m: how far the lane graph is followed.
    """

    steps: int = FUTURE_STEPS
    dt_s: float = DT_S
    lane_change_duration_s: float = 3.0
    min_lane_change_m: float = 15.0
    accel_mps2: tuple[float, ...] = (1.0, 2.0)
    decel_mps2: tuple[float, ...] = (-1.5, -3.0)
    stop_gap_m: float = 3.0
    follow_time_gap_s: float = 1.5
    follow_min_gap_m: float = 3.0
    leader_lateral_m: float = 1.6
    max_candidates: int = 32
    lookahead_m: float = 260.0


@dataclass(frozen=True)
class PlannerConfig:
    """The whole planner.

    Attributes:
        weights: cost weights.
        limits: ego kinematic limits.
        risk: collision risk and safety test.
        optimizer: IPOPT refinement.
        candidates: candidate generation.
    """

    weights: CostWeights = field(default_factory=CostWeights)
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    risk: RiskConfig = field(default_factory=RiskConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    candidates: CandidateConfig = field(default_factory=CandidateConfig)


@dataclass(frozen=True)
class LoopConfig:
    """The closed loop in SUMO.

    Attributes:
        duration_s: simulated time of an episode after the ego is inserted.
        warmup_s: simulated time before the ego is inserted (traffic fills the network).
        sim_step_s: SUMO step.
        replan_every_steps: SUMO steps between planner cycles (2 = 5 Hz).
        history_steps: H, states in the scene history (at ``history_dt_s``).
        history_dt_s: spacing of history states.
        scene_radius_m: agents within this distance of the ego enter the scene.
        lane_radius_m: lane pieces within this distance of the ego enter the scene.
        end_on_collision: stop the episode at the ego's first collision.
        ego_start_speed_mps: speed the ego is inserted with.
        metric_radius_m: vehicles within this distance enter the gap, TTC and collision records.
        accounting_radius_m: every vehicle within this distance must be covered by a prediction tier
            (an uncovered one counts in ``unaccounted_agents``).
    """

    duration_s: float = 30.0
    warmup_s: float = 25.0
    sim_step_s: float = SIM_STEP_S
    replan_every_steps: int = 2
    history_steps: int = 6
    history_dt_s: float = DT_S
    scene_radius_m: float = 100.0
    lane_radius_m: float = 80.0
    end_on_collision: bool = True
    ego_start_speed_mps: float = 8.0
    metric_radius_m: float = 60.0
    accounting_radius_m: float = 50.0
