"""Ego-frame model inputs from a `Scene`: the single feature code path of training and runtime.

Everything the network sees is built here, in numpy: agents and lanes translated and rotated to
the ego's current pose, the nearest agents kept up to ``max_agents`` (ego always at index 0), lane
polylines with a valid point within ``lane_radius_m`` of the ego cut into pieces of at most
``lane_segment_m`` and resampled to ``lane_points`` points, the nearest ``max_lanes`` pieces within
``lane_radius_m`` kept. Pieces far from the ego are never built, so the work is bounded by the
scene's caps (`cbp_prio.scene`), not by how long a lane is.

Shapes: A agents kept, H history steps, F future steps, L lane pieces kept, P points per piece.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayFloat32, NDArrayFloat64, NDArrayInt
from cbp_prio.config import AgentType, FeatureConfig, TrafficLightState
from cbp_prio.geometry import NEAR_SEARCH_MIN_PIECES, resample_polyline, wrap_angle
from cbp_prio.scene import Scene, SceneError

AGENT_FEATURES: Final = 13
"""Per history step: x, y, vx, vy (scaled), cos/sin heading, valid, type one-hot (4), length, width."""
LANE_FEATURES: Final = 9
"""Per lane point: x, y (scaled), unit direction (2), traffic-light one-hot (4), in-junction flag."""
_NUM_TYPES: Final = len(AgentType)
_LENGTH_SCALE_M: Final = 5.0
_WIDTH_SCALE_M: Final = 2.0


@dataclass(frozen=True)
class EgoFrame:
    """The ego's current pose: the origin and orientation of the feature frame.

    Attributes:
        origin_xy: (2,) ego position in the world frame [m].
        yaw_rad: ego heading in the world frame [rad].
    """

    origin_xy: NDArrayFloat
    yaw_rad: float

    @property
    def world_from_ego(self) -> NDArrayFloat:
        """(2, 2) rotation taking ego-frame vectors to world-frame vectors."""
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        return np.array([[c, -s], [s, c]])

    def to_ego(self, xy: NDArrayFloat) -> NDArrayFloat:
        """World positions (..., 2) to ego-frame positions (..., 2)."""
        rel = np.asarray(xy, dtype=np.float64) - self.origin_xy
        return _rotate(rel, self.world_from_ego)

    def to_world(self, xy: NDArrayFloat) -> NDArrayFloat:
        """Ego-frame positions (..., 2) to world positions (..., 2)."""
        return _rotate(np.asarray(xy, dtype=np.float64), self.world_from_ego.T) + self.origin_xy


def _rotate(xy: NDArrayFloat, rot: NDArrayFloat) -> NDArrayFloat:
    """``xy @ rot`` for (..., 2) points as one (N, 2) x (2, 2) product (a stack of small products costs 5x more)."""
    return (xy.reshape(-1, 2) @ rot).reshape(xy.shape)


@dataclass(frozen=True, eq=False)
class SceneFeatures:
    """Fixed-layout network inputs of one scene (ego frame, float32).

    Attributes:
        agent_history: (A, H, AGENT_FEATURES) per-step agent states.
        agent_history_valid: (A, H) bool.
        agent_xy: (A, 2) current positions [m], unscaled.
        agent_heading: (A,) current headings [rad].
        agent_speed_mps: (A,) current speeds [m/s].
        agent_type: (A,) int64 `AgentType`.
        agent_index: (A,) int64 index of each kept agent in the source scene (ego first).
        lane_points: (L, P, LANE_FEATURES) lane point features.
        lane_valid: (L, P) bool.
        frame: the ego pose the features are expressed in.
        dropped_ids: ids of agents valid now but beyond the ``max_agents`` cap.
        invalid_ids: ids of agents not observed at the current step (never in the features).
        future_xy: optional (A, F, 2) ground-truth future [m] in the ego frame.
        future_valid: optional (A, F) bool.
    """

    agent_history: NDArrayFloat32
    agent_history_valid: NDArrayBool
    agent_xy: NDArrayFloat32
    agent_heading: NDArrayFloat32
    agent_speed_mps: NDArrayFloat32
    agent_type: NDArrayInt
    agent_index: NDArrayInt
    lane_points: NDArrayFloat32
    lane_valid: NDArrayBool
    frame: EgoFrame
    dropped_ids: NDArrayInt
    invalid_ids: NDArrayInt
    future_xy: NDArrayFloat32 | None = None
    future_valid: NDArrayBool | None = None

    @property
    def num_agents(self) -> int:
        """A, agents kept (ego at index 0)."""
        return int(self.agent_index.shape[0])

    @property
    def num_lanes(self) -> int:
        """L, lane pieces kept."""
        return int(self.lane_points.shape[0])


def _ego_frame(scene: Scene) -> EgoFrame:
    """The ego's current pose: the frame every feature is expressed in."""
    ego = scene.ego_index
    return EgoFrame(
        origin_xy=np.asarray(scene.current_xy[ego], dtype=np.float64),
        yaw_rad=float(scene.history_heading[ego, -1]),
    )


