"""Synthetic scenes (numpy only): benchmarks, the export's verification cases and tests.

`synthetic_scene` builds a random but valid `Scene` without any simulator or dataset: parallel
lanes along +x and a crossing road ahead of the ego, vehicles driving along the lanes at constant
velocity, about 10% pedestrians walking off-lane, some agents missing early history steps.

`urban_scene` does the same on a city grid with as many lane pieces near the ego as recorded maps
have (hundreds within the model's lane radius): streets of several lanes per direction cut into
short pieces as map sources deliver them, signalised junctions with through and turn lanes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat64, NDArrayInt
from cbp_prio.config import FeatureConfig, TrafficLightState
from cbp_prio.features import near_lane_pieces
from cbp_prio.scene import Scene

_LANE_SPACING_M: Final = 3.5
_LANE_POINTS: Final = 20
_LANE_LENGTH_M: Final = 180.0
URBAN_BLOCK_M: Final = 60.0
"""Distance between parallel streets of `urban_scene` [m]."""
URBAN_PIECE_M: Final = 15.0
"""Longest street lane piece of `urban_scene` [m] (map sources cut lanes at every junction, crossing or
change of attribute: Argoverse 2 lane segments are mostly 10-30 m)."""
URBAN_EXTENT_M: Final = 200.0
"""Half size of `urban_scene`'s map [m]: beyond the model's lane radius, as a recorded map is."""
URBAN_MAX_LANES_PER_DIRECTION: Final = 6
_URBAN_POINTS: Final = 10
_SIDEWALK_M: Final = 2.0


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
    lane_valid = np.ones(lane_xy.shape[:2], dtype=bool)
    return _driving_scene(pos, heading, speed, types, ego, rng, config, num_invalid, lane_xy=lane_xy,
                          lane_valid=lane_valid)


@dataclass(frozen=True)
class _UrbanMap:
    """A city grid's lanes: ``xy`` (L, P, 2) [m], ``tl_state`` (L,) int64, ``junction`` (L,) bool.

    ``curb_m`` (L,) is the distance from a street piece to its sidewalk on the right [m] (NaN for the
    junction connectors); agents are put on the street pieces.
    """

    xy: NDArrayFloat64
    tl_state: NDArrayInt
    junction: NDArrayBool
    curb_m: NDArrayFloat64


def _urban_map(lanes_per_direction: int, rng: np.random.Generator) -> _UrbanMap:
    """Right-hand traffic on a grid: horizontal streets at y = j * block, vertical ones at x = (i + 1/2) * block.

    Each street has ``lanes_per_direction`` lanes each way, cut into pieces of at most `URBAN_PIECE_M`
    between junctions; each junction has a through lane per approach lane and a right and a left turn
    per approach, signalised (east-west green or yellow and north-south red, or the reverse).
    """
    k, w_lane = int(lanes_per_direction), _LANE_SPACING_M
    half = k * w_lane  # half street width: junctions span [-half, half] around a crossing
    ext = URBAN_EXTENT_M
    ys = np.arange(-np.floor(ext / URBAN_BLOCK_M), np.floor(ext / URBAN_BLOCK_M) + 1) * URBAN_BLOCK_M
    xs = ys[:-1] + URBAN_BLOCK_M / 2
    u = np.linspace(0.0, 1.0, _URBAN_POINTS)
    offset = (np.arange(k) + 0.5) * w_lane  # (k,) lane centre lines from the street's centre line

    def street(
        centres: NDArrayFloat64, crossings: NDArrayFloat64, ahead: float
    ) -> tuple[NDArrayFloat64, NDArrayFloat64]:
        """Pieces of every lane of the streets at ``centres`` (along x) between ``crossings``.

        The k lanes on the ``-ahead`` side drive towards +x, the others towards -x. Returns the
        (S * 2k * N, P, 2) pieces and the distance of each from its street's centre line [m].
        """
        bounds = np.concatenate([[-ext], crossings, [ext]])
        lo = bounds[:-1] + np.where(bounds[:-1] > -ext, half, 0.0)
        hi = bounds[1:] - np.where(bounds[1:] < ext, half, 0.0)
        n = np.maximum(1, np.ceil((hi - lo) / URBAN_PIECE_M).astype(np.int64))
        seg = np.repeat(np.arange(n.size), n)
        i = np.arange(seg.size) - np.repeat(np.cumsum(n) - n, n)
        t = lo[seg, None] + (hi - lo)[seg, None] * (i[:, None] + u) / n[seg, None]  # (N, P) along the street
        side = np.concatenate([-ahead * offset, ahead * offset])  # (2k,)
        forward = np.concatenate([np.ones(k, bool), np.zeros(k, bool)])
        along = np.where(forward[:, None, None], t, t[:, ::-1])  # (2k, N, P)
        cross = (centres[:, None] + side)[:, :, None, None]  # (S, 2k, 1, 1)
        xy = np.stack(np.broadcast_arrays(along[None], cross), axis=-1)  # (S, 2k, N, P, 2)
        away = np.broadcast_to(np.abs(side)[None, :, None], xy.shape[:3])
        return xy.reshape(-1, _URBAN_POINTS, 2), away.reshape(-1)

    # eastbound below a horizontal street's centre line; northbound right of a vertical one's (x > xc)
    horizontal, horizontal_m = street(ys, xs, 1.0)
    vertical, vertical_m = street(xs, ys, -1.0)
    vertical = vertical[..., ::-1]  # built along x with y <-> x swapped

    # junction connectors of an eastbound approach at the origin, rotated to the four approaches
    quarter = np.linspace(0.0, np.pi / 2, _URBAN_POINTS)
    through = np.stack(np.broadcast_arrays(np.linspace(-half, half, _URBAN_POINTS), -offset[:, None]), axis=-1)
    r_right = half - (k - 0.5) * w_lane  # rightmost lane -> rightmost lane of the street to the right
    right = np.stack([-half + r_right * np.sin(quarter), -half + r_right * np.cos(quarter)], axis=-1)
    r_left = half + 0.5 * w_lane  # leftmost lane -> leftmost lane of the street to the left
    left = np.stack([-half + r_left * np.sin(quarter), half - r_left * np.cos(quarter)], axis=-1)
    local = np.concatenate([through, right[None], left[None]])  # (k + 2, P, 2)
    angle = np.arange(4) * np.pi / 2
    rot = np.stack([np.stack([np.cos(angle), -np.sin(angle)], -1), np.stack([np.sin(angle), np.cos(angle)], -1)], -2)
    centre = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)  # (J, 2)
    junction = np.einsum("qij,lpj->qlpi", rot, local)[None] + centre[:, None, None, None]  # (J, 4, k + 2, P, 2)
    phase = rng.choice(np.array([TrafficLightState.GREEN, TrafficLightState.YELLOW, TrafficLightState.RED]),
                       size=centre.shape[0])
    other = np.where(phase == TrafficLightState.RED, TrafficLightState.GREEN, TrafficLightState.RED)
    states = np.where(np.arange(4)[None, :, None] % 2 == 0, phase[:, None, None], other[:, None, None])
    states = np.broadcast_to(states, junction.shape[:3]).reshape(-1)

    streets = np.concatenate([horizontal, vertical])
    lane_offset = np.concatenate([horizontal_m, vertical_m])
    curb_m = np.concatenate([half - lane_offset + _SIDEWALK_M, np.full(states.size, np.nan)])
    return _UrbanMap(
        xy=np.concatenate([streets, junction.reshape(-1, _URBAN_POINTS, 2)]),
        tl_state=np.concatenate([np.full(streets.shape[0], int(TrafficLightState.NONE)), states]).astype(np.int64),
        junction=np.isnan(curb_m),
        curb_m=curb_m,
    )


def urban_scene(
    num_agents: int,
    min_lane_pieces: int = 250,
    seed: int = 0,
    config: FeatureConfig | None = None,
    num_invalid: int = 0,
    radius_m: float = 70.0,
) -> Scene:
    """A random city-grid scene with at least ``min_lane_pieces`` lane pieces within the model's lane radius.

    The grid (`URBAN_BLOCK_M` blocks, streets cut into pieces of at most `URBAN_PIECE_M`, signalised
    junctions with through and turn lanes, `URBAN_EXTENT_M` around the ego) gets the fewest lanes per
    direction that give ``min_lane_pieces`` pieces within ``config.lane_radius_m`` of the ego as
    `cbp_prio.features.near_lane_pieces` counts them. The ego drives east mid-block (it is not at
    index 0, to exercise id mapping); vehicles drive along street lanes within ``radius_m`` of it at
    constant velocity, about 10% pedestrians walk along the sidewalks, some agents miss early history
    steps.

    Args:
        num_agents: A, agents including the ego (>= 1).
        min_lane_pieces: lane pieces wanted within the lane radius (at most what
            `URBAN_MAX_LANES_PER_DIRECTION` lanes per direction give, over 700 at the default radius).
        seed: random seed.
        config: supplies H, F, dt and the lane radius and cutting (default `FeatureConfig()`).
        num_invalid: agents (not the ego) that are not observed at the current step.
        radius_m: agents are placed within this distance of the ego.

    Returns:
        The scene, with a constant-velocity ground-truth future of F steps.

    Raises:
        ValueError: ``min_lane_pieces`` is more than the densest grid gives.
    """
    config = FeatureConfig() if config is None else config
    best = 0
    for k in range(1, URBAN_MAX_LANES_PER_DIRECTION + 1):
        scene = _urban_scene(num_agents, k, seed, config, num_invalid, radius_m)
        best = near_lane_pieces(scene, config)
        if best >= min_lane_pieces:
            return scene
    raise ValueError(
        f"urban_scene: {min_lane_pieces} lane pieces within {config.lane_radius_m:g} m asked, the densest grid "
        f"({URBAN_MAX_LANES_PER_DIRECTION} lanes per direction) gives {best}"
    )


def _urban_scene(
    num_agents: int, lanes_per_direction: int, seed: int, config: FeatureConfig, num_invalid: int, radius_m: float
) -> Scene:
    """`urban_scene` on a grid of ``lanes_per_direction`` lanes each way."""
    rng = np.random.default_rng(seed)
    grid = _urban_map(lanes_per_direction, rng)
    A = int(num_agents)
    street = np.flatnonzero(~grid.junction)
    start, end = grid.xy[street, 0], grid.xy[street, -1]
    # street pieces whose nearer end lies within the placement radius
    reach = np.minimum(np.linalg.norm(start, axis=-1), np.linalg.norm(end, axis=-1))
    near = street[reach <= radius_m]
    ego = A // 2
    pos = np.zeros((A, 2))
    pos[ego] = (0.0, -0.5 * _LANE_SPACING_M)  # the eastbound lane next to the centre line
    heading = np.zeros(A)
    speed = rng.uniform(0.0, 14.0, A)
    speed[ego] = rng.uniform(6.0, 12.0)
    types = np.ones(A, dtype=np.int64)
    walker = rng.random(A) < 0.1
    walker[ego] = False
    others = np.flatnonzero(np.arange(A) != ego)
    chosen = rng.choice(near, size=others.size)
    piece = grid.xy[chosen]  # (A - 1, P, 2)
    along = rng.random(others.size)
    a, b = piece[:, 0], piece[:, -1]
    direction = (b - a) / np.maximum(np.linalg.norm(b - a, axis=-1, keepdims=True), 1e-9)
    pos[others] = a + (b - a) * along[:, None]
    heading[others] = np.arctan2(direction[:, 1], direction[:, 0])
    # pedestrians: on the sidewalk beside their piece, walking along it either way
    right = np.stack([direction[:, 1], -direction[:, 0]], axis=-1)  # the piece's right-hand side
    ped = walker[others]
    pos[others[ped]] += right[ped] * grid.curb_m[chosen[ped], None]
    heading[others[ped]] += np.where(rng.random(int(ped.sum())) < 0.5, 0.0, np.pi)
    types[others[ped]] = 2
    speed[others[ped]] = rng.uniform(0.0, 2.0, int(ped.sum()))
    return _driving_scene(
        pos, heading, speed, types, ego, rng, config, num_invalid, lane_xy=grid.xy,
        lane_valid=np.ones(grid.xy.shape[:2], dtype=bool), lane_tl_state=grid.tl_state,
        lane_is_intersection=grid.junction,
    )


def _driving_scene(
    pos: NDArrayFloat64,
    heading: NDArrayFloat64,
    speed: NDArrayFloat64,
    types: NDArrayInt,
    ego: int,
    rng: np.random.Generator,
    config: FeatureConfig,
    num_invalid: int,
    **lanes: Any,
) -> Scene:
    """The scene of agents at (A, 2) ``pos`` keeping their ``heading`` and ``speed`` through the history and future.

    Histories get 5 cm noise, about 15% of the agents (never the ego) miss the first half of them and
    ``num_invalid`` others are not observed now; ``lanes`` are the map fields of `Scene`.
    """
    A = pos.shape[0]
    H, F, dt = config.history_steps, config.future_steps, config.dt_s
    vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    t_hist = (np.arange(H) - (H - 1)) * dt
    t_fut = np.arange(1, F + 1) * dt
    history_xy = pos[:, None] + vel[:, None] * t_hist[None, :, None] + rng.normal(0.0, 0.05, (A, H, 2))
    history_xy[:, -1] = pos
    history_valid = np.ones((A, H), dtype=bool)
    late = np.asarray(rng.random(A) < 0.15)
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
    return Scene(
        ids=(np.arange(A, dtype=np.int64) * 7 + 3),
        types=types,
        history_xy=history["xy"],
        history_heading=history["heading"],
        history_velocity=history["velocity"],
        history_valid=history_valid,
        size_lw=size,
        ego_index=ego,
        dt_s=float(dt),
        future_xy=pos[:, None] + vel[:, None] * t_fut[None, :, None],
        future_valid=np.ones((A, F), dtype=bool),
        **lanes,
    )
