"""Ego-frame features: transform, invariance, agent cap, lane cropping, vectorised lane pieces, future."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Final

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbp_prio.config import AgentType, FeatureConfig, TrafficLightState
from cbp_prio.features import (
    AGENT_FEATURES,
    LANE_FEATURES,
    EgoFrame,
    SceneFeatures,
    build_features,
    lane_pieces,
    near_lane_pieces,
    stack_features,
)
from cbp_prio.geometry import NEAR_SEARCH_MIN_PIECES, resample_polyline
from cbp_prio.scene import Scene, SceneError

pytestmark = pytest.mark.runtime  # numpy + onnxruntime + hypothesis only: also runs in `make test-runtime`

DEG = np.pi / 180.0


def _rigid(kwargs: dict[str, Any], yaw_rad: float, shift_xy: tuple[float, float]) -> dict[str, Any]:
    """The same scene rotated by ``yaw_rad`` about the origin and then shifted by ``shift_xy``."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    rot = np.array([[c, -s], [s, c]])
    shift = np.asarray(shift_xy)
    out = dict(kwargs)
    for name in ("history_xy", "lane_xy", "future_xy"):
        out[name] = kwargs[name] @ rot.T + shift
    out["history_velocity"] = kwargs["history_velocity"] @ rot.T
    out["history_heading"] = kwargs["history_heading"] + yaw_rad
    return out


def _line_agents(
    positions: list[tuple[float, float]], valid_now: list[bool] | None = None, ego_index: int = 0
) -> Scene:
    """Static agents (H=6) at fixed positions, all vehicles, ids 100, 101, ..."""
    A, H = len(positions), 6
    xy = np.repeat(np.asarray(positions, dtype=np.float64)[:, None], H, axis=1)
    valid = np.ones((A, H), dtype=bool)
    if valid_now is not None:
        valid[:, -1] = valid_now
    return Scene(
        ids=np.arange(100, 100 + A, dtype=np.int64),
        types=np.ones(A, np.int64),
        history_xy=xy,
        history_heading=np.zeros((A, H)),
        history_velocity=np.zeros((A, H, 2)),
        history_valid=valid,
        size_lw=np.tile([4.5, 2.0], (A, 1)),
        ego_index=ego_index,
        lane_xy=np.zeros((0, 4, 2)),
        lane_valid=np.zeros((0, 4), bool),
        dt_s=0.2,
    )


def _lane_scene(lanes: list[np.ndarray], ego_xy: tuple[float, float] = (0.0, 0.0)) -> Scene:
    P = max(len(lane) for lane in lanes)
    lane_xy = np.zeros((len(lanes), P, 2))
    lane_valid = np.zeros((len(lanes), P), dtype=bool)
    for i, lane in enumerate(lanes):
        lane_xy[i, : len(lane)] = lane
        lane_valid[i, : len(lane)] = True
    H = 6
    return Scene(
        ids=np.array([0], np.int64),
        types=np.array([1], np.int64),
        history_xy=np.tile(np.asarray(ego_xy, dtype=np.float64), (1, H, 1)),
        history_heading=np.zeros((1, H)),
        history_velocity=np.zeros((1, H, 2)),
        history_valid=np.ones((1, H), bool),
        size_lw=np.array([[4.5, 2.0]]),
        ego_index=0,
        lane_xy=lane_xy,
        lane_valid=lane_valid,
        dt_s=0.2,
        lane_tl_state=np.arange(len(lanes), dtype=np.int64) % 4,
        lane_is_intersection=np.arange(len(lanes)) % 2 == 1,
    )


def _straight(x0: float, x1: float, y: float, n: int = 5) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.full(n, y)], axis=-1)


# ---------------------------------------------------------------- ego frame