def build_features(scene: Scene, config: FeatureConfig | None = None) -> SceneFeatures:
    """Translate, rotate, cap and crop a scene into network inputs.

    Args:
        scene: a validated scene with ``history_steps`` or more history states (the last
            ``config.history_steps`` are used).
        config: feature configuration (default `FeatureConfig()`).

    Returns:
        The scene's features; agent 0 is the ego.

    Raises:
        SceneError: the scene has fewer history steps than the config needs, or a different dt.
    """
    config = FeatureConfig() if config is None else config
    H = config.history_steps
    if scene.history_steps < H:
        raise SceneError(f"history_xy: scene has {scene.history_steps} history steps, model needs {H}")
    if abs(scene.dt_s - config.dt_s) > 1e-6:
        raise SceneError(f"dt_s: scene has {scene.dt_s} s, model needs {config.dt_s} s (resample the source)")
    ego = scene.ego_index
    frame = _ego_frame(scene)

    current_valid = scene.current_valid
    # invalid entries may hold anything (NaN, inf, 1e300): they are replaced before any arithmetic
    now_xy = np.where(current_valid[:, None], scene.current_xy, frame.origin_xy)
    dist = np.where(current_valid, np.linalg.norm(now_xy - frame.origin_xy, axis=1), np.inf)
    dist[ego] = -1.0
    order = np.argsort(dist, kind="stable")
    order = order[current_valid[order]]
    kept, dropped = order[: config.max_agents], order[config.max_agents :]

    hist_valid = scene.history_valid[kept, -H:]
    step_valid = hist_valid[..., None]
    xy = frame.to_ego(np.where(step_valid, scene.history_xy[kept, -H:], frame.origin_xy))
    rot = frame.world_from_ego
    vel = _rotate(np.where(step_valid, scene.history_velocity[kept, -H:], 0.0).astype(np.float64), rot)
    heading = np.where(hist_valid, scene.history_heading[kept, -H:], frame.yaw_rad).astype(np.float64) - frame.yaw_rad
    types = scene.types[kept].astype(np.int64)
    size = np.asarray(scene.size_lw[kept], dtype=np.float64)

    A = kept.shape[0]
    feats = np.zeros((A, H, AGENT_FEATURES), dtype=np.float32)
    feats[..., 0:2] = xy / config.position_scale_m
    feats[..., 2:4] = vel / config.velocity_scale_mps
    feats[..., 4] = np.cos(heading)
    feats[..., 5] = np.sin(heading)
    feats[..., 6] = 1.0
    feats[np.arange(A), :, 7 + types - 1] = 1.0
    feats[..., 11] = (size[:, 0] / _LENGTH_SCALE_M)[:, None]
    feats[..., 12] = (size[:, 1] / _WIDTH_SCALE_M)[:, None]
    feats[~hist_valid] = 0.0

    lane_points, lane_valid = _lane_features(scene, frame, config)

    future_xy = future_valid = None
    if scene.future_xy is not None and scene.future_valid is not None:
        F = config.future_steps
        fut_valid = np.zeros((A, F), dtype=bool)
        fut = np.zeros((A, F, 2), dtype=np.float32)
        n = min(F, scene.future_xy.shape[1])
        fut_valid[:, :n] = scene.future_valid[kept, :n]
        fut_world = np.where(fut_valid[:, :n, None], scene.future_xy[kept, :n], frame.origin_xy)
        fut[:, :n] = np.where(fut_valid[:, :n, None], frame.to_ego(fut_world), 0.0)
        future_xy, future_valid = fut, fut_valid

    return SceneFeatures(
        agent_history=feats,
        agent_history_valid=hist_valid.copy(),
        agent_xy=xy[:, -1].astype(np.float32),
        agent_heading=wrap_angle(heading[:, -1]).astype(np.float32),
        agent_speed_mps=np.linalg.norm(vel[:, -1], axis=-1).astype(np.float32),
        agent_type=types,
        agent_index=kept.astype(np.int64),
        lane_points=lane_points,
        lane_valid=lane_valid,
        frame=frame,
        dropped_ids=scene.ids[dropped].astype(np.int64),
        invalid_ids=scene.ids[~current_valid].astype(np.int64),
        future_xy=future_xy,
        future_valid=future_valid,
    )


