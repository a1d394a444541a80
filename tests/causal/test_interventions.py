"""Each intervention kind changes the ego's future as intended (on the hand-built scenario of conftest.py)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libsumo")

from cbp_prio.scene import Scene  # noqa: E402
from cbp_prio.sources.sumo.counterfactual import CounterfactualRecord, Intervention  # noqa: E402


def _branch(rec: CounterfactualRecord, kind: Intervention) -> int:
    hits = np.flatnonzero(rec.kind == kind)
    assert hits.size == 1, f"{kind.name} missing from {rec.kind}"
    return int(hits[0])


def _path_length(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


def test_scenario_scenes(scenario: dict[int, tuple[Scene, CounterfactualRecord]]) -> None:
    assert {1, 2, 3} <= set(scenario)
    scene, rec = scenario[1]
    assert scene.ids.tolist()[:2] == [1, 2] and 3 in scene.ids.tolist()
    assert scene.ids[rec.follower_index] == 2 and rec.follower_gap_m < 30.0
    assert rec.probe_ids.tolist() == [4]


def test_brake_stops_the_ego(scenario: dict[int, tuple[Scene, CounterfactualRecord]]) -> None:
    scene, rec = scenario[1]
    b = _branch(rec, Intervention.BRAKE)
    assert rec.query_speed_mps[0, -1] > 10.0 and rec.query_speed_mps[b, -1] == 0.0
    assert _path_length(rec.future_xy[b, 0]) < 0.5 * _path_length(rec.future_xy[0, 0])


def test_accelerate_drives_the_ego_farther(scenario: dict[int, tuple[Scene, CounterfactualRecord]]) -> None:
    scene, rec = scenario[1]
    b = _branch(rec, Intervention.ACCELERATE)
    assert rec.query_speed_mps[b, -1] > rec.query_speed_mps[0, -1] + 1.5
    assert _path_length(rec.future_xy[b, 0]) > _path_length(rec.future_xy[0, 0]) + 10.0


def test_lane_change_moves_the_ego_to_the_left_lane(scenario: dict[int, tuple[Scene, CounterfactualRecord]]) -> None:
    scene, rec = scenario[1]
    b = _branch(rec, Intervention.LANE_CHANGE_LEFT)
    assert (rec.query_lane_index[0] == 0).all()
    assert (rec.query_lane_index[b, 10:15] == 1).all()
    lateral = rec.future_xy[b, 0, 10:15, 1] - rec.future_xy[0, 0, 10:15, 1]
    assert (lateral > 2.5).all()  # left of the direction of travel (+x): +y, a lane width


def test_stop_before_junction_on_a_single_lane(scenario: dict[int, tuple[Scene, CounterfactualRecord]]) -> None:
    scene, rec = scenario[3]
    b = _branch(rec, Intervention.STOP_BEFORE_JUNCTION)
    assert rec.future_xy[0, 0, -1, 0] > 200.0  # factually it passes the junction at x = 200 m
    assert rec.query_speed_mps[b, -1] < 0.1 and 150.0 < rec.future_xy[b, 0, -1, 0] < 200.0


def test_removal_of_the_follower(scenario: dict[int, tuple[Scene, CounterfactualRecord]]) -> None:
    scene, rec = scenario[1]
    j = int(np.flatnonzero(scene.ids == 2)[0])
    b = int(np.flatnonzero((rec.kind == Intervention.REMOVE) & (rec.agent == j))[0])
    assert not rec.future_valid[b, j].any()
    np.testing.assert_array_equal(rec.future_xy[b, 0], rec.future_xy[0, 0])  # the leader ignores its follower