def test_ego_first_at_origin_facing_plus_x(scene_factory: Callable[..., Scene]) -> None:
    scene = scene_factory()
    heading = scene.history_heading.copy()
    heading[1] = 0.7  # ego (index 1) turned 40 degrees
    scene = scene_factory(history_heading=heading)
    f = build_features(scene)
    assert isinstance(f, SceneFeatures)
    assert f.agent_index[0] == scene.ego_index == 1
    np.testing.assert_allclose(f.agent_xy[0], [0.0, 0.0], atol=1e-6)
    assert f.agent_heading[0] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(f.agent_history[0, -1, 4:6], [1.0, 0.0], atol=1e-6)  # cos, sin
    np.testing.assert_allclose(f.frame.origin_xy, scene.current_xy[1])
    assert f.frame.yaw_rad == pytest.approx(0.7)


def test_layout_scaling_and_masks(small_scene: Scene) -> None:
    cfg = FeatureConfig()
    f = build_features(small_scene, cfg)
    A, H = 3, cfg.history_steps
    assert f.agent_history.shape == (A, H, AGENT_FEATURES)
    assert f.agent_history.dtype == np.float32
    assert f.lane_points.shape[1:] == (cfg.lane_points, LANE_FEATURES)
    np.testing.assert_array_equal(f.agent_index, [1, 0, 2])  # ego, then by distance
    # Ego drives +x at 8 m/s with heading 0: scaled velocity (8/15, 0).
    np.testing.assert_allclose(f.agent_history[0, -1, 2:4], [8.0 / cfg.velocity_scale_mps, 0.0], atol=1e-6)
    # Agent 0 is 7 m ahead and 3 m left of the ego at the current step.
    np.testing.assert_allclose(f.agent_xy[1], [7.0, 3.0], atol=1e-5)
    np.testing.assert_allclose(f.agent_history[1, -1, 0:2], [7.0 / 50.0, 3.0 / 50.0], atol=1e-6)
    # Type one-hot, size.
    np.testing.assert_array_equal(f.agent_history[2, -1, 7:11], [0, 1, 0, 0])  # pedestrian
    np.testing.assert_allclose(f.agent_history[1, -1, 11:13], [4.5 / 5.0, 2.0 / 2.0], atol=1e-6)
    # The pedestrian is missing at step 0: its row is all zeros (NaN never leaks).
    assert not f.agent_history_valid[2, 0]
    np.testing.assert_array_equal(f.agent_history[2, 0], np.zeros(AGENT_FEATURES))
    assert np.isfinite(f.agent_history).all()
    np.testing.assert_array_equal(f.agent_history[:, :, 6], f.agent_history_valid.astype(np.float32))


