"""Frozen data passed between the loop, the planner and its parts (nuplan-style planner contract).

Shapes: F plan steps, P candidate plans.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.scene import Scene
from planner_demo.predictions import PredictedAgents


@dataclass(frozen=True)
class EgoState:
    """The ego's kinematic state.

    Attributes:
        x_m: position x [m] (vehicle centre, world frame).
        y_m: position y [m].
        heading_rad: heading [rad], counter-clockwise from +x.
        speed_mps: speed [m/s].
        accel_mps2: longitudinal acceleration [m/s^2].
        curvature_1pm: path curvature [1/m].
        time_s: simulation time [s].
    """

    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    accel_mps2: float = 0.0
    curvature_1pm: float = 0.0
    time_s: float = 0.0

    @property
    def xy(self) -> NDArrayFloat:
        """(2,) position [m]."""
        return np.array([self.x_m, self.y_m])


@dataclass(frozen=True, eq=False)
class PlannerInput:
    """Everything the planner reads in one cycle.

    Attributes:
        ego: the ego state.
        scene: the scene (history of the agents around the ego, lanes).
        route_edges: the ego's route (SUMO edge ids).
        budget: agents predicted at most (None = all).
        stop_lane_ids: lanes whose end the ego must not pass (red or yellow light ahead).
        iteration: planner cycle number.
    """

    ego: EgoState
    scene: Scene
    route_edges: tuple[str, ...]
    budget: int | None
    stop_lane_ids: frozenset[str] = frozenset()
    iteration: int = 0


@dataclass(frozen=True, eq=False)
class PlannedTrajectory:
    """A plan from the current time, at a fixed step.

    Attributes:
        dt_s: step [s].
        xy: (F + 1, 2) positions [m]; index 0 is now.
        heading_rad: (F + 1,) headings [rad].
        speed_mps: (F + 1,) speeds [m/s].
        accel_mps2: (F + 1,) accelerations [m/s^2].
    """

    dt_s: float
    xy: NDArrayFloat
    heading_rad: NDArrayFloat
    speed_mps: NDArrayFloat
    accel_mps2: NDArrayFloat

    @property
    def times_s(self) -> NDArrayFloat:
        """(F + 1,) time of each state from now [s]."""
        return self.dt_s * np.arange(self.xy.shape[0])

    def state_at(self, t_s: float) -> tuple[float, float, float, float, float]:
        """Linearly interpolated state.

        Args:
            t_s: time from the plan start [s] (clamped to the plan).

        Returns:
            (x, y, heading, speed, accel).
        """
        times = self.times_s
        t = float(np.clip(t_s, 0.0, times[-1]))
        x = float(np.interp(t, times, self.xy[:, 0]))
        y = float(np.interp(t, times, self.xy[:, 1]))
        unwrapped = np.unwrap(self.heading_rad)
        h = float(np.interp(t, times, unwrapped))
        v = float(np.interp(t, times, self.speed_mps))
        a = float(np.interp(t, times, self.accel_mps2))
        return x, y, h, v, a


@dataclass(frozen=True, eq=False)
class PlannerOutput:
    """The chosen plan and what led to it.

    Attributes:
        trajectory: the plan the ego executes.
        candidates_xy: (P, F, 2) candidate plans [m].
        candidate_labels: "lateral/profile" label of each candidate.
        chosen: index of the candidate the plan was refined from (-1: fallback).
        fallback: "" or the fallback used ("comfort_brake", "hard_brake").
        fallback_reason: "" or why ("ipopt_failed", "unsafe", "no_lane", "error: ...").
        predictions: the predictions the plan was made with.
        risk: collision risk of the plan (the safety test's value).
        solver_status: IPOPT return status of each refined candidate.
        timings_ms: named timings of the cycle.
        candidate_costs: (P,) ranking cost of each candidate (empty for some fallbacks).
        candidate_unsafe: (P,) candidates failing the safety test.
    """

    trajectory: PlannedTrajectory
    candidates_xy: NDArrayFloat
    candidate_labels: tuple[str, ...]
    chosen: int
    fallback: str
    fallback_reason: str
    predictions: PredictedAgents
    risk: float
    solver_status: tuple[str, ...] = ()
    timings_ms: dict[str, float] = field(default_factory=dict)
    candidate_costs: NDArrayFloat = field(default_factory=lambda: np.zeros(0))
    candidate_unsafe: NDArrayFloat = field(default_factory=lambda: np.zeros(0, dtype=bool))