def _lane_features(scene: Scene, frame: EgoFrame, config: FeatureConfig) -> tuple[NDArrayFloat32, NDArrayBool]:
    """Lane pieces near the ego as (L, P, LANE_FEATURES) features and (L, P) validity."""
    P = config.lane_points
    xy, lane_of = lane_pieces(scene, frame, config)
    if xy.shape[0] == 0:
        return np.zeros((0, P, LANE_FEATURES), np.float32), np.zeros((0, P), bool)
    piece_dist = _min_norm(xy)
    keep = np.argsort(piece_dist, kind="stable")[: config.max_lanes]
    keep = keep[piece_dist[keep] <= config.lane_radius_m]
    xy = xy[keep]
    lane_of = lane_of[keep]

    L = xy.shape[0]
    out = np.zeros((L, P, LANE_FEATURES), dtype=np.float32)
    out[..., 0:2] = xy / config.position_scale_m
    direction = np.diff(xy, axis=1)
    direction = np.concatenate([direction, direction[:, -1:]], axis=1)
    norm = np.linalg.norm(direction, axis=-1, keepdims=True)
    out[..., 2:4] = np.where(norm > 1e-6, direction / np.maximum(norm, 1e-6), 0.0)
    if scene.lane_tl_state is not None:
        tl = scene.lane_tl_state[lane_of].astype(np.int64)
        signalised = tl != TrafficLightState.NONE
        out[signalised, :, 4 + tl[signalised] - 1] = 1.0
    if scene.lane_is_intersection is not None:
        out[..., 8] = scene.lane_is_intersection[lane_of].astype(np.float32)[:, None]
    return out, np.ones((L, P), dtype=bool)


