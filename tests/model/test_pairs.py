"""Pair relations, the braking plan and the motion transplant: exact answers on hand-made geometry."""

from __future__ import annotations

import numpy as np
import pytest

from cbp_prio.model.pairs import (
    PAIR_TYPES,
    braking_plan,
    crossing_matrix,
    crossing_rows,
    leader_matrix,
    pair_types,
    transplant_motion,
)

F, DT = 40, 0.2


def _straight(x0: float, y0: float, speed: float, heading: float = 0.0) -> np.ndarray:
    t = np.arange(1, F + 1) * DT
    return np.stack([x0 + speed * t * np.cos(heading), y0 + speed * t * np.sin(heading)], -1)


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    # 0 follows 1 in lane y=0; 2 drives beside 0 in the next lane; 3 crosses 0's path going north;
    # 4 is far away going the other way
    xy = np.array([[0.0, 0.0], [20.0, 0.0], [1.0, 3.5], [60.0, -30.0], [0.0, 200.0]])
    heading = np.array([0.0, 0.0, 0.0, np.pi / 2, np.pi])
    speeds = [10.0, 10.0, 10.0, 10.0, 10.0]
    fut = np.stack([_straight(x, y, v, h) for (x, y), v, h in zip(xy, speeds, heading, strict=True)])
    return xy, heading, fut, np.ones((5, F), bool)


def test_leader_matrix_finds_the_in_lane_leader_only() -> None:
    xy, heading, fut, valid = _scene()
    leads = leader_matrix(xy, heading, fut, valid)
    assert leads[0, 1] and not leads[1, 0]
    assert leads.sum() == 1


def test_crossing_rows_are_the_rows_of_the_crossing_matrix() -> None:
    xy, heading, fut, valid = _scene()
    leads = leader_matrix(xy, heading, fut, valid)
    full = crossing_matrix(xy, fut, valid, leads)
    assert full[0, 3] and full[3, 0] and not full[0, 1]  # 3 crosses 0's path; the leader is not "crossing"
    rows = np.array([3, 0, 4])
    np.testing.assert_array_equal(crossing_rows(xy, fut, valid, leads, rows), full[rows])
    rng = np.random.default_rng(0)  # random clutter: equal bit for bit, not only on the hand-made case
    xy = rng.uniform(-40, 40, (12, 2))
    heading = rng.uniform(-np.pi, np.pi, 12)
    fut = xy[:, None] + np.cumsum(rng.normal(0, 1.5, (12, F, 2)), axis=1)
    valid = rng.random((12, F)) > 0.2
    leads = leader_matrix(xy, heading, fut, valid)
    rows = np.array([5, 0, 11, 5])
    expected = crossing_matrix(xy, fut, valid, leads)[rows]
    np.testing.assert_array_equal(crossing_rows(xy, fut, valid, leads, rows), expected)


def test_pair_types() -> None:
    xy, heading, fut, valid = _scene()
    types = pair_types(xy, heading, fut, valid)
    name = {(i, j): PAIR_TYPES[types[i, j]] for i in range(5) for j in range(5)}
    assert name[(0, 1)] == name[(1, 0)] == "leader_follower"
    assert name[(0, 2)] == "crossing"  # side by side in the next lane: paths within 5 m
    assert name[(0, 3)] == "crossing"  # 3's path crosses 0's at x = 60
    assert name[(0, 4)] == "other"
    assert (types == types.T).all()


def test_braking_plan_stops_after_v2_over_2a() -> None:
    path = np.concatenate([[[0.0, 0.0]], _straight(0.0, 0.0, 10.0)])
    plan = braking_plan(path, 10.0, 4.0, DT)
    assert plan.shape == (F, 2)
    np.testing.assert_allclose(plan[-1], [12.5, 0.0], atol=1e-9)  # 10^2 / (2 * 4)
    np.testing.assert_allclose(plan[0], [10.0 * DT - 2.0 * DT * DT, 0.0], atol=1e-9)
    assert (np.diff(plan[:, 0]) >= -1e-12).all()


def test_braking_plan_follows_a_curved_path() -> None:
    angle = np.linspace(0, np.pi / 2, F + 1)
    path = 50.0 * np.stack([np.sin(angle), 1 - np.cos(angle)], -1)  # quarter circle, radius 50 m
    plan = braking_plan(path, 10.0, 4.0, DT)
    np.testing.assert_allclose(np.linalg.norm(plan - [0.0, 50.0], axis=-1), 50.0, atol=0.05)


def test_braking_plan_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="decel"):
        braking_plan(np.zeros((F + 1, 2)), 5.0, 0.0, DT)


def test_transplant_motion_rotates_displacements() -> None:
    donor = _straight(5.0, 5.0, 10.0, 0.0)
    moved = transplant_motion(donor, np.array([5.0, 5.0]), 0.0, np.array([1.0, 2.0]), np.pi / 2)
    np.testing.assert_allclose(moved[-1], [1.0, 2.0 + 10.0 * F * DT], atol=1e-9)
