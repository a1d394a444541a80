"""The planner slows for a stopped car, and falls back when the problem is infeasible or IPOPT fails."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from planner_demo.config import OptimizerConfig, PlannerConfig
from planner_demo.lanes import LaneGraph
from planner_demo.planner import PlannerRunTimeWrapper, PredictivePlanner
from planner_demo.predictions import make_provider
from planner_demo.state import EgoState, PlannerInput

Fixture = Callable[..., Any]
"""A fixture factory of conftest.py."""
ROUTE = ("m0", "m1", "m2", "m3")


def _ahead(ego: EgoState, gap_m: float) -> tuple[float, float, float, float]:
    """A stopped car whose centre is ``gap_m`` + 5 m ahead of the ego along its heading."""
    d = np.array([np.cos(ego.heading_rad), np.sin(ego.heading_rad)])
    x, y = ego.xy + (gap_m + 5.0) * d
    return float(x), float(y), ego.heading_rad, 0.0


def test_slows_for_stopped_cars(highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture) -> None:
    ego = ego_on_m0(60.0, 15.0)
    ahead = _ahead(ego, 30.0)
    left = (ahead[0], ahead[1] + 3.2, ahead[2], 0.0)  # both lanes blocked
    scene = make_scene(ego, [ahead, left])
    planner = PlannerRunTimeWrapper(PredictivePlanner(highway_graph, make_provider("cv")))
    out = planner.compute_planner_trajectory(PlannerInput(ego, scene, ROUTE, budget=8))
    assert out.fallback == "", out.fallback_reason
    traj = out.trajectory
    assert traj.speed_mps[-1] < 0.5
    assert np.linalg.norm(traj.xy - ego.xy, axis=1).max() < 35.0 - 4.8  # stops short of the car
    assert traj.speed_mps[10] < ego.speed_mps
    assert np.all(traj.accel_mps2 >= PlannerConfig().limits.min_accel_mps2 - 1e-6)
    assert len(planner.runtimes_ms) == 1


def test_stopped_car_is_avoided(highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture) -> None:
    ego = ego_on_m0(60.0, 15.0)
    car = _ahead(ego, 30.0)
    out = PredictivePlanner(highway_graph, make_provider("cv")).compute_planner_trajectory(
        PlannerInput(ego, make_scene(ego, [car]), ROUTE, budget=8))
    assert out.fallback == ""
    label = out.candidate_labels[out.chosen]
    rel = out.trajectory.xy - np.array(car[:2])
    if label.startswith("keep/"):
        assert out.trajectory.speed_mps[-1] < 0.5 and (rel[:, 0] < -4.8).all()
    else:  # passes on the left lane
        assert label.startswith("left/")
        assert ((np.abs(rel[:, 0]) > 4.8) | (np.abs(rel[:, 1]) > 2.0)).all()


@pytest.mark.parametrize("refine_top", [2, 3])
def test_refinements_in_threads_equal_one_by_one(
    highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture, refine_top: int
) -> None:
    """``optimizer.threads`` > 1 solves the refinements concurrently (one solver per thread); the chosen
    plan, the solver statuses and the costs are those of solving them one after the other."""
    ego = ego_on_m0(60.0, 15.0)
    inp = PlannerInput(ego, make_scene(ego, [_ahead(ego, 30.0), _ahead(ego, 70.0)]), ROUTE, budget=8)
    outs = []
    for threads in (1, 2):
        cfg = PlannerConfig()
        cfg = replace(cfg, optimizer=replace(cfg.optimizer, threads=threads, refine_top=refine_top))
        outs.append(PredictivePlanner(highway_graph, make_provider("cv"), cfg).compute_planner_trajectory(inp))
    one, two = outs
    assert len(one.solver_status) == refine_top and one.solver_status == two.solver_status
    assert one.chosen == two.chosen and one.fallback == two.fallback
    np.testing.assert_array_equal(one.trajectory.xy, two.trajectory.xy)
    with pytest.raises(ValueError, match="threads"):
        OptimizerConfig(threads=0)


def test_free_road_keeps_going(highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture) -> None:
    ego = ego_on_m0(60.0, 15.0)
    out = PredictivePlanner(highway_graph, make_provider("cv")).compute_planner_trajectory(
        PlannerInput(ego, make_scene(ego, []), ROUTE, budget=8))
    assert out.fallback == ""
    assert out.trajectory.speed_mps[-1] > 14.0
    assert out.trajectory.xy.shape == (41, 2)


def test_fallback_when_collision_unavoidable(
    highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture
) -> None:
    ego = ego_on_m0(60.0, 15.0)
    scene = make_scene(ego, [_ahead(ego, 2.0)])
    planner = PredictivePlanner(highway_graph, make_provider("cv"))
    out = planner.compute_planner_trajectory(PlannerInput(ego, scene, ROUTE, budget=8))
    assert out.fallback in ("comfort_brake", "hard_brake")
    assert out.fallback_reason == "unsafe"
    assert out.chosen == -1
    assert planner.counters["fallback_reason_unsafe"] == 1
    assert np.all(np.diff(out.trajectory.speed_mps) <= 1e-9)  # braking only


def test_fallback_when_ipopt_times_out(highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture) -> None:
    ego = ego_on_m0(60.0, 15.0)
    cfg = PlannerConfig()
    cfg = replace(cfg, optimizer=replace(cfg.optimizer, max_cpu_time_s=1e-6))
    planner = PredictivePlanner(highway_graph, make_provider("cv"), cfg)
    out = planner.compute_planner_trajectory(PlannerInput(ego, make_scene(ego, []), ROUTE, budget=8))
    assert out.fallback == "comfort_brake"
    assert out.fallback_reason == "ipopt_failed"
    assert planner.counters["ipopt_failed"] == cfg.optimizer.refine_top
    assert all(s != "Solve_Succeeded" for s in out.solver_status)


def test_errors_become_fallbacks(highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture) -> None:
    class Broken:
        name = "broken"

        def predict(self, scene: object, budget: object, ego_plans: object) -> None:
            raise RuntimeError("model exploded")

    ego = ego_on_m0(60.0, 15.0)
    planner = PredictivePlanner(highway_graph, Broken())  # type: ignore[arg-type]
    out = planner.compute_planner_trajectory(PlannerInput(ego, make_scene(ego, []), ROUTE, budget=8))
    assert out.fallback == "comfort_brake"
    assert out.fallback_reason.startswith("error: RuntimeError")
    assert planner.counters["errors"] == 1


@pytest.mark.parametrize("max_cpu_time_s", [0.05], ids=["50ms"])
def test_optimizer_config_is_frozen(max_cpu_time_s: float) -> None:
    cfg = OptimizerConfig(max_cpu_time_s=max_cpu_time_s)
    with pytest.raises(AttributeError):
        cfg.max_cpu_time_s = 1.0  # type: ignore[misc]


def test_conditional_predictions_per_candidate(
    highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture
) -> None:
    """A provider returning one prediction set per candidate (as ``predict_conditional`` does): the
    agent ahead stops only if the ego keeps its lane, so the planner should not keep lane at speed."""
    from planner_demo.predictions import PredictedAgents, TieredPredictions

    class Conditional:
        name = "conditional"

        def predict(self, scene: object, budget: object, ego_plans: np.ndarray) -> TieredPredictions:
            p = ego_plans.shape[0]
            t = 0.2 * np.arange(1, 41)
            start = ego.xy + np.array([40.0, 0.0])
            moving = start + np.stack([12.0 * t, np.zeros(40)], -1)
            stopped = np.repeat(start[None], 40, axis=0)
            lateral = np.abs(ego_plans[:, -1, 1] - ego.y_m)
            means = np.where((lateral < 1.0)[:, None, None], stopped, moving)[:, None, None]
            cov = np.broadcast_to(np.eye(2) * 0.25, (p, 1, 1, 40, 2, 2)).copy()
            top = PredictedAgents(ids=np.array([1]), size_lw=np.array([[4.8, 1.9]]), probs=np.ones((p, 1, 1)),
                                  means=means, cov_m2=cov, dt_s=0.2)
            return TieredPredictions(top=top, cheap=PredictedAgents.empty(0.2, 40),
                                     cheap_is_model=np.zeros(0, dtype=bool), rows_conditional=p)

    ego = ego_on_m0(60.0, 15.0)
    scene = make_scene(ego, [(ego.x_m + 40.0, ego.y_m, 0.0, 12.0)])
    planner = PredictivePlanner(highway_graph, Conditional())
    out = planner.compute_planner_trajectory(PlannerInput(ego, scene, ROUTE, budget=1))
    assert out.fallback == ""
    assert out.predictions.conditional
    assert out.candidate_costs.shape == (len(out.candidate_labels),)
    label = out.candidate_labels[out.chosen]
    assert label.startswith("left/") or out.trajectory.speed_mps[-1] < 1.0, label