def lane_pieces(scene: Scene, frame: EgoFrame, config: FeatureConfig) -> tuple[NDArrayFloat, NDArrayInt]:
    """Every lane piece `build_features` chooses its lanes from, before its radius and ``max_lanes`` caps.

    Each lane with a valid point within ``lane_radius_m`` of the ego is cut and resampled exactly
    (bit for bit) as ``resample_polyline(valid points, lane_segment_m, lane_points,
    within_m=lane_radius_m)`` would cut it, for all lanes at once (`_resample_polylines`).

    Args:
        scene: the scene.
        frame: its ego frame.
        config: the feature config.

    Returns:
        (L', P, 2) float64 ego-frame pieces [m], lane by lane in scene order and each lane's pieces in
        arc-length order, and (L',) int64 scene lane index of each piece.
    """
    P = config.lane_points
    if scene.num_lanes == 0:
        return np.zeros((0, P, 2)), np.zeros(0, np.int64)
    all_valid = bool(scene.lane_valid.all())
    lanes_ego = frame.to_ego(scene.lane_xy if all_valid else np.where(scene.lane_valid[..., None], scene.lane_xy, 0.0))
    candidates = np.flatnonzero(_min_norm(lanes_ego, None if all_valid else scene.lane_valid) <= config.lane_radius_m)
    if candidates.size == 0:
        return np.zeros((0, P, 2)), np.zeros(0, np.int64)
    points, valid = lanes_ego[candidates], scene.lane_valid[candidates]
    count = valid.sum(axis=1)
    if not valid.all():  # each lane's valid points first, in order, then its last valid point repeated
        order = np.argsort(~valid, axis=1, kind="stable")
        points = np.take_along_axis(points, order[..., None], axis=1)
        last = points[np.arange(candidates.size), count - 1]
        points = np.where((np.arange(points.shape[1]) < count[:, None])[..., None], points, last[:, None])
    xy, row = _resample_polylines(points, count, config.lane_segment_m, P, config.lane_radius_m)
    return xy, candidates[row]


def near_lane_pieces(scene: Scene, config: FeatureConfig | None = None) -> int:
    """How many lane pieces lie within ``lane_radius_m`` of the ego: what `build_features` chooses from.

    Args:
        scene: the scene.
        config: the feature config (default `FeatureConfig()`).

    Returns:
        The number of pieces (before the ``max_lanes`` cap, which keeps the nearest of them).
    """
    config = FeatureConfig() if config is None else config
    xy, _ = lane_pieces(scene, _ego_frame(scene), config)
    return int((_min_norm(xy) <= config.lane_radius_m).sum())


def _min_norm(xy: NDArrayFloat, valid: NDArrayBool | None = None) -> NDArrayFloat:
    """(L,) distance from the origin of each row's nearest valid point of (L, M, 2) ``xy`` (inf: none valid).

    ``sqrt`` of the smallest squared norm: the same value as the smallest ``np.linalg.norm`` (sqrt is
    correctly rounded and monotone), without a square root per point.
    """
    sq = xy[..., 0] * xy[..., 0] + xy[..., 1] * xy[..., 1]
    if valid is not None:
        sq = np.where(valid, sq, np.inf)
    return np.sqrt(sq.min(axis=1, initial=np.inf))


