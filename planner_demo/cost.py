r"""The planner cost, written once for both numpy (the ranker) and CasADi (the optimiser).

    J = - w_progress s_end + w_lane_change [lane change] + w_off_route [off route]
        + dt sum_k [ w_speed e_v,k^2 + w_accel a_k^2 + w_jerk j_k^2 + w_curvature_rate dkappa_k^2
                     + w_lateral_accel (v_k^2 kappa_k)^2 + w_lane_offset e_lat,k^2
                     + w_stop_violation e_stop,k^2 + w_collision r_k ]

The ranker evaluates it on a candidate plan (speed error towards the path's speed limit, no curvature
terms); the optimiser (`planner_demo.optimizer`) builds the same function of its decision variables
(speed error towards the candidate's reference speed, all terms). The two differ only in which terms
they pass and in the array backend (`NUMPY_OPS`, `CASADI_OPS`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from planner_demo.config import CostWeights


@dataclass(frozen=True)
class ArrayOps:
    """The two reductions the cost needs, for one array backend.

    Attributes:
        sumsq: sum of squares of all elements.
        total: sum of all elements.
    """

    sumsq: Callable[[Any], Any]
    total: Callable[[Any], Any]


NUMPY_OPS: Final = ArrayOps(sumsq=lambda x: float(np.sum(np.square(x))), total=lambda x: float(np.sum(x)))
"""numpy arrays (the ranker)."""


def casadi_ops() -> ArrayOps:
    """CasADi symbolic expressions (the optimiser); imported lazily so numpy users need no casadi.

    Returns:
        The reductions.
    """
    import casadi as ca

    return ArrayOps(sumsq=ca.sumsqr, total=lambda x: ca.sum2(ca.sum1(x)))


def plan_cost(
    w: CostWeights,
    dt_s: float,
    progress_m: Any,
    speed_error: Any,
    accel: Any,
    jerk: Any,
    lateral_offset: Any,
    risk: Any,
    *,
    curvature_rate: Any = None,
    lateral_accel: Any = None,
    stop_excess: Any = None,
    lane_change: bool = False,
    on_route: bool = True,
    ops: ArrayOps = NUMPY_OPS,
) -> Any:
    """The cost J of the module docstring (terms given as None are left out).

    Args:
        w: weights.
        dt_s: step of the running terms [s].
        progress_m: arc length reached at the horizon end [m].
        speed_error: (T,) speed minus the reference (or limit) speed [m/s].
        accel: (T,) accelerations [m/s^2].
        jerk: (T,) jerks [m/s^3].
        lateral_offset: (T,) offsets from the reference path [m].
        risk: (T,) collision risk per step (or the (M, T) per-obstacle terms; they are summed).
        curvature_rate: (T,) curvature change per step [1/m], or None.
        lateral_accel: (T,) lateral accelerations v^2 kappa [m/s^2], or None.
        stop_excess: (T,) overshoot of the stop point [m], or None.
        lane_change: the plan changes lane (fixed cost).
        on_route: the plan stays on the route (else the fixed off-route cost).
        ops: array backend.

    Returns:
        J (a float for numpy, an expression for CasADi).
    """
    running = (
        w.speed * ops.sumsq(speed_error)
        + w.accel * ops.sumsq(accel)
        + w.jerk * ops.sumsq(jerk)
        + w.lane_offset * ops.sumsq(lateral_offset)
        + w.collision * ops.total(risk)
    )
    if curvature_rate is not None:
        running = running + w.curvature_rate * ops.sumsq(curvature_rate)
    if lateral_accel is not None:
        running = running + w.lateral_accel * ops.sumsq(lateral_accel)
    if stop_excess is not None:
        running = running + w.stop_violation * ops.sumsq(stop_excess)
    fixed = w.lane_change * float(lane_change) + w.off_route * float(not on_route)
    return -w.progress * progress_m + dt_s * running + fixed
