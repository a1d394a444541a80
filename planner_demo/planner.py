"""The demo planner: candidates from the lane graph, predictions, ranking, IPOPT refinement, fallback.

One cycle (`PredictivePlanner.compute_planner_trajectory`):

1. candidate plans (P, F, 2) from the lane graph (`planner_demo.candidates`);
2. predictions of the selected agents for all candidates in one call (the `PredictionProvider`);
3. every candidate is scored with the cost of `planner_demo.optimizer` evaluated in numpy on its
   own predictions (progress, speed towards the limit, comfort, lane change, leaving the route,
   collision risk); candidates failing the safety test go to the back;
4. the best ``refine_top`` candidates are refined by `TrajectoryOptimizer` (in ``optimizer.threads``
   threads, each with its own solver: the same results as one by one); among the successful, safe
   refinements the cheapest wins;
5. otherwise (IPOPT failed or hit its time limit, nothing safe, no lane, any exception, a non-finite
   plan) the fallback is used and counted: comfortable braking along the current lane, or hard braking
   when comfortable braking itself fails the safety test. The fallback is re-checked: a non-finite one
   is replaced by braking along the heading and, if that is not finite either, by standing still.

Predictions come in two tiers (`planner_demo.predictions`): the top tier conditional on each
candidate, the cheap tier (every other agent observed now) shared by all; the risk, the safety test
and the optimiser's obstacles use both.

The planner never raises into the loop and never returns a non-finite trajectory; malformed inputs
are refused earlier, when `PlannerInput`/`EgoState` are built. `PlannerRunTimeWrapper` records each cycle's wall time.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from planner_demo.candidates import AgentsNow, CandidateSet, generate_candidates
from planner_demo.config import PlannerConfig
from planner_demo.cost import plan_cost
from planner_demo.lanes import LaneGraph, LanePath, interp_polyline
from planner_demo.optimizer import OptimizerProblem, OptimizerResult, TrajectoryOptimizer
from planner_demo.predictions import PredictedAgents, PredictionProvider, TieredPredictions
from planner_demo.risk import Obstacles, agent_weights, build_obstacles, plan_risk
from planner_demo.state import EgoState, PlannedTrajectory, PlannerInput, PlannerInputError, PlannerOutput


class AbstractPlanner(ABC):
    """Planner contract (after nuplan-devkit's ``AbstractPlanner``)."""

    @abstractmethod
    def name(self) -> str:
        """Name of the planner.

        Returns:
            The name.
        """

    @abstractmethod
    def compute_planner_trajectory(self, current_input: PlannerInput) -> PlannerOutput:
        """Plan from the current input.

        Args:
            current_input: ego state, scene, route, budget.

        Returns:
            The plan and its diagnostics.
        """


class PlannerRunTimeWrapper(AbstractPlanner):
    """Wraps a planner and records the wall time of every cycle.

    Args:
        planner: the planner to time.
    """

    def __init__(self, planner: AbstractPlanner) -> None:
        self.planner = planner
        self.runtimes_ms: list[float] = []

    def name(self) -> str:
        """Name of the wrapped planner.

        Returns:
            The name.
        """
        return self.planner.name()

    def compute_planner_trajectory(self, current_input: PlannerInput) -> PlannerOutput:
        """Run the wrapped planner and record its wall time.

        Args:
            current_input: the planner input.

        Returns:
            The wrapped planner's output.
        """
        t0 = time.perf_counter()
        out = self.planner.compute_planner_trajectory(current_input)
        self.runtimes_ms.append(1e3 * (time.perf_counter() - t0))
        return out


@dataclass(frozen=True, eq=False)
class _Tier:
    """One prediction tier with the agents' current headings and risk weights."""

    preds: PredictedAgents
    heading0: NDArrayFloat
    weight: NDArrayFloat


@dataclass(frozen=True, eq=False)
class _Scored:
    """The predictions of one cycle, both tiers ready for the risk terms."""

    preds: TieredPredictions
    tiers: tuple[_Tier, _Tier]


def project_points(path: LanePath, pts: NDArrayFloat) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Arc length and signed lateral offset of many points on a path.

    Args:
        path: the reference path.
        pts: (F, 2) points.

    Returns:
        s (F,) and offset (F,) [m].
    """
    a, b = path.xy[:-1], path.xy[1:]
    ab = b - a
    len2 = np.maximum((ab**2).sum(-1), 1e-12)
    rel = pts[:, None, :] - a[None]
    t = np.clip((rel * ab).sum(-1) / len2, 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]
    d2 = ((pts[:, None, :] - proj) ** 2).sum(-1)
    i = np.argmin(d2, axis=1)
    rows = np.arange(pts.shape[0])
    seg_len = np.sqrt(len2[i])
    s = path.arc_m[i] + t[rows, i] * seg_len
    u = ab[i] / seg_len[:, None]
    r = pts - proj[rows, i]
    return s, u[:, 0] * r[:, 1] - u[:, 1] * r[:, 0]


def standstill_plan(ego: EgoState, dt_s: float, steps: int) -> PlannedTrajectory:
    """The last-resort plan: stay where the ego is, at speed 0 (finite for any finite `EgoState`).

    Args:
        ego: the ego state.
        dt_s: plan step [s].
        steps: F, plan steps.

    Returns:
        (F + 1) states at ``ego.xy``, heading ``ego.heading_rad``, speed and acceleration 0.
    """
    n = steps + 1
    return PlannedTrajectory(dt_s=dt_s, xy=np.tile(ego.xy, (n, 1)), heading_rad=np.full(n, ego.heading_rad),
                             speed_mps=np.zeros(n), accel_mps2=np.zeros(n))


class PredictivePlanner(AbstractPlanner):
    """Candidates + predictions + IPOPT refinement + fallback (the module docstring).

    Args:
        graph: lane graph of the network.
        provider: the prediction provider.
        cfg: planner configuration.
    """

    def __init__(self, graph: LaneGraph, provider: PredictionProvider, cfg: PlannerConfig | None = None) -> None:
        self.graph = graph
        self.provider = provider
        self.cfg = cfg or PlannerConfig()
        self.optimizer = TrajectoryOptimizer(self.cfg)
        self.optimizer.warm_up()
        oc = self.cfg.optimizer
        # one solver per refinement thread (a CasADi function is not called from two threads at once)
        self._solvers = [self.optimizer] + [TrajectoryOptimizer(self.cfg) for _ in range(1, oc.threads)]
        for solver in self._solvers[1:]:
            solver.warm_up()
        self._pool = ThreadPoolExecutor(oc.threads, thread_name_prefix="refine") if oc.threads > 1 else None
        self.counters: Counter[str] = Counter()

    def name(self) -> str:
        """Name, with the prediction strategy.

        Returns:
            The name.
        """
        return f"predictive[{self.provider.name}]"

    def compute_planner_trajectory(self, current_input: PlannerInput) -> PlannerOutput:
        """One planning cycle; any error becomes a counted fallback.

        Args:
            current_input: the planner input.

        Returns:
            The plan: never raises and never non-finite. Each fallback is re-checked: the lane
            fallback, then braking along the heading, then standing still where the ego is (finite
            for any finite `EgoState`).

        Raises:
            PlannerInputError: ``current_input`` is not a `PlannerInput`.
        """
        if not isinstance(current_input, PlannerInput):
            raise PlannerInputError(f"current_input: expected a PlannerInput, got {type(current_input).__name__}")
        self.counters["cycles"] += 1
        try:
            out = self._plan(current_input)
        except Exception as exc:  # noqa: BLE001 - the loop must keep running
            self.counters["errors"] += 1
            out = self._fallback(current_input, None, None, f"error: {type(exc).__name__}: {exc}", {})
        if not out.trajectory.is_finite():
            self.counters["non_finite_plans"] += 1
            out = self._fallback(current_input, None, None, "non_finite_plan", out.timings_ms)
        cc = self.cfg.candidates
        if not out.trajectory.is_finite():  # the lane path itself is broken: brake along the heading
            out = replace(out, trajectory=self._braking(
                current_input.ego, None, self.cfg.limits.comfort_brake_mps2, cc.dt_s, cc.steps))
        if not out.trajectory.is_finite():  # the braking distance overflowed: stand still
            self.counters["non_finite_fallbacks"] += 1
            out = replace(out, trajectory=standstill_plan(current_input.ego, cc.dt_s, cc.steps),
                          fallback_reason=f"{out.fallback_reason}; non_finite_fallback")
        return out

    # -- internals -----------------------------------------------------------------------------

    def _agents_now(self, inp: PlannerInput) -> AgentsNow:
        sc = inp.scene
        mask = sc.current_valid.copy()
        mask[sc.ego_index] = False
        return AgentsNow(
            xy=sc.current_xy[mask].astype(np.float64),
            velocity=sc.history_velocity[mask, -1].astype(np.float64),
            length_m=sc.size_lw[mask, 0].astype(np.float64),
        )

    def _tier(self, inp: PlannerInput, preds: PredictedAgents) -> _Tier:
        sc = inp.scene
        rows = np.array([sc.index_of(int(i)) for i in preds.ids], dtype=np.int64)
        heading0 = sc.history_heading[rows, -1].astype(np.float64) if rows.size else np.zeros(0)
        xy = sc.current_xy[rows].astype(np.float64) if rows.size else np.zeros((0, 2))
        weight = agent_weights(inp.ego.xy, inp.ego.heading_rad, xy, heading0, self.cfg.risk, self.cfg.limits)
        return _Tier(preds, heading0, weight)

    def _context(self, inp: PlannerInput, preds: TieredPredictions) -> _Scored:
        return _Scored(preds, (self._tier(inp, preds.top), self._tier(inp, preds.cheap)))

    def _risk(self, ctx: _Scored, xy: NDArrayFloat, plan_index: int | None) -> NDArrayFloat:
        """(P, F) risk of plans against both tiers; ``plan_index`` picks one plan's conditionals for all."""
        total = np.zeros(xy.shape[:2])
        for tier in ctx.tiers:
            p = tier.preds
            probs, means, cov = p.probs, p.means, p.cov_m2
            if plan_index is not None:
                j = min(plan_index, probs.shape[0] - 1)
                probs, means, cov = probs[j : j + 1], means[j : j + 1], cov[j : j + 1]
            total = total + plan_risk(xy, probs, means, cov, p.size_lw, tier.heading0, tier.weight,
                                      self.cfg.risk, self.cfg.limits)
        return total

    def _unsafe(self, risk: NDArrayFloat, dt_s: float) -> bool:
        n = max(1, int(round(self.cfg.risk.check_horizon_s / dt_s)))
        return bool(risk[:n].max(initial=0.0) > self.cfg.risk.unsafe_threshold)

    def _plan(self, inp: PlannerInput) -> PlannerOutput:
        t0 = time.perf_counter()
        cfg = self.cfg
        cands = generate_candidates(
            self.graph, inp.ego, inp.route_edges, self._agents_now(inp), cfg.candidates, cfg.limits,
            inp.stop_lane_ids,
        )
        t1 = time.perf_counter()
        if cands is None:
            return self._fallback(inp, None, None, "no_lane", {"candidates": 1e3 * (t1 - t0)})
        preds = self.provider.predict(inp.scene, inp.budget, cands.xy)
        t2 = time.perf_counter()
        ctx = self._context(inp, preds)
        if preds.conditional and preds.top.probs.shape[0] != cands.num:
            raise ValueError(f"provider returned {preds.top.probs.shape[0]} conditional sets for {cands.num} plans")
        risk = self._risk(ctx, cands.xy, None)
        dt = cands.dt_s
        costs = np.empty(cands.num)
        unsafe = np.zeros(cands.num, dtype=bool)
        for p in range(cands.num):
            costs[p] = self._cost(inp.ego, float(cands.s_m[p, -1]), cands.speed_mps[p], cands.accel_mps2[p],
                                  np.zeros(cands.xy.shape[1]), risk[p], cands, p, dt)
            unsafe[p] = self._unsafe(risk[p], dt)
        order = np.lexsort((costs, unsafe))
        t3 = time.perf_counter()
        best: tuple[float, int, PlannedTrajectory, float] | None = None
        statuses: list[str] = []
        any_success = False
        refine = [int(p) for p in order[: cfg.optimizer.refine_top]]
        solved = self._solve_all([self._problem(inp.ego, cands, p, ctx) for p in refine])
        for p, res in zip(refine, solved, strict=True):
            statuses.append(res.status)
            if not res.success:
                self.counters["ipopt_failed"] += 1
                continue
            any_success = True
            traj = self._to_plan(res, dt, cands.xy.shape[1])
            r = self._risk(ctx, traj.xy[None, 1:], p)[0]
            if self._unsafe(r, dt):
                continue
            path = cands.paths[int(cands.path_index[p])]
            s, lat = project_points(path, traj.xy[1:])
            cost = self._cost(inp.ego, float(s[-1]), traj.speed_mps[1:], traj.accel_mps2[1:], lat, r, cands, p, dt)
            if best is None or cost < best[0]:
                best = (cost, p, traj, float(r[: self._check_steps(dt)].max(initial=0.0)))
        t4 = time.perf_counter()
        timings = {
            "candidates": 1e3 * (t1 - t0),
            "predict": 1e3 * (t2 - t1),
            "rank": 1e3 * (t3 - t2),
            "optimise": 1e3 * (t4 - t3),
        }
        if best is None:
            reason = "unsafe" if any_success else "ipopt_failed"
            fb = self._fallback(inp, cands, ctx, reason, timings, statuses)
            return replace(fb, candidate_costs=costs, candidate_unsafe=unsafe)
        self.counters["optimised"] += 1
        return PlannerOutput(
            trajectory=best[2],
            candidates_xy=cands.xy,
            candidate_labels=cands.labels,
            chosen=best[1],
            fallback="",
            fallback_reason="",
            predictions=preds,
            risk=best[3],
            solver_status=tuple(statuses),
            timings_ms=timings,
            candidate_costs=costs,
            candidate_unsafe=unsafe,
        )

    def _solve_all(self, problems: list[OptimizerProblem]) -> list[OptimizerResult]:
        """Solve the refinements, in ``optimizer.threads`` threads (CasADi releases the GIL while IPOPT
        runs; each thread has its own solver, so the results are those of solving them one by one)."""
        if self._pool is None or len(problems) < 2:
            return [self.optimizer.solve(pr) for pr in problems]
        n = len(self._solvers)
        chunks = [problems[i::n] for i in range(n)]
        futures = [self._pool.submit(lambda s, c: [s.solve(pr) for pr in c], solver, chunk)
                   for solver, chunk in zip(self._solvers, chunks, strict=True) if chunk]
        done = [f.result() for f in futures]
        out: list[OptimizerResult] = [None] * len(problems)  # type: ignore[list-item]
        for i, results in enumerate(done):
            out[i::n] = results
        return out

    def _cost(
        self, ego: EgoState, progress_m: float, speed: NDArrayFloat, accel: NDArrayFloat, lateral: NDArrayFloat,
        risk: NDArrayFloat, cands: CandidateSet, p: int, dt_s: float,
    ) -> float:
        """The ranking cost (`planner_demo.cost.plan_cost`, speed term towards the path's limit)."""
        return float(plan_cost(
            self.cfg.weights, dt_s, progress_m, speed - float(cands.speed_limit_mps[p]), accel,
            np.diff(accel, prepend=ego.accel_mps2) / dt_s, lateral, risk,
            lane_change=bool(cands.lane_change[p]), on_route=bool(cands.on_route[p]),
        ))

    def _check_steps(self, dt_s: float) -> int:
        return max(1, int(round(self.cfg.risk.check_horizon_s / dt_s)))

    def _problem(self, ego: EgoState, cands: CandidateSet, p: int, ctx: _Scored) -> OptimizerProblem:
        oc, lim = self.cfg.optimizer, self.cfg.limits
        T, dt = oc.steps, oc.dt_s
        t_grid = dt * np.arange(1, T + 1)
        t_plan = cands.dt_s * np.arange(0, cands.xy.shape[1] + 1)
        s_ref = np.interp(t_grid, t_plan, np.concatenate([[0.0], cands.s_m[p]]))
        v_ref = np.interp(t_grid, t_plan, np.concatenate([[ego.speed_mps], cands.speed_mps[p]]))
        path = cands.paths[int(cands.path_index[p])]
        ref_xy, ref_tan = interp_polyline(path.xy, path.arc_m, s_ref)
        heading = np.unwrap(np.concatenate([[ego.heading_rad], np.arctan2(ref_tan[:, 1], ref_tan[:, 0])]))
        states = np.vstack([
            np.concatenate([[ego.x_m], ref_xy[:, 0]]),
            np.concatenate([[ego.y_m], ref_xy[:, 1]]),
            heading,
            np.concatenate([[ego.speed_mps], v_ref]),
        ])
        v = states[3]
        accel = np.clip(np.diff(v) / dt, lim.min_accel_mps2, lim.max_accel_mps2)
        v_mid = np.maximum(0.5 * (v[:-1] + v[1:]), 0.5)
        kappa = np.clip(np.diff(heading) / (v_mid * dt), -lim.max_curvature_1pm, lim.max_curvature_1pm)
        idx = np.clip(np.round(t_grid / cands.dt_s).astype(np.int64) - 1, 0, cands.xy.shape[1] - 1)
        obs = Obstacles.concat([
            (build_obstacles(*tier.preds.for_plan(p), tier.preds.size_lw, tier.heading0, tier.weight,
                             self.cfg.risk, lim, steps=idx), tier.preds.num_agents)
            for tier in ctx.tiers
        ])
        if obs.num > self.cfg.risk.max_obstacles:
            # keep the pairs that come closest to the reference (with a widened kernel)
            d = ref_xy[None] - obs.xy
            q = (d**2).sum(-1) / (4.0 * (1.0 / obs.inv_lon2))
            relevance = (obs.weight * np.exp(-0.5 * q)).max(axis=1)
            obs = obs.take(np.argsort(-relevance)[: self.cfg.risk.max_obstacles].astype(np.int64))
        hard = float(cands.hard_stop_m[p])
        return OptimizerProblem(
            state0=np.array([ego.x_m, ego.y_m, ego.heading_rad, max(ego.speed_mps, 0.0)]),
            accel0=float(np.clip(ego.accel_mps2, lim.min_accel_mps2, lim.max_accel_mps2)),
            curvature0=float(np.clip(ego.curvature_1pm, -lim.max_curvature_1pm, lim.max_curvature_1pm)),
            ref_xy=ref_xy,
            ref_tangent=ref_tan,
            ref_s_m=s_ref,
            ref_speed_mps=v_ref,
            stop_s_m=hard,
            max_speed_mps=max(float(cands.speed_limit_mps[p]), ego.speed_mps) + 0.5,
            obstacles=obs,
            init_states=states,
            init_controls=np.vstack([accel, kappa]),
        )

    def _to_plan(self, res: OptimizerResult, dt_s: float, steps: int) -> PlannedTrajectory:
        oc = self.cfg.optimizer
        t_opt = oc.dt_s * np.arange(oc.steps + 1)
        t = dt_s * np.arange(steps + 1)
        x = np.interp(t, t_opt, res.states[0])
        y = np.interp(t, t_opt, res.states[1])
        h = np.interp(t, t_opt, np.unwrap(res.states[2]))
        v = np.maximum(np.interp(t, t_opt, res.states[3]), 0.0)
        k = np.minimum((t / oc.dt_s).astype(np.int64), oc.steps - 1)
        a = res.controls[0][k]
        return PlannedTrajectory(dt_s=dt_s, xy=np.stack([x, y], axis=-1), heading_rad=h, speed_mps=v, accel_mps2=a)

    def _braking(
        self, ego: EgoState, path: LanePath | None, decel: float, dt_s: float, steps: int
    ) -> PlannedTrajectory:
        t = dt_s * np.arange(steps + 1)
        v0 = max(ego.speed_mps, 0.0)
        t_stop = v0 / -decel
        tt = np.minimum(t, t_stop)
        s = v0 * tt + 0.5 * decel * tt**2
        v = np.maximum(v0 + decel * t, 0.0)
        a = np.where(t < t_stop, decel, 0.0)
        if path is None:
            direction = np.array([np.cos(ego.heading_rad), np.sin(ego.heading_rad)])
            xy = ego.xy[None] + s[:, None] * direction[None]
            heading = np.full(steps + 1, ego.heading_rad)
        else:
            xy, tan = interp_polyline(path.xy, path.arc_m, s)
            heading = np.unwrap(np.concatenate([[ego.heading_rad], np.arctan2(tan[1:, 1], tan[1:, 0])]))
            xy[0] = ego.xy
        return PlannedTrajectory(dt_s=dt_s, xy=xy, heading_rad=heading, speed_mps=v, accel_mps2=a)

    def _fallback(
        self, inp: PlannerInput, cands: CandidateSet | None, ctx: _Scored | None, reason: str,
        timings: dict[str, float], statuses: list[str] | None = None,
    ) -> PlannerOutput:
        cc, lim = self.cfg.candidates, self.cfg.limits
        dt, steps = cc.dt_s, cc.steps
        path = None
        if cands is not None:
            keep = [i for i, lab in enumerate(cands.labels) if lab.startswith("keep/")]
            path = cands.paths[int(cands.path_index[keep[0] if keep else 0])]
        kind, traj, risk = "hard_brake", self._braking(inp.ego, path, lim.hard_brake_mps2, dt, steps), float("nan")
        comfort = self._braking(inp.ego, path, lim.comfort_brake_mps2, dt, steps)
        if ctx is None:
            kind, traj = "comfort_brake", comfort
        else:
            r_c = self._risk(ctx, comfort.xy[None, 1:], 0)[0]
            if not self._unsafe(r_c, dt):
                kind, traj, risk = "comfort_brake", comfort, float(r_c[: self._check_steps(dt)].max(initial=0.0))
            else:
                risk = float(self._risk(ctx, traj.xy[None, 1:], 0)[0][: self._check_steps(dt)].max(initial=0.0))
        self.counters[f"fallback_{kind}"] += 1
        self.counters[f"fallback_reason_{reason.split(':')[0]}"] += 1
        preds = ctx.preds if ctx is not None else TieredPredictions.empty(dt, steps)
        return PlannerOutput(
            trajectory=traj,
            candidates_xy=cands.xy if cands is not None else np.zeros((0, steps, 2)),
            candidate_labels=cands.labels if cands is not None else (),
            chosen=-1,
            fallback=kind,
            fallback_reason=reason,
            predictions=preds,
            risk=risk,
            solver_status=tuple(statuses or ()),
            timings_ms=timings,
        )