def _resample_polylines(
    points: NDArrayFloat, count: NDArrayInt, segment_m: float, num_points: int, within_m: float
) -> tuple[NDArrayFloat, NDArrayInt]:
    """`resample_polyline` (with ``within_m``) of C polylines at once, with the same float operations.

    The arithmetic is `resample_polyline`'s, batched: per-row arc lengths (a row's cumulative sum is
    sequential, as for one polyline), the same piece bounds, and np.interp's rule written out (the
    last knot at or before a target, ``(y1 - y0) / (x1 - x0) * (x - x0) + y0``; the knot's value on a
    knot or past the last one; x1 > x0 always, so np.interp's NaN fallbacks never apply), so the pieces
    are identical, not merely close. Polylines of more than
    `NEAR_SEARCH_MIN_PIECES` pieces (over 480 m at 30 m pieces, rare: sources cut maps into short
    pieces) go through `resample_polyline` itself, whose search bounds their work to the pieces near
    the origin.

    Args:
        points: (C, M, 2) polylines [m]: row c's ``count[c]`` points first, then its last point repeated.
        count: (C,) points of each polyline (>= 1).
        segment_m: maximum piece length [m].
        num_points: P, points per piece.
        within_m: radius of `resample_polyline`'s search for the pieces near the origin.

    Returns:
        (N, P, 2) pieces and (N,) int64 row of each: row by row, each row's pieces in arc order.
    """
    C = points.shape[0]
    d = np.diff(points, axis=1)
    step = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])  # (C, M - 1) as np.linalg.norm; 0 on the padding
    arc = np.concatenate([np.zeros((C, 1)), np.cumsum(step, axis=1)], axis=1)  # (C, M)
    total = arc[:, -1]
    n_pieces = np.maximum(1, np.ceil(total / segment_m - 1e-9).astype(np.int64))
    piece_m = total / n_pieces
    long = n_pieces > NEAR_SEARCH_MIN_PIECES

    rows = np.flatnonzero(~long)
    n = n_pieces[rows]
    owner = np.repeat(rows, n)  # (N,)
    index = np.arange(owner.size) - np.repeat(np.cumsum(n) - n, n)
    lo = index * piece_m[owner]
    hi = np.where(index + 1 == n_pieces[owner], total[owner], (index + 1) * piece_m[owner])
    targets = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, num_points)  # (N, P) arc positions

    knot = np.concatenate([np.ones((C, 1), bool), step > 1e-9], axis=1)  # the points np.interp would see
    knot_row, knot_arc, knot_xy = np.nonzero(knot)[0], arc[knot], points[knot]  # row-major: sorted by (row, arc)
    end = np.cumsum(knot.sum(axis=1)) - 1  # (C,) flat index of each row's last knot
    # the last knot at or before each target: complex numbers compare lexicographically (real part = row)
    j = np.searchsorted(_row_key(knot_row, knot_arc), _row_key(np.repeat(owner, num_points), targets.ravel()),
                        side="right").reshape(targets.shape) - 1
    last = end[owner][:, None]
    j1 = np.minimum(j + 1, last)
    x0, x1 = knot_arc[j][..., None], knot_arc[j1][..., None]  # (N, P, 1)
    y0, y1 = knot_xy[j], knot_xy[j1]  # (N, P, 2)
    x = targets[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):  # x1 == x0 only at a row's last knot, replaced below
        xy = (y1 - y0) / (x1 - x0) * (x - x0) + y0
    xy = np.where((j == last)[..., None] | (x == x0), y0, xy)
    point = total[owner] < 1e-6  # a point (or zero-length polyline): one piece of repeated points
    xy[point] = points[owner[point], :1]

    if long.any():
        extra = [
            (piece, int(r))
            for r in np.flatnonzero(long)
            for piece in resample_polyline(points[r, : count[r]], segment_m, num_points, within_m=within_m)
        ]
        xy = np.concatenate([xy, np.array([p for p, _ in extra], dtype=np.float64).reshape(-1, num_points, 2)])
        owner = np.concatenate([owner, np.array([r for _, r in extra], dtype=np.int64)])
        order = np.argsort(owner, kind="stable")
        xy, owner = xy[order], owner[order]
    return xy, owner.astype(np.int64)


def _row_key(row: NDArrayInt, value: NDArrayFloat64) -> npt.NDArray[np.complex128]:
    """(K,) complex keys ``row + value j`` (built part by part, exactly) that sort by row, then value."""
    key = np.empty(row.shape, dtype=np.complex128)
    key.real = row
    key.imag = value
    return key


ENCODER_INPUTS: Final = (
    "agent_history",
    "agent_history_valid",
    "agent_valid",
    "agent_xy",
    "agent_heading",
    "lane_points",
    "lane_valid",
)
"""Names (and order) of the encoder's inputs, shared by torch training, export and runtime."""


