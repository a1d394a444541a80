"""Candidate plans follow the lane graph; the prediction providers are a registry."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from cbp_prio.scene import Scene
from planner_demo.candidates import AgentsNow, generate_candidates
from planner_demo.config import CandidateConfig, VehicleLimits
from planner_demo.lanes import LaneGraph, project_on_polyline
from planner_demo.predictions import PROVIDERS, ProviderUnavailableError, make_provider
from planner_demo.state import EgoState

Fixture = Callable[..., Any]
"""A fixture factory of conftest.py."""
ROUTE = ("m0", "m1", "m2", "m3")


@pytest.mark.parametrize("speed", [0.0, 8.0, 20.0], ids=["standstill", "8mps", "20mps"])
def test_candidates_shape_and_lanes(highway_graph: LaneGraph, ego_on_m0: Fixture, speed: float) -> None:
    ego = ego_on_m0(40.0, speed)
    cands = generate_candidates(highway_graph, ego, ROUTE, AgentsNow.none(), CandidateConfig(), VehicleLimits())
    assert cands is not None
    assert 8 <= cands.num <= 32
    assert cands.xy.shape == (cands.num, 40, 2)
    assert np.isfinite(cands.xy).all()
    assert {lab.split("/")[0] for lab in cands.labels} == {"keep", "left"}  # m0 has 2 lanes, ego on the right
    lane = highway_graph.lane("m0_0")
    for keep in np.flatnonzero([lab.startswith("keep/") for lab in cands.labels]):
        offsets = [abs(project_on_polyline(lane.shape_xy, lane.arc_m, pt)[1]) for pt in cands.xy[keep]
                   if project_on_polyline(lane.shape_xy, lane.arc_m, pt)[0] < lane.length_m - 1.0]
        assert max(offsets, default=0.0) < 0.3  # keep-lane plans stay on the lane centreline
    assert (np.diff(cands.s_m, axis=1) >= -1e-9).all()  # never backwards
    assert (cands.speed_mps <= VehicleLimits().max_speed_mps + 1e-9).all()
    left = highway_graph.lane("m0_1")
    p = cands.labels.index("left/acc2")  # moves at every start speed
    blend_end = 40.0 + max(CandidateConfig().min_lane_change_m, speed * CandidateConfig().lane_change_duration_s)
    proj = [project_on_polyline(left.shape_xy, left.arc_m, pt) for pt in cands.xy[p]]
    after = [abs(off) for s, off in proj if blend_end + 1.0 < s < left.length_m - 1.0]
    assert after and max(after) < 0.3  # on the left lane's centreline once the change is done


def test_follow_profile_stays_behind_leader(highway_graph: LaneGraph, ego_on_m0: Fixture) -> None:
    ego = ego_on_m0(40.0, 15.0)
    d = np.array([np.cos(ego.heading_rad), np.sin(ego.heading_rad)])
    leader = AgentsNow(xy=(ego.xy + 25.0 * d)[None], velocity=(5.0 * d)[None], length_m=np.array([4.8]))
    cands = generate_candidates(highway_graph, ego, ROUTE, leader, CandidateConfig(), VehicleLimits())
    assert cands is not None
    p = cands.labels.index("keep/follow")
    lead_s = 25.0 + 5.0 * 0.2 * np.arange(1, 41)
    assert (cands.s_m[p] < lead_s - 4.8).all()


def test_registry_and_cv_provider(make_scene: Fixture, ego_on_m0: Fixture) -> None:
    assert {"mi", "distance", "hybrid", "all", "cheap", "cv", "combined", "combined-plans", "fast"} <= set(PROVIDERS)
    with pytest.raises(KeyError, match="known"):
        make_provider("nope")
    with pytest.raises(ValueError, match="cheap tier"):
        make_provider("cv", "psychic")
    ego = EgoState(0.0, 0.0, 0.0, 10.0)
    scene: Scene = make_scene(ego, [(30.0, 0.0, 0.0, 5.0), (10.0, 3.5, 0.0, 10.0), (-50.0, 0.0, 0.0, 10.0)])
    preds = make_provider("cv").predict(scene, 2, np.zeros((5, 40, 2)))
    assert preds.top.ids.tolist() == [2, 1]  # nearest first
    assert preds.cheap.ids.tolist() == [3]  # everyone else observed now: the cheap tier
    assert not preds.cheap_is_model.any() and preds.rows_conditional == preds.rows_marginal == 0
    assert preds.top.means.shape == (1, 2, 1, 40, 2)
    assert preds.top.cov_m2.shape == (1, 2, 1, 40, 2, 2)
    np.testing.assert_allclose(preds.top.means[0, 1, 0, -1], [30.0 + 5.0 * 8.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(preds.cheap.means[0, 0, 0, -1], [-50.0 + 10.0 * 8.0, 0.0], atol=1e-9)
    cov = preds.top.cov_m2[0, 0, 0, -1]
    assert cov[0, 0] > cov[1, 1]  # along-track uncertainty dominates for a car driving along +x
    everyone = make_provider("cv").predict(scene, None, np.zeros((5, 40, 2)))
    assert everyone.top.num_agents == 3 and everyone.cheap.num_agents == 0
    nobody = make_provider("cv").predict(scene, 0, np.zeros((5, 40, 2)))
    assert nobody.top.num_agents == 0 and sorted(nobody.cheap.ids.tolist()) == [1, 2, 3]


def test_model_providers_unavailable_without_model() -> None:
    try:
        provider = make_provider("mi")
    except ProviderUnavailableError as exc:
        assert "mi" in str(exc)
    else:  # a model is installed: the provider exists and is named
        assert provider.name == "mi"


@pytest.mark.parametrize("strategy", ["mi", "distance", "cheap", "combined", "combined-plans"])
def test_model_providers_cover_every_observed_agent(make_scene: Fixture, strategy: str) -> None:
    """Top tier conditional (P x N rows), the model's marginal for the context, constant velocity for
    agents beyond the model's agent cap: together every agent valid now, each exactly once."""
    try:
        provider = make_provider(strategy)
    except ProviderUnavailableError as exc:
        pytest.skip(f"no model: {exc}")
    ego = EgoState(0.0, 0.0, 0.0, 10.0)
    others = [(8.0 * (i % 30) - 100.0, 3.5 * (i // 30), 0.0, 8.0) for i in range(134)]  # > 128 kept agents
    scene: Scene = make_scene(ego, others)
    plans = np.stack([np.stack([10.0 * 0.2 * np.arange(1, 41), np.full(40, y)], -1) for y in (0.0, 3.5, -3.5)])
    preds = provider.predict(scene, 3, plans)
    covered = preds.covered_ids()
    assert sorted(covered.tolist()) == list(range(1, 135)) and len(set(covered.tolist())) == covered.size
    n = 0 if strategy == "cheap" else 3
    assert preds.top.num_agents == n and preds.conditional == (n > 0)
    assert preds.rows_conditional == 3 * n
    assert preds.rows_marginal == int(preds.cheap_is_model.sum()) == 127 - n  # kept agents minus ego and top
    assert (~preds.cheap_is_model).sum() == 134 - 127  # beyond the cap: constant velocity
    assert preds.rows_select >= preds.rows_marginal  # the context marginals come with select's own call
    assert np.isfinite(preds.cheap.means).all() and np.isfinite(preds.top.means).all()
