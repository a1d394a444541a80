"""Fixtures of the planner_demo tests: a small highway network and synthetic scenes on it."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.scene import Scene
from planner_demo.closed_loop import lane_graph
from planner_demo.lanes import LaneGraph
from planner_demo.scenarios import network_seed
from planner_demo.state import EgoState

AgentSpec = tuple[float, float, float, float]
"""x [m], y [m], heading [rad], speed [m/s] of an agent moving at constant velocity."""


@pytest.fixture(scope="session")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Session work folder (networks are built once)."""
    return tmp_path_factory.mktemp("planner_demo")


@pytest.fixture(scope="session")
def highway_graph(workdir: Path) -> LaneGraph:
    """Lane graph of the first highway network of the scene generator."""
    from cbp_prio.sources.sumo.networks import build_network

    net, _ = build_network(network_seed("highway", 0), workdir / "networks")
    return lane_graph(net)


@pytest.fixture()
def make_scene() -> Callable[[EgoState, Sequence[AgentSpec]], Scene]:
    """Build a scene whose agents (ego first) moved at constant velocity for the last second."""

    def build(ego: EgoState, others: Sequence[AgentSpec]) -> Scene:
        states = [(ego.x_m, ego.y_m, ego.heading_rad, ego.speed_mps), *others]
        a, h = len(states), 6
        xy = np.zeros((a, h, 2))
        heading = np.zeros((a, h))
        vel = np.zeros((a, h, 2))
        for i, (x, y, hd, v) in enumerate(states):
            t = 0.2 * (np.arange(h) - (h - 1))
            d = np.array([np.cos(hd), np.sin(hd)])
            xy[i] = np.array([x, y]) + v * t[:, None] * d
            heading[i] = hd
            vel[i] = v * d
        return Scene(
            ids=np.arange(a, dtype=np.int64), types=np.ones(a, dtype=np.int64), history_xy=xy,
            history_heading=heading, history_velocity=vel, history_valid=np.ones((a, h), dtype=bool),
            size_lw=np.tile([4.8, 1.9], (a, 1)), ego_index=0, lane_xy=np.zeros((0, 16, 2)),
            lane_valid=np.zeros((0, 16), dtype=bool), dt_s=0.2,
        )

    return build


@pytest.fixture()
def ego_on_m0(highway_graph: LaneGraph) -> Callable[[float, float], EgoState]:
    """An ego on the rightmost lane of the first main-line edge, ``s`` metres in, at ``speed``."""

    def make(s: float, speed: float) -> EgoState:
        lane = highway_graph.lane("m0_0")
        from planner_demo.lanes import interp_polyline

        pts, tan = interp_polyline(lane.shape_xy, lane.arc_m, np.array([s]))
        return EgoState(float(pts[0, 0]), float(pts[0, 1]), float(np.arctan2(tan[0, 1], tan[0, 0])), speed)

    return make
