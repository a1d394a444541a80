"""Synthetic straight-road scenes (numpy only): benchmarks, the export's verification cases and tests.

`synthetic_scene` builds a random but valid `Scene` without any simulator or dataset: parallel
lanes along +x and a crossing road ahead of the ego, vehicles driving along the lanes at constant
velocity, about 10% pedestrians walking off-lane, some agents missing early history steps.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from cbp_prio.config import FeatureConfig
from cbp_prio.scene import Scene

_LANE_SPACING_M: Final = 3.5
_LANE_POINTS: Final = 20
_LANE_LENGTH_M: Final = 180.0


def synthetic_scene(
    num_agents: int,
    num_lanes: int | None = None,
    seed: int = 0,
    config: FeatureConfig | None = None,
    num_invalid: int = 0,
    radius_m: float = 70.0,
) -> Scene:
    """A random straight-road scene: parallel and crossing lanes, agents driving along them.

    The ego drives along +x at the origin (it is not at index 0, to exercise id mapping); other
    agents are spread over the lanes within ``radius_m`` with constant-velocity histories, about 10%
    pedestrians walking off-lane. Some agents miss early history steps.

    Args:
        num_agents: A, agents including the ego (>= 1).
        num_lanes: L lane polylines (default: 8); 0 gives a scene without map.
        seed: random seed.
        config: supplies H, F and dt (default `FeatureConfig()`).
        num_invalid: agents (not the ego) that are not observed at the current step.
        radius_m: agents are placed within this distance of the ego along the lanes.

    Returns:
        The scene, with a constant-velocity ground-truth future of F steps.
    """
    config = FeatureConfig() if config is None else config
    rng = np.random.default_rng(seed)
    A = int(num_agents)
    L = 8 if num_lanes is None else int(num_lanes)
    H, F, dt = config.history_steps, config.future_steps, config.dt_s
    half = (L + 1) // 2
    lanes = []
    for k in range(L):
        s = np.linspace(-_LANE_LENGTH_M / 2, _LANE_LENGTH_M / 2, _LANE_POINTS)
        if k < half:  # parallel to the ego's lane, alternating sides
            off = _LANE_SPACING_M * ((k + 1) // 2) * (1 if k % 2 else -1)
            lanes.append(np.stack([s, np.full_like(s, off)], axis=-1))
        else:  # crossing road ahead of the ego
            off = 25.0 + _LANE_SPACING_M * (k - half)
            lanes.append(np.stack([np.full_like(s, off), s], axis=-1))
    lane_xy = np.stack(lanes) if lanes else np.zeros((0, _LANE_POINTS, 2))

    ego = A // 2
    pos = np.zeros((A, 2))
    heading = np.zeros(A)
    speed = rng.uniform(0.0, 14.0, A)
    types = np.ones(A, dtype=np.int64)
    for i in range(A):
        if i == ego:
            speed[i] = rng.uniform(6.0, 12.0)
            continue
        u = rng.uniform(-radius_m, radius_m)
        if L and rng.random() < 0.9:
            lane = lanes[int(rng.integers(L))]
            horizontal = lane[0, 1] == lane[-1, 1]
            direction = 1.0 if rng.random() < 0.8 else -1.0
            if horizontal:
                pos[i] = (u, lane[0, 1])
                heading[i] = 0.0 if direction > 0 else np.pi
            else:
                pos[i] = (lane[0, 0], u)
                heading[i] = np.pi / 2 if direction > 0 else -np.pi / 2
        else:
            pos[i] = rng.uniform(-radius_m, radius_m, 2)
            heading[i] = rng.uniform(-np.pi, np.pi)
            types[i] = 2
            speed[i] = rng.uniform(0.0, 2.0)
    vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    t_hist = (np.arange(H) - (H - 1)) * dt
    t_fut = np.arange(1, F + 1) * dt
    history_xy = pos[:, None] + vel[:, None] * t_hist[None, :, None] + rng.normal(0.0, 0.05, (A, H, 2))
    history_xy[:, -1] = pos
    history_valid = np.ones((A, H), dtype=bool)
    late = rng.random(A) < 0.15
    late[ego] = False
    history_valid[late, : max(1, H // 2)] = False
    others = np.array([i for i in range(A) if i != ego], dtype=np.int64)
    invalid = rng.choice(others, size=min(int(num_invalid), others.size), replace=False) if others.size else others
    history_valid[invalid, -1] = False
    history = {
        "xy": history_xy,
        "heading": np.repeat(heading[:, None], H, axis=1),
        "velocity": np.repeat(vel[:, None], H, axis=1),
    }
    for v in history.values():
        v[~history_valid] = np.nan
    size = np.where((types == 2)[:, None], [[0.6, 0.6]], [[4.6, 1.9]]) * rng.uniform(0.9, 1.1, (A, 1))
    future_xy = pos[:, None] + vel[:, None] * t_fut[None, :, None]
    return Scene(
        ids=(np.arange(A, dtype=np.int64) * 7 + 3),
        types=types,
        history_xy=history["xy"],
        history_heading=history["heading"],
        history_velocity=history["velocity"],
        history_valid=history_valid,
        size_lw=size,
        ego_index=ego,
        lane_xy=lane_xy,
        lane_valid=np.ones(lane_xy.shape[:2], dtype=bool),
        dt_s=float(dt),
        future_xy=future_xy,
        future_valid=np.ones((A, F), dtype=bool),
    )
