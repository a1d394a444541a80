"""Bad planner inputs are refused naming the field; the planner never returns a non-finite plan; the
cheap tier keeps agents outside the budget in the collision terms; one cost for ranker and optimiser."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from cbp_prio.scene import Scene
from planner_demo.config import CostWeights
from planner_demo.cost import casadi_ops, plan_cost
from planner_demo.lanes import LaneGraph
from planner_demo.planner import PredictivePlanner
from planner_demo.predictions import PredictedAgents, TieredPredictions, cheap_tier, make_provider
from planner_demo.state import EgoState, PlannerInput, PlannerInputError

Fixture = Callable[..., Any]
"""A fixture factory of conftest.py."""
ROUTE = ("m0", "m1", "m2", "m3")


@pytest.mark.parametrize(
    ("field", "value"),
    [("x_m", float("nan")), ("y_m", float("inf")), ("heading_rad", float("nan")), ("speed_mps", float("-inf")),
     ("accel_mps2", float("nan")), ("curvature_1pm", float("inf")), ("time_s", float("nan"))],
    ids=["x-nan", "y-inf", "heading-nan", "speed-inf", "accel-nan", "curvature-inf", "time-nan"],
)
def test_non_finite_ego_state_names_the_field(field: str, value: float) -> None:
    kw = {"x_m": 0.0, "y_m": 0.0, "heading_rad": 0.0, "speed_mps": 5.0, field: value}
    with pytest.raises(PlannerInputError, match=f"EgoState.{field}: must be finite"):
        EgoState(**kw)


def test_mistyped_ego_and_input_fields_are_refused(make_scene: Fixture) -> None:
    with pytest.raises(PlannerInputError, match="EgoState.x_m: expected a number"):
        EgoState("1", 0.0, 0.0, 1.0)  # type: ignore[arg-type]
    with pytest.raises(PlannerInputError, match="EgoState.speed_mps: must be >= 0"):
        EgoState(0.0, 0.0, 0.0, -1.0)
    ego = EgoState(0.0, 0.0, 0.0, 5.0)
    scene = make_scene(ego, [])
    with pytest.raises(PlannerInputError, match="PlannerInput.budget"):
        PlannerInput(ego, scene, ROUTE, budget=-1)
    with pytest.raises(PlannerInputError, match="PlannerInput.budget"):
        PlannerInput(ego, scene, ROUTE, budget=True)
    with pytest.raises(PlannerInputError, match="PlannerInput.route_edges"):
        PlannerInput(ego, scene, ["m0"], budget=1)  # type: ignore[arg-type]
    with pytest.raises(PlannerInputError, match="PlannerInput.scene"):
        PlannerInput(ego, "scene", ROUTE, budget=1)  # type: ignore[arg-type]
    with pytest.raises(PlannerInputError, match="PlannerInput.ego"):
        PlannerInput((0.0, 0.0), scene, ROUTE, budget=1)  # type: ignore[arg-type]


class _NanProvider:
    """Predictions full of NaN (a broken model): the risk, the costs and the solver all see NaN."""

    name = "nan"

    def predict(self, scene: Scene, budget: object, ego_plans: np.ndarray) -> TieredPredictions:
        p, f = ego_plans.shape[:2]
        top = PredictedAgents(ids=np.array([1]), size_lw=np.array([[4.8, 1.9]]), probs=np.ones((p, 1, 1)),
                              means=np.full((p, 1, 1, f, 2), np.nan), cov_m2=np.full((p, 1, 1, f, 2, 2), np.nan),
                              dt_s=0.2)
        return TieredPredictions(top=top, cheap=PredictedAgents.empty(0.2, f), cheap_is_model=np.zeros(0, bool))


def test_planner_never_returns_a_non_finite_plan(
    highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture
) -> None:
    ego = ego_on_m0(60.0, 15.0)
    scene = make_scene(ego, [(ego.x_m + 30.0, ego.y_m, ego.heading_rad, 10.0)])
    planner = PredictivePlanner(highway_graph, _NanProvider())
    out = planner.compute_planner_trajectory(PlannerInput(ego, scene, ROUTE, budget=1))
    assert out.trajectory.is_finite()
    assert out.fallback in ("comfort_brake", "hard_brake")
    assert np.all(np.diff(out.trajectory.speed_mps) <= 1e-9)
    with pytest.raises(PlannerInputError, match="current_input"):
        planner.compute_planner_trajectory("not an input")  # type: ignore[arg-type]


def test_cheap_tier_agent_outside_the_budget_is_avoided(
    highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture
) -> None:
    """Budget 0: no agent gets the top tier, yet the stopped cars ahead (cheap tier) make the ego stop;
    a control without the cheap tier drives into them."""
    ego = ego_on_m0(60.0, 15.0)
    d = np.array([np.cos(ego.heading_rad), np.sin(ego.heading_rad)])
    left = np.array([-d[1], d[0]])
    ahead = ego.xy + 35.0 * d
    cars = [(float(x), float(y), ego.heading_rad, 0.0) for x, y in (ahead, ahead + 3.2 * left)]
    scene = make_scene(ego, cars)
    out = PredictivePlanner(highway_graph, make_provider("cv")).compute_planner_trajectory(
        PlannerInput(ego, scene, ROUTE, budget=0))
    assert out.predictions.top.num_agents == 0 and out.predictions.cheap.num_agents == 2
    assert out.trajectory.speed_mps[-1] < 0.5
    assert np.linalg.norm(out.trajectory.xy - ego.xy, axis=1).max() < 35.0 - 4.8

    class NoCheapTier:
        name = "top-only"

        def predict(self, scene: Scene, budget: object, ego_plans: np.ndarray) -> TieredPredictions:
            e = PredictedAgents.empty(0.2, ego_plans.shape[1])
            return TieredPredictions(top=e, cheap=e, cheap_is_model=np.zeros(0, bool))

    blind = PredictivePlanner(highway_graph, NoCheapTier()).compute_planner_trajectory(
        PlannerInput(ego, scene, ROUTE, budget=0))
    assert np.linalg.norm(blind.trajectory.xy - ego.xy, axis=1).max() > 35.0  # drives through them


def test_cheap_tier_mixes_marginals_and_constant_velocity(make_scene: Fixture) -> None:
    ego = EgoState(0.0, 0.0, 0.0, 10.0)
    scene = make_scene(ego, [(30.0, 0.0, 0.0, 5.0), (10.0, 3.5, 0.0, 10.0), (-50.0, 0.0, 0.0, 10.0)])
    k, f = 3, 40
    probs = np.array([[0.5, 0.3, 0.2]])
    means = np.full((1, k, f, 2), 7.0)
    cov = np.broadcast_to(np.eye(2), (1, k, f, 2, 2)).copy()
    tier, is_model = cheap_tier(scene, np.array([2]), f, np.array([3]), (probs, means, cov))
    assert tier.ids.tolist() == [1, 3] and is_model.tolist() == [False, True]
    assert tier.probs.shape == (1, 2, k)
    np.testing.assert_allclose(tier.probs[0, 0], [1.0, 0.0, 0.0])  # constant velocity, padded to K
    np.testing.assert_allclose(tier.probs[0, 1], probs[0])
    np.testing.assert_allclose(tier.means[0, 1], 7.0)
    np.testing.assert_allclose(tier.means[0, 0, 0, -1], [30.0 + 5.0 * 8.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match="cheap tier"):
        cheap_tier(scene, np.array([2]), f, np.array([3, 1]), (probs, means, cov))


def test_ranker_and_optimiser_share_one_cost() -> None:
    """The numpy value of `plan_cost` equals the CasADi expression evaluated at the same numbers."""
    import casadi as ca

    rng = np.random.default_rng(0)
    t = 20
    terms = [rng.normal(size=t) for _ in range(5)]
    extra = [rng.normal(size=t) for _ in range(3)]
    w = CostWeights()
    ref = plan_cost(w, 0.4, 33.0, *terms, curvature_rate=extra[0], lateral_accel=extra[1], stop_excess=extra[2])
    dm = [ca.DM(x).T for x in terms + extra]
    sym = plan_cost(w, 0.4, 33.0, *dm[:5], curvature_rate=dm[5], lateral_accel=dm[6], stop_excess=dm[7],
                    ops=casadi_ops())
    assert abs(float(sym) - ref) < 1e-9 * max(1.0, abs(ref))
    base = plan_cost(w, 0.2, 10.0, *terms)
    assert plan_cost(w, 0.2, 10.0, *terms, lane_change=True) == pytest.approx(base + w.lane_change)
    assert plan_cost(w, 0.2, 10.0, *terms, on_route=False) == pytest.approx(base + w.off_route)