def stack_features(
    batch: list[SceneFeatures], num_agents: int | None = None, num_lanes: int | None = None
) -> dict[str, np.ndarray]:
    """Pad and stack scene features into the network's batched input arrays.

    Args:
        batch: B scene features.
        num_agents: A to pad to (default: the largest in the batch).
        num_lanes: L to pad to (default: the largest in the batch).

    Returns:
        Arrays named as `ENCODER_INPUTS` (masks as float32) plus ``agent_speed`` (B, A),
        ``agent_type`` (B, A) int64 and, when every scene has ground truth, ``future_xy``
        (B, A, F, 2) and ``future_valid`` (B, A, F) float32. For one scene without padding the
        float arrays are views of the features' own arrays (the encoding of a scene copies nothing).
    """
    if len(batch) == 1 and num_agents in (None, batch[0].num_agents) and num_lanes in (None, batch[0].num_lanes):
        return _one_scene_inputs(batch[0])
    B = len(batch)
    A = num_agents if num_agents is not None else max(f.num_agents for f in batch)
    L = num_lanes if num_lanes is not None else max(f.lane_points.shape[0] for f in batch)
    H = batch[0].agent_history.shape[1]
    P = batch[0].lane_valid.shape[1] if batch[0].lane_valid.ndim == 2 else 0
    P = max(P, max(f.lane_points.shape[1] for f in batch))
    out: dict[str, np.ndarray] = {
        "agent_history": np.zeros((B, A, H, AGENT_FEATURES), np.float32),
        "agent_history_valid": np.zeros((B, A, H), np.float32),
        "agent_valid": np.zeros((B, A), np.float32),
        "agent_xy": np.zeros((B, A, 2), np.float32),
        "agent_heading": np.zeros((B, A), np.float32),
        "lane_points": np.zeros((B, L, P, LANE_FEATURES), np.float32),
        "lane_valid": np.zeros((B, L, P), np.float32),
        "agent_speed": np.zeros((B, A), np.float32),
        "agent_type": np.zeros((B, A), np.int64),
    }
    with_future = all(f.future_xy is not None for f in batch)
    if with_future:
        F = max(int(f.future_xy.shape[1]) for f in batch if f.future_xy is not None)
        out["future_xy"] = np.zeros((B, A, F, 2), np.float32)
        out["future_valid"] = np.zeros((B, A, F), np.float32)
    for b, f in enumerate(batch):
        a = min(A, f.num_agents)
        n_l = min(L, f.lane_points.shape[0])
        out["agent_history"][b, :a] = f.agent_history[:a]
        out["agent_history_valid"][b, :a] = f.agent_history_valid[:a]
        out["agent_valid"][b, :a] = 1.0
        out["agent_xy"][b, :a] = f.agent_xy[:a]
        out["agent_heading"][b, :a] = f.agent_heading[:a]
        out["agent_speed"][b, :a] = f.agent_speed_mps[:a]
        out["agent_type"][b, :a] = f.agent_type[:a]
        out["lane_points"][b, :n_l] = f.lane_points[:n_l]
        out["lane_valid"][b, :n_l] = f.lane_valid[:n_l]
        if with_future and f.future_xy is not None and f.future_valid is not None:
            steps = f.future_xy.shape[1]
            out["future_xy"][b, :a, :steps] = f.future_xy[:a]
            out["future_valid"][b, :a, :steps] = f.future_valid[:a]
    return out


def _one_scene_inputs(f: SceneFeatures) -> dict[str, np.ndarray]:
    """`stack_features` of one scene at its own A and L: (1, ...) views of its arrays, masks as float32."""
    out: dict[str, np.ndarray] = {
        "agent_history": f.agent_history[None],
        "agent_history_valid": f.agent_history_valid[None].astype(np.float32),
        "agent_valid": np.ones((1, f.num_agents), np.float32),
        "agent_xy": f.agent_xy[None],
        "agent_heading": f.agent_heading[None],
        "lane_points": f.lane_points[None],
        "lane_valid": f.lane_valid[None].astype(np.float32),
        "agent_speed": f.agent_speed_mps[None],
        "agent_type": f.agent_type[None],
    }
    if f.future_xy is not None and f.future_valid is not None:
        out["future_xy"] = f.future_xy[None]
        out["future_valid"] = f.future_valid[None].astype(np.float32)
    return out