def test_ego_frame_round_trip() -> None:
    frame = EgoFrame(origin_xy=np.array([3.0, -2.0]), yaw_rad=1.1)
    pts = np.random.default_rng(0).normal(size=(7, 4, 2)) * 30
    np.testing.assert_allclose(frame.to_world(frame.to_ego(pts)), pts, atol=1e-9)
    np.testing.assert_allclose(frame.to_ego(frame.origin_xy), [0.0, 0.0], atol=1e-12)
    ahead = frame.origin_xy + 5.0 * np.array([np.cos(1.1), np.sin(1.1)])
    np.testing.assert_allclose(frame.to_ego(ahead), [5.0, 0.0], atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(
    yaw=st.floats(-np.pi, np.pi),
    dx=st.floats(-5000.0, 5000.0),
    dy=st.floats(-5000.0, 5000.0),
)
def test_rotated_translated_scene_gives_identical_features(
    scene_kwargs_factory: Callable[[], dict[str, Any]], yaw: float, dx: float, dy: float
) -> None:
    kwargs = scene_kwargs_factory()
    base = build_features(Scene(**kwargs))
    moved = build_features(Scene(**_rigid(kwargs, yaw, (dx, dy))))
    np.testing.assert_array_equal(moved.agent_index, base.agent_index)
    np.testing.assert_allclose(moved.agent_history, base.agent_history, atol=2e-5)
    np.testing.assert_allclose(moved.agent_xy, base.agent_xy, atol=2e-4)
    np.testing.assert_allclose(np.angle(np.exp(1j * (moved.agent_heading - base.agent_heading))), 0.0, atol=1e-5)
    np.testing.assert_allclose(moved.lane_points, base.lane_points, atol=2e-5)
    np.testing.assert_array_equal(moved.lane_valid, base.lane_valid)
    assert moved.future_xy is not None and base.future_xy is not None
    np.testing.assert_allclose(moved.future_xy, base.future_xy, atol=2e-4)
    np.testing.assert_array_equal(moved.future_valid, base.future_valid)


# ---------------------------------------------------------------- agent selection


@pytest.mark.parametrize(
    ("max_agents", "kept", "dropped"),
    [
        pytest.param(5, [2, 3, 1, 4, 0], [], id="no-cap"),
        pytest.param(3, [2, 3, 1], [104, 100], id="cap-3"),
        pytest.param(1, [2], [103, 101, 104, 100], id="ego-only"),
    ],
)
def test_nearest_agent_cap_keeps_nearest_and_reports_dropped(
    max_agents: int, kept: list[int], dropped: list[int]
) -> None:
    # Ego is agent 2 at (10, 0); distances: agent 3 -> 1 m, 1 -> 5 m, 4 -> 20 m, 0 -> 40 m.
    scene = _line_agents([(50.0, 0.0), (10.0, 5.0), (10.0, 0.0), (9.0, 0.0), (-10.0, 0.0)], ego_index=2)
    f = build_features(scene, FeatureConfig(max_agents=max_agents))
    np.testing.assert_array_equal(f.agent_index, kept)
    np.testing.assert_array_equal(f.dropped_ids, dropped)
    assert f.invalid_ids.size == 0
    assert f.num_agents == len(kept)


def test_ego_stays_first_even_when_another_agent_shares_its_position() -> None:
    scene = _line_agents([(0.0, 0.0), (0.0, 0.0)], ego_index=1)
    f = build_features(scene)
    np.testing.assert_array_equal(f.agent_index, [1, 0])


def test_agents_absent_now_are_reported_and_excluded() -> None:
    scene = _line_agents([(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0)], valid_now=[True, False, True, False])
    f = build_features(scene, FeatureConfig(max_agents=2))
    np.testing.assert_array_equal(f.agent_index, [0, 2])
    np.testing.assert_array_equal(np.sort(f.invalid_ids), [101, 103])
    assert f.dropped_ids.size == 0  # absent agents are invalid, not dropped


def test_ego_alone_gives_one_agent_and_no_lanes() -> None:
    f = build_features(_line_agents([(4.0, 2.0)]))
    assert f.num_agents == 1
    assert f.lane_points.shape == (0, FeatureConfig().lane_points, LANE_FEATURES)
    assert f.lane_valid.shape == (0, FeatureConfig().lane_points)
    assert f.dropped_ids.size == 0 and f.invalid_ids.size == 0


# ---------------------------------------------------------------- lanes


def test_lane_cropping_by_radius() -> None:
    near = _straight(-10.0, 10.0, 5.0)
    mid = _straight(-10.0, 10.0, 50.0)
    far = _straight(-10.0, 10.0, 200.0)
    f = build_features(_lane_scene([far, near, mid]), FeatureConfig(lane_radius_m=80.0))
    assert f.lane_points.shape[0] == 2
    ys = f.lane_points[:, 0, 1] * FeatureConfig().position_scale_m
    np.testing.assert_allclose(ys, [5.0, 50.0], atol=1e-4)  # nearest first, far lane dropped
    assert f.lane_valid.all()


def test_lane_cap_keeps_the_nearest_pieces() -> None:
    lanes = [_straight(-10.0, 10.0, y) for y in (30.0, 2.0, 60.0, 10.0)]
    cfg = FeatureConfig(max_lanes=2)
    f = build_features(_lane_scene(lanes), cfg)
    np.testing.assert_allclose(f.lane_points[:, 0, 1] * cfg.position_scale_m, [2.0, 10.0], atol=1e-4)


def test_a_long_lane_is_cut_and_far_pieces_cropped() -> None:
    lane = _straight(0.0, 300.0, 0.0, n=31)  # 300 m, ten 30 m pieces, ego at x=0
    cfg = FeatureConfig(lane_radius_m=80.0, lane_segment_m=30.0)
    f = build_features(_lane_scene([lane]), cfg)
    xs = f.lane_points[..., 0] * cfg.position_scale_m
    assert f.lane_points.shape[0] == 3  # pieces starting at 0, 30, 60 m are within 80 m
    np.testing.assert_allclose(xs[:, 0], [0.0, 30.0, 60.0], atol=1e-3)
    np.testing.assert_allclose(xs[:, -1] - xs[:, 0], 30.0, atol=1e-3)


def test_lane_direction_traffic_light_and_junction_features() -> None:
    # Lane i has tl state i % 4 and is a junction lane when i is odd (see _lane_scene).
    lanes = [_straight(-10.0, 10.0, y) for y in (1.0, 2.0, 3.0, 4.0)]
    f = build_features(_lane_scene(lanes))
    np.testing.assert_allclose(f.lane_points[:, :, 2:4], np.tile([1.0, 0.0], (4, 16, 1)), atol=1e-6)
    one_hot = f.lane_points[:, 0, 4:8]
    expected = np.zeros((4, 4), np.float32)
    for lane, state in enumerate(
        [TrafficLightState.NONE, TrafficLightState.GREEN, TrafficLightState.YELLOW, TrafficLightState.RED]
    ):
        if state != TrafficLightState.NONE:
            expected[lane, int(state) - 1] = 1.0
    np.testing.assert_array_equal(one_hot, expected)
    np.testing.assert_array_equal(f.lane_points[:, 0, 8], [0.0, 1.0, 0.0, 1.0])


def test_invalid_lane_points_are_ignored() -> None:
    lane = _straight(-10.0, 10.0, 3.0, n=5)
    scene = _lane_scene([lane])
    lane_xy = scene.lane_xy.copy()
    lane_valid = scene.lane_valid.copy()
    lane_xy[0, 4] = np.nan
    lane_valid[0, 4] = False
    kwargs = scene.to_arrays()
    kwargs.update(lane_xy=lane_xy, lane_valid=lane_valid)
    f = build_features(Scene(**kwargs))
    xs = f.lane_points[0, :, 0] * 50.0
    np.testing.assert_allclose([xs[0], xs[-1]], [-10.0, 5.0], atol=1e-4)
    assert np.isfinite(f.lane_points).all()


# ---------------------------------------------------------------- history and dt checks


def test_history_shorter_than_config_raises(scene_kwargs: dict[str, Any]) -> None:
    kw = scene_kwargs
    short = {k: (v[:, -4:] if k.startswith("history_") else v) for k, v in kw.items()}
    scene = Scene(**short)
    with pytest.raises(SceneError, match=r"^history_xy: scene has 4 history steps, model needs 6"):
        build_features(scene)
    assert build_features(scene, FeatureConfig(history_steps=4)).agent_history.shape[1] == 4


def test_longer_history_uses_the_last_steps(scene_factory: Callable[..., Scene]) -> None:
    f = build_features(scene_factory(), FeatureConfig(history_steps=3))
    assert f.agent_history.shape[1] == 3
    np.testing.assert_allclose(f.agent_xy[0], [0.0, 0.0], atol=1e-6)


def test_dt_mismatch_raises(scene_factory: Callable[..., Scene]) -> None:
    with pytest.raises(SceneError, match=r"^dt_s: scene has 0.1 s, model needs 0.2 s"):
        build_features(scene_factory(dt_s=0.1))


# ---------------------------------------------------------------- future


def test_future_transformed_consistently(small_scene: Scene) -> None:
    cfg = FeatureConfig(future_steps=6)  # longer than the scene's 4 future steps: padded invalid
    f = build_features(small_scene, cfg)
    assert f.future_xy is not None and f.future_valid is not None
    assert f.future_xy.shape == (3, 6, 2) and f.future_valid.shape == (3, 6)
    assert small_scene.future_xy is not None and small_scene.future_valid is not None
    src_valid = small_scene.future_valid[f.agent_index]
    np.testing.assert_array_equal(f.future_valid[:, :4], src_valid)
    assert not f.future_valid[:, 4:].any()
    world = small_scene.future_xy[f.agent_index]
    np.testing.assert_allclose(f.future_xy[:, :4][src_valid], f.frame.to_ego(world)[src_valid], atol=1e-5)
    np.testing.assert_allclose(f.frame.to_world(f.future_xy[:, :4])[src_valid], world[src_valid], atol=1e-4)
    np.testing.assert_array_equal(f.future_xy[~f.future_valid], 0.0)  # includes the NaN entry
    # Ego keeps driving straight ahead at 8 m/s: future at (1.6, 0), (3.2, 0), ...
    np.testing.assert_allclose(f.future_xy[0, :4], [[1.6, 0], [3.2, 0], [4.8, 0], [6.4, 0]], atol=1e-5)


def test_future_cut_to_config_steps(small_scene: Scene) -> None:
    f = build_features(small_scene, FeatureConfig(future_steps=2))
    assert f.future_xy is not None and f.future_xy.shape == (3, 2, 2)


def test_no_future_in_scene_gives_none(scene_factory: Callable[..., Scene]) -> None:
    f = build_features(scene_factory(future_xy=None, future_valid=None))
    assert f.future_xy is None and f.future_valid is None


def test_all_agent_types_one_hot() -> None:
    scene = _line_agents([(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0)])
    kwargs = scene.to_arrays()
    kwargs["types"] = np.array([int(t) for t in AgentType], np.int64)
    f = build_features(Scene(**kwargs))
    np.testing.assert_array_equal(f.agent_history[:, -1, 7:11], np.eye(4, dtype=np.float32))


def test_a_lane_of_20000_km_is_cropped_cheaply() -> None:
    # one 2-point lane 2e7 m long (the position cap) must not build 6.7e5 pieces (seconds and GBs)
    import time

    long_lane = np.array([[-5.0, 0.0], [2e7, 0.0]])
    short = np.array([[-5.0, 0.0], [200.0, 0.0]])
    t0 = time.perf_counter()
    f_long = build_features(_lane_scene([long_lane]))
    elapsed_s = time.perf_counter() - t0
    f_short = build_features(_lane_scene([short]))
    assert elapsed_s < 0.5
    near = f_long.lane_points.shape[0]
    assert 1 <= near <= 4
    # the pieces near the ego lie on the same line as those of a short lane through the same points
    np.testing.assert_allclose(f_long.lane_points[..., 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(f_long.lane_points[..., 2:4], f_short.lane_points[:1, :, 2:4].repeat(near, 0))


@pytest.mark.parametrize("junk", [np.nan, np.inf, 1e300], ids=["nan", "inf", "1e300"])
def test_junk_under_false_masks_is_never_read(scene_kwargs: dict[str, Any], junk: float) -> None:
    import warnings

    reference = build_features(Scene(**scene_kwargs))
    kw = dict(scene_kwargs)
    for name, mask in [
        ("history_xy", "history_valid"),
        ("history_heading", "history_valid"),
        ("history_velocity", "history_valid"),
        ("future_xy", "future_valid"),
    ]:
        kw[name] = np.array(kw[name], dtype=np.float64)
        kw[name][~kw[mask]] = junk
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow/invalid-value warnings either
        f = build_features(Scene(**kw))
    np.testing.assert_array_equal(f.agent_history, reference.agent_history)
    assert f.future_xy is not None and reference.future_xy is not None
    np.testing.assert_array_equal(f.future_xy, reference.future_xy)


# ---------------------------------------------------------------- vectorised lane pieces


_PIECE_TOL: Final = {"rtol": 1e-14, "atol": 1e-9}
"""Vectorised vs lane-by-lane pieces [m]."""


def _reference_lane_pieces(scene: Scene, config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """The pieces lane by lane with `resample_polyline`, the way the feature code cut them one lane at a time."""
    frame = build_features(scene, config).frame
    lanes_ego = frame.to_ego(np.where(scene.lane_valid[..., None], scene.lane_xy, 0.0))
    near = np.where(scene.lane_valid, np.linalg.norm(lanes_ego, axis=-1), np.inf).min(axis=1)
    pieces, owner = [], []
    for lane in np.flatnonzero(near <= config.lane_radius_m):
        pts = lanes_ego[lane][scene.lane_valid[lane]]
        for piece in resample_polyline(pts, config.lane_segment_m, config.lane_points, within_m=config.lane_radius_m):
            pieces.append(piece)
            owner.append(lane)
    P = config.lane_points
    return (np.stack(pieces) if pieces else np.zeros((0, P, 2))), np.asarray(owner, dtype=np.int64)


def _random_lanes(rng: np.random.Generator, num_lanes: int, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(L, M, 2) lanes mixing ordinary, repeated, nearly repeated and long steps, some lanes a single point.

    Each lane has its own step scale (3e-8 m: a lane shorter than 1e-6 m whose points are still distinct;
    1e-10 m: points closer than resample_polyline's 1e-9 m duplicate threshold), and some steps are 0.
    """
    start = rng.uniform(-90.0, 90.0, (num_lanes, 1, 2))
    scale = rng.choice([1e-10, 3e-8, 3.0, 20.0, 60.0], (num_lanes, 1, 1))
    step = rng.normal(0.0, 1.0, (num_lanes, num_points, 2)) * scale * (rng.random((num_lanes, num_points, 1)) < 0.8)
    step[:, 0] = 0.0
    lanes = start + np.cumsum(step, axis=1)
    lanes[rng.random(num_lanes) < 0.1] = start[:1]  # a lane that is one point
    valid = rng.random((num_lanes, num_points)) < 0.8
    return np.where(valid[..., None], lanes, np.nan), valid


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    num_lanes=st.integers(1, 12),
    num_points=st.integers(1, 12),
    segment_m=st.sampled_from([2.0, 7.5, 30.0]),
    lane_points=st.sampled_from([2, 5, 16]),
    radius_m=st.sampled_from([25.0, 80.0]),
    yaw=st.floats(-np.pi, np.pi),
)
def test_lane_pieces_are_resample_polyline_of_each_lane(
    seed: int, num_lanes: int, num_points: int, segment_m: float, lane_points: int, radius_m: float, yaw: float
) -> None:
    """All lanes at once give the same pieces, in the same order, as `resample_polyline` lane by lane.

    Equal bit for bit on x86-64; `_PIECE_TOL` leaves room for a platform whose np.interp fuses a
    multiply-add.

    Covers invalid points between valid ones, repeated and nearly repeated points, one-point lanes,
    lanes cut into more than `NEAR_SEARCH_MIN_PIECES` pieces (2 m pieces) and far lanes.
    """
    rng = np.random.default_rng(seed)
    lane_xy, lane_valid = _random_lanes(rng, num_lanes, num_points)
    base = _lane_scene([np.zeros((1, 2))])
    kwargs = base.to_arrays()
    kwargs.update(lane_xy=lane_xy, lane_valid=lane_valid, lane_tl_state=None, lane_is_intersection=None,
                  history_heading=np.full_like(base.history_heading, yaw))
    scene = Scene(**kwargs)
    cfg = FeatureConfig(lane_segment_m=segment_m, lane_points=lane_points, lane_radius_m=radius_m)
    xy, lane_of = lane_pieces(scene, build_features(scene, cfg).frame, cfg)
    ref_xy, ref_lane = _reference_lane_pieces(scene, cfg)
    np.testing.assert_array_equal(lane_of, ref_lane)
    np.testing.assert_allclose(xy, ref_xy, **_PIECE_TOL)


def test_lane_pieces_of_a_lane_longer_than_the_near_search_threshold() -> None:
    # 0.5 km in 2 m pieces (250 > NEAR_SEARCH_MIN_PIECES) beside a short lane: the long one goes through
    # resample_polyline's near search, the order stays lane by lane
    lanes = [_straight(-250.0, 250.0, 1.0, n=11), _straight(-5.0, 5.0, 2.0), _straight(-40.0, 40.0, 3.0, n=3)]
    scene = _lane_scene(lanes)
    cfg = FeatureConfig(lane_segment_m=2.0)
    assert np.ceil(500.0 / cfg.lane_segment_m) > NEAR_SEARCH_MIN_PIECES
    xy, lane_of = lane_pieces(scene, build_features(scene, cfg).frame, cfg)
    ref_xy, ref_lane = _reference_lane_pieces(scene, cfg)
    np.testing.assert_array_equal(lane_of, ref_lane)
    np.testing.assert_allclose(xy, ref_xy, **_PIECE_TOL)
    assert np.all(np.diff(lane_of) >= 0) and set(lane_of.tolist()) == {0, 1, 2}


def test_near_lane_pieces_counts_what_the_lane_cap_chooses_from() -> None:
    lane = _straight(0.0, 300.0, 0.0, n=31)  # ten 30 m pieces, three within 80 m of the ego at x=0
    far = _straight(-10.0, 10.0, 200.0)
    scene = _lane_scene([lane, far])
    cfg = FeatureConfig(max_lanes=2)
    assert near_lane_pieces(scene, cfg) == 3
    assert build_features(scene, cfg).lane_points.shape[0] == 2  # the cap keeps the nearest two of them
    assert near_lane_pieces(_line_agents([(0.0, 0.0)])) == 0


def test_one_scene_inputs_are_views_equal_to_the_padded_layout(small_scene: Scene) -> None:
    f = build_features(small_scene)
    one = stack_features([f])
    padded = stack_features([f], num_agents=f.num_agents + 2, num_lanes=f.lane_points.shape[0] + 1)
    assert one.keys() == padded.keys()
    A, L = f.num_agents, f.lane_points.shape[0]
    for key, value in one.items():
        assert value.dtype == padded[key].dtype and value.shape[0] == 1, key
        crop = padded[key][:, :L] if key.startswith("lane") else padded[key][:, :A]
        np.testing.assert_array_equal(value, crop, err_msg=key)
    assert np.shares_memory(one["agent_history"], f.agent_history)
    assert np.shares_memory(one["lane_points"], f.lane_points)


def test_lane_pieces_follow_np_interp_where_the_arc_length_stops_growing() -> None:
    # 1.7e7 m along x, then a 1.5e-9 m step along y: a point resample_polyline keeps (> 1e-9 m) whose arc
    # length rounds to the previous one (float64 spacing 3.7e-9 m there): two knots at the same arc, of
    # which np.interp interpolates from the later
    lane = np.array([[-1.0, 0.0], [1.7e7, 0.0], [1.7e7, 1.5e-9], [1.7e7, 5.0]])
    arc = np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=1))
    assert arc[1] == arc[0]
    scene = _lane_scene([lane])
    cfg = FeatureConfig(lane_segment_m=1.1e6, lane_radius_m=80.0)  # 16 pieces: the batched path
    xy, lane_of = lane_pieces(scene, build_features(scene, cfg).frame, cfg)
    ref_xy, ref_lane = _reference_lane_pieces(scene, cfg)
    np.testing.assert_array_equal(lane_of, ref_lane)
    np.testing.assert_allclose(xy, ref_xy, **_PIECE_TOL)
