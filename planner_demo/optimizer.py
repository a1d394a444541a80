r"""Trajectory refinement with CasADi ``Opti`` + IPOPT, built once and re-solved with new parameters.

Model (kinematic unicycle with curvature input, midpoint integration, step ``dt``, T steps):

    state  z_k = (x_k, y_k, theta_k, v_k),   control u_k = (a_k, kappa_k),   k = 0 .. T-1
    theta_m = theta_k + 0.5 v_k kappa_k dt,  v_m = v_k + 0.5 a_k dt
    x_{k+1} = x_k + v_m cos(theta_m) dt
    y_{k+1} = y_k + v_m sin(theta_m) dt
    theta_{k+1} = theta_k + v_m kappa_k dt
    v_{k+1} = v_k + a_k dt

Constraints:

    z_0 = z_now
    a_min <= a_k <= a_max,   |kappa_k| <= kappa_max,   0 <= v_k <= v_max
    |a_k - a_{k-1}| <= j_max dt            (a_{-1} = the current acceleration)
    |v_k^2 kappa_k| <= a_lat_max
    s_k - s_stop <= e_k,  e_k >= 0        (soft stop point, slack e)

Reference (the candidate plan, sampled at t_{k+1} = (k+1) dt): point r_k, unit tangent t_k (normal
n_k = R(90 deg) t_k), arc length s_ref_k and speed v_ref_k. The linearised path coordinates of
p_{k+1} = (x_{k+1}, y_{k+1}) are

    s_k = s_ref_k + t_k . (p_{k+1} - r_k)        (progress)
    e_lat_k = n_k . (p_{k+1} - r_k)              (lane-centre offset)

Cost (weights ``w`` from `planner_demo.config.CostWeights`; the one implementation is
`planner_demo.cost.plan_cost`, which the ranker evaluates in numpy):

    J = - w_progress s_{T-1}
        + dt sum_k [ w_speed (v_{k+1} - v_ref_k)^2 + w_accel a_k^2 + w_jerk ((a_k - a_{k-1}) / dt)^2
                     + w_curvature_rate (kappa_k - kappa_{k-1})^2 + w_lateral_accel (v_k^2 kappa_k)^2
                     + w_lane_offset e_lat_k^2 + w_stop_violation e_k^2
                     + w_collision sum_m w_mk exp(-0.5 (dlon_mk^2 / A_mk + dlat_mk^2 / B_mk)) ]

where m runs over the M riskiest agent-mode pairs (`planner_demo.risk`): (dlon, dlat) is
p_{k+1} - mu_mk in the agent's frame and A, B the squared kernel scales inflated by the predicted
variance (A = a^2 + sigma^2, B = b^2 + sigma^2), w_mk = pi_m c_mk the mode probability times the
uncertainty factor of `planner_demo.risk`. Unused obstacle slots have weight 0.

IPOPT runs with ``print_level 0``, ``max_iter`` and ``max_cpu_time`` from `OptimizerConfig`
(``max_iter`` is the budget; ``max_cpu_time`` only a safety cap far above a normal solve, so that the
result does not depend on the machine's load); any return status other than success (including
hitting either limit) is reported as a failure.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from cbp_prio.array_types import NDArrayFloat
from planner_demo.config import PlannerConfig
from planner_demo.cost import casadi_ops, plan_cost
from planner_demo.risk import Obstacles

_NO_STOP_M = 1e4


@dataclass(frozen=True, eq=False)
class OptimizerProblem:
    """Parameter values of one solve.

    Attributes:
        state0: (4,) x, y, heading, speed now.
        accel0: current acceleration [m/s^2].
        curvature0: current curvature [1/m].
        ref_xy: (T, 2) reference points at t_1 .. t_T.
        ref_tangent: (T, 2) unit tangents there.
        ref_s_m: (T,) arc length of the reference points.
        ref_speed_mps: (T,) reference speeds.
        stop_s_m: soft stop arc length (inf: none).
        max_speed_mps: speed cap.
        obstacles: at most ``max_obstacles`` obstacles on the optimiser grid (T steps).
        init_states: (4, T + 1) initial guess of the states.
        init_controls: (2, T) initial guess of the controls.
    """

    state0: NDArrayFloat
    accel0: float
    curvature0: float
    ref_xy: NDArrayFloat
    ref_tangent: NDArrayFloat
    ref_s_m: NDArrayFloat
    ref_speed_mps: NDArrayFloat
    stop_s_m: float
    max_speed_mps: float
    obstacles: Obstacles
    init_states: NDArrayFloat
    init_controls: NDArrayFloat


@dataclass(frozen=True, eq=False)
class OptimizerResult:
    """One solve.

    Attributes:
        success: IPOPT reported success.
        status: IPOPT return status.
        states: (4, T + 1) x, y, heading, speed (the last iterate when it failed).
        controls: (2, T) acceleration, curvature.
        objective: cost J at the returned point (nan when unknown).
        solve_ms: wall time of the solve.
    """

    success: bool
    status: str
    states: NDArrayFloat
    controls: NDArrayFloat
    objective: float
    solve_ms: float


class TrajectoryOptimizer:
    """The ``Opti`` problem of the module docstring, built once.

    Args:
        cfg: planner configuration (weights, limits, optimiser settings, obstacle slots).
    """

    def __init__(self, cfg: PlannerConfig) -> None:
        self.cfg = cfg
        oc, w, lim = cfg.optimizer, cfg.weights, cfg.limits
        T, M, dt = oc.steps, cfg.risk.max_obstacles, oc.dt_s
        self.steps, self.num_obstacles, self.dt_s = T, M, dt
        opti = ca.Opti()
        X = opti.variable(4, T + 1)
        U = opti.variable(2, T)
        E = opti.variable(1, T)
        self._p_state0 = opti.parameter(4)
        self._p_accel0 = opti.parameter()
        self._p_kappa0 = opti.parameter()
        self._p_ref = opti.parameter(2, T)
        self._p_tan = opti.parameter(2, T)
        self._p_sref = opti.parameter(1, T)
        self._p_vref = opti.parameter(1, T)
        self._p_sstop = opti.parameter()
        self._p_vmax = opti.parameter()
        self._p_ox = opti.parameter(M, T)
        self._p_oy = opti.parameter(M, T)
        self._p_oc = opti.parameter(M, T)
        self._p_os = opti.parameter(M, T)
        self._p_ilon = opti.parameter(M, T)
        self._p_ilat = opti.parameter(M, T)
        self._p_ow = opti.parameter(M, T)

        x, y, th, v = X[0, :], X[1, :], X[2, :], X[3, :]
        a, kappa = U[0, :], U[1, :]
        th_m = th[:-1] + 0.5 * v[:-1] * kappa * dt
        v_m = v[:-1] + 0.5 * a * dt
        opti.subject_to(X[:, 0] == self._p_state0)
        opti.subject_to(x[1:] == x[:-1] + v_m * ca.cos(th_m) * dt)
        opti.subject_to(y[1:] == y[:-1] + v_m * ca.sin(th_m) * dt)
        opti.subject_to(th[1:] == th[:-1] + v_m * kappa * dt)
        opti.subject_to(v[1:] == v[:-1] + a * dt)
        opti.subject_to(opti.bounded(lim.min_accel_mps2, a, lim.max_accel_mps2))
        opti.subject_to(opti.bounded(-lim.max_curvature_1pm, kappa, lim.max_curvature_1pm))
        opti.subject_to(opti.bounded(0.0, v[1:], self._p_vmax))
        a_prev = ca.horzcat(self._p_accel0, a[:-1])
        k_prev = ca.horzcat(self._p_kappa0, kappa[:-1])
        jerk = (a - a_prev) / dt
        opti.subject_to(opti.bounded(-lim.max_jerk_mps3, jerk, lim.max_jerk_mps3))
        lat_acc = v[:-1] ** 2 * kappa
        opti.subject_to(opti.bounded(-lim.max_lateral_accel_mps2, lat_acc, lim.max_lateral_accel_mps2))

        px, py = x[1:], y[1:]
        dx, dy = px - self._p_ref[0, :], py - self._p_ref[1, :]
        s_lin = self._p_sref + self._p_tan[0, :] * dx + self._p_tan[1, :] * dy
        e_lat = -self._p_tan[1, :] * dx + self._p_tan[0, :] * dy
        opti.subject_to(E >= 0)
        opti.subject_to(s_lin - self._p_sstop <= E)

        ones = ca.DM.ones(M, 1)
        PX, PY = ca.mtimes(ones, px), ca.mtimes(ones, py)
        ox, oy = PX - self._p_ox, PY - self._p_oy
        dlon = self._p_oc * ox + self._p_os * oy
        dlat = -self._p_os * ox + self._p_oc * oy
        kern = ca.exp(-0.5 * (dlon**2 * self._p_ilon + dlat**2 * self._p_ilat))
        risk = ca.sum1(self._p_ow * kern)

        opti.minimize(plan_cost(
            w, dt, s_lin[T - 1], v[1:] - self._p_vref, a, jerk, e_lat, risk,
            curvature_rate=kappa - k_prev, lateral_accel=lat_acc, stop_excess=E, ops=casadi_ops(),
        ))
        opts: dict[str, Any] = {
            "print_time": False,
            "expand": True,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.max_cpu_time": float(oc.max_cpu_time_s),
            "ipopt.max_iter": int(oc.max_iter),
            "ipopt.tol": float(oc.tol),
            "ipopt.acceptable_tol": 10 * float(oc.tol),
            "ipopt.acceptable_iter": 5,
        }
        # `Opti` only builds the problem: its solve() re-bakes parameter values and initial guesses in
        # Python on every call (~3-5 ms of a ~15 ms solve); the NLP it describes is called directly,
        # with the parameters packed by a CasADi function (the same iterates, objective to 1e-14).
        params = [self._p_state0, self._p_accel0, self._p_kappa0, self._p_ref, self._p_tan, self._p_sref,
                  self._p_vref, self._p_sstop, self._p_vmax, self._p_ox, self._p_oy, self._p_oc, self._p_os,
                  self._p_ilon, self._p_ilat, self._p_ow]
        self._pack_p = ca.Function("pack_p", params, [opti.p])
        self._bounds = ca.Function("bounds", [opti.p], [opti.lbg, opti.ubg])
        self._pack_x = ca.Function("pack_x", [X, U, E], [opti.x])
        self._unpack_x = ca.Function("unpack_x", [opti.x], [X, U])
        self._solver = ca.nlpsol("refine", "ipopt", {"x": opti.x, "p": opti.p, "f": opti.f, "g": opti.g}, opts)

    def warm_up(self, speed_mps: float = 10.0) -> OptimizerResult:
        """Solve a trivial problem once (straight road, no obstacles), so that the first real cycle
        does not pay for building the solver's internal functions.

        Args:
            speed_mps: speed of the trivial problem.

        Returns:
            The result of the trivial solve.
        """
        T, dt = self.steps, self.dt_s
        t = dt * np.arange(1, T + 1)
        ref = np.stack([speed_mps * t, np.zeros(T)], -1)
        states = np.vstack([np.concatenate([[0.0], ref[:, 0]]), np.zeros(T + 1), np.zeros(T + 1),
                            np.full(T + 1, speed_mps)])
        empty = Obstacles(np.zeros((0, T, 2)), np.zeros((0, T)), np.zeros((0, T)), np.zeros((0, T)),
                          np.zeros((0, T)), np.zeros((0, T)), np.zeros(0))
        return self.solve(OptimizerProblem(
            state0=np.array([0.0, 0.0, 0.0, speed_mps]), accel0=0.0, curvature0=0.0, ref_xy=ref,
            ref_tangent=np.tile([1.0, 0.0], (T, 1)), ref_s_m=ref[:, 0], ref_speed_mps=np.full(T, speed_mps),
            stop_s_m=float("inf"), max_speed_mps=speed_mps + 5.0, obstacles=empty, init_states=states,
            init_controls=np.zeros((2, T)),
        ))

    def solve(self, problem: OptimizerProblem) -> OptimizerResult:
        """Set the parameters, warm-start from the problem's guess and solve.

        Args:
            problem: parameter values (obstacles beyond the slots are dropped, missing ones get
                weight 0).

        Returns:
            The result; never raises for solver failures.
        """
        T, M = self.steps, self.num_obstacles
        obs = problem.obstacles
        if obs.num > M:
            obs = obs.take(np.argsort(-obs.peak_weight())[:M].astype(np.int64))
        m = obs.num

        def pad(arr: NDArrayFloat, fill: float) -> NDArrayFloat:
            out = np.full((M, T), fill)
            out[:m] = arr[:m]
            return out

        far = 1e4
        stop = float(problem.stop_s_m) if np.isfinite(problem.stop_s_m) else _NO_STOP_M
        p = self._pack_p(
            problem.state0, float(problem.accel0), float(problem.curvature0), problem.ref_xy.T, problem.ref_tangent.T,
            problem.ref_s_m[None, :], problem.ref_speed_mps[None, :], stop, float(problem.max_speed_mps),
            pad(obs.xy[..., 0], far), pad(obs.xy[..., 1], far), pad(obs.cos, 1.0), pad(obs.sin, 0.0),
            pad(obs.inv_lon2, 0.0), pad(obs.inv_lat2, 0.0), pad(obs.weight, 0.0),
        )
        lbg, ubg = self._bounds(p)
        x0 = self._pack_x(problem.init_states, problem.init_controls, np.zeros((1, T)))
        t0 = time.perf_counter()
        try:
            sol = self._solver(x0=x0, p=p, lbg=lbg, ubg=ubg)
            stats = self._solver.stats()
        except RuntimeError:  # an evaluation error inside IPOPT: no iterate to return
            ms = 1e3 * (time.perf_counter() - t0)
            return OptimizerResult(False, "error", problem.init_states, problem.init_controls, float("nan"), ms)
        ms = 1e3 * (time.perf_counter() - t0)
        states, controls = (np.asarray(v).reshape(shape) for v, shape in
                            zip(self._unpack_x(sol["x"]), ((4, T + 1), (2, T)), strict=True))
        success = bool(stats.get("success", False))
        return OptimizerResult(
            success=success,
            status=str(stats.get("return_status", "unknown")),
            states=states,
            controls=controls,
            objective=float(sol["f"]) if success else float("nan"),
            solve_ms=ms,
        )
