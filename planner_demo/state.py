"""Frozen data passed between the loop, the planner and its parts (nuplan-style planner contract).

Inputs validate themselves on construction: a non-finite, out-of-range or mistyped field raises
`PlannerInputError` naming the field, so the planner never sees a NaN state (and so never plans from
one) nor a speed or position out of any road's range.

Shapes: F plan steps, P candidate plans.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.scene import Scene
from planner_demo.predictions import TieredPredictions

MAX_SPEED_MPS: Final = 100.0
"""Fastest ego state accepted [m/s] (360 km/h, above any road vehicle)."""
MAX_ABS_POSITION_M: Final = 1e7
"""Largest ``|x|``, ``|y|`` accepted [m] (world frames of SUMO networks and map data sets are far smaller)."""


class PlannerInputError(ValueError):
    """A planner input (ego state, scene, route, budget) is malformed; the message names the field."""


@dataclass(frozen=True)
class EgoState:
    """The ego's kinematic state (finite; ``0 <= speed_mps <= MAX_SPEED_MPS``; ``|x_m|, |y_m| <=
    MAX_ABS_POSITION_M``).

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

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
                raise PlannerInputError(f"EgoState.{f.name}: expected a number, got {type(value).__name__}")
            if not math.isfinite(float(value)):
                raise PlannerInputError(f"EgoState.{f.name}: must be finite, got {float(value)}")
        if self.speed_mps < 0.0:
            raise PlannerInputError(f"EgoState.speed_mps: must be >= 0, got {self.speed_mps}")
        if self.speed_mps > MAX_SPEED_MPS:
            raise PlannerInputError(f"EgoState.speed_mps: must be <= {MAX_SPEED_MPS:g} m/s, got {self.speed_mps:g}")
        for name in ("x_m", "y_m"):
            if abs(getattr(self, name)) > MAX_ABS_POSITION_M:
                raise PlannerInputError(
                    f"EgoState.{name}: must be within +-{MAX_ABS_POSITION_M:g} m, got {getattr(self, name):g}")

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

    def __post_init__(self) -> None:
        if not isinstance(self.ego, EgoState):
            raise PlannerInputError(f"PlannerInput.ego: expected an EgoState, got {type(self.ego).__name__}")
        if not isinstance(self.scene, Scene):
            raise PlannerInputError(f"PlannerInput.scene: expected a cbp_prio.Scene, got {type(self.scene).__name__}")
        if not isinstance(self.route_edges, tuple) or not all(isinstance(e, str) and e for e in self.route_edges):
            raise PlannerInputError(f"PlannerInput.route_edges: expected a tuple of edge ids, got {self.route_edges!r}")
        if self.budget is not None and (
            isinstance(self.budget, bool) or not isinstance(self.budget, int | np.integer) or self.budget < 0
        ):
            raise PlannerInputError(f"PlannerInput.budget: expected None or an int >= 0, got {self.budget!r}")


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

    def is_finite(self) -> bool:
        """Whether every number of the plan is finite.

        Returns:
            True when the plan can be executed.
        """
        return bool(
            math.isfinite(self.dt_s)
            and all(np.all(np.isfinite(a)) for a in (self.xy, self.heading_rad, self.speed_mps, self.accel_mps2))
        )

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
        predictions: the predictions (both tiers) the plan was made with.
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
    predictions: TieredPredictions
    risk: float
    solver_status: tuple[str, ...] = ()
    timings_ms: dict[str, float] = field(default_factory=dict)
    candidate_costs: NDArrayFloat = field(default_factory=lambda: np.zeros(0))
    candidate_unsafe: NDArrayFloat = field(default_factory=lambda: np.zeros(0, dtype=bool))
