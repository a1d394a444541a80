"""Plane geometry: angle wrapping and polyline resampling (`cbp_prio.geometry`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbp_prio.geometry import resample_polyline, wrap_angle

pytestmark = pytest.mark.runtime  # numpy + hypothesis only: also runs in `make test-runtime`

# ---------------------------------------------------------------- wrap_angle


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        pytest.param(0.0, 0.0, id="zero"),
        pytest.param(math.pi, -math.pi, id="pi-maps-to-minus-pi"),
        pytest.param(-math.pi, -math.pi, id="minus-pi-kept"),
        pytest.param(3 * math.pi / 2, -math.pi / 2, id="three-quarter-turn"),
        pytest.param(-3 * math.pi / 2, math.pi / 2, id="minus-three-quarter-turn"),
        pytest.param(7.0, 7.0 - 2 * math.pi, id="above-one-turn"),
        pytest.param(-20.0, -20.0 + 6 * math.pi, id="three-turns-below"),
    ],
)
def test_wrap_angle_exact_cases(angle: float, expected: float) -> None:
    got = wrap_angle(angle)
    assert isinstance(got, float)
    assert got == pytest.approx(expected, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(angles=st.lists(st.floats(-1e4, 1e4), min_size=1, max_size=20))
def test_wrap_angle_array_range_and_same_direction(angles: list[float]) -> None:
    a = np.asarray(angles, dtype=np.float64)
    w = wrap_angle(a)
    assert w.shape == a.shape and w.dtype == np.float64
    assert ((w >= -math.pi) & (w < math.pi)).all()
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-9)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-9)


def test_wrap_angle_keeps_float32_and_shape() -> None:
    a = np.array([[4.0, -4.0], [0.5, 10.0]], dtype=np.float32)
    w = wrap_angle(a)
    assert w.dtype == np.float32 and w.shape == (2, 2)
    np.testing.assert_allclose(w, [[4.0 - 2 * np.pi, -4.0 + 2 * np.pi], [0.5, 10.0 - 4 * np.pi]], atol=1e-5)


# ---------------------------------------------------------------- resample_polyline


@pytest.mark.parametrize(
    ("points", "segment_m", "num_pieces", "straight"),
    [
        pytest.param([[0.0, 0.0], [75.0, 0.0]], 30.0, 3, True, id="75m-in-3"),
        pytest.param([[0.0, 0.0], [60.0, 0.0]], 30.0, 2, True, id="exactly-2-segments"),
        pytest.param([[0.0, 0.0], [10.0, 0.0]], 30.0, 1, True, id="shorter-than-segment"),
        pytest.param([[0.0, 0.0], [20.0, 0.0], [20.0, 0.0], [20.0, 25.0]], 10.0, 5, False, id="corner-with-duplicate"),
        pytest.param([[5.0, 5.0], [5.0, -95.0]], 30.0, 4, True, id="downwards-100m"),
        pytest.param([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0], [9.0, 12.0]], 7.0, 3, True, id="diagonal-multi-point"),
    ],
)
def test_resample_polyline_piece_length_and_equal_spacing(
    points: list[list[float]], segment_m: float, num_pieces: int, straight: bool
) -> None:
    pts = np.asarray(points)
    P = 16
    pieces = resample_polyline(pts, segment_m, P)
    assert len(pieces) == num_pieces
    total = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    arcs = []
    for piece in pieces:
        assert piece.shape == (P, 2)
        gaps = np.linalg.norm(np.diff(piece, axis=0), axis=1)
        arcs.append(gaps.sum())
        if straight:  # equal spacing (on a corner the chord across it is shorter)
            np.testing.assert_allclose(gaps, gaps[0], rtol=1e-9, atol=1e-9)
    arcs_arr = np.asarray(arcs)
    assert (arcs_arr <= segment_m + 1e-9).all()
    np.testing.assert_allclose(pieces[0][0], pts[0], atol=1e-12)
    np.testing.assert_allclose(pieces[-1][-1], pts[-1], atol=1e-12)
    for a, b in zip(pieces[:-1], pieces[1:], strict=True):  # pieces are contiguous
        np.testing.assert_allclose(a[-1], b[0], atol=1e-12)
    if straight:
        np.testing.assert_allclose(arcs_arr.sum(), total, rtol=1e-9)


def test_resample_polyline_spacing_is_by_arc_length_around_corners() -> None:
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])  # 20 m L-shape, one piece
    (piece,) = resample_polyline(pts, 30.0, 5)  # targets at 0, 5, 10, 15, 20 m
    np.testing.assert_allclose(piece, [[0, 0], [5, 0], [10, 0], [10, 5], [10, 10]], atol=1e-12)


@pytest.mark.parametrize(
    ("points", "expected_pieces"),
    [
        pytest.param(np.zeros((0, 2)), 0, id="empty"),
        pytest.param(np.array([[3.0, 4.0]]), 1, id="single-point"),
        pytest.param(np.array([[3.0, 4.0], [3.0, 4.0], [3.0, 4.0]]), 1, id="zero-length"),
    ],
)
def test_resample_polyline_degenerate_inputs(points: np.ndarray, expected_pieces: int) -> None:
    pieces = resample_polyline(points, 30.0, 8)
    assert len(pieces) == expected_pieces
    for piece in pieces:
        np.testing.assert_array_equal(piece, np.tile([3.0, 4.0], (8, 1)))


@settings(max_examples=40, deadline=None)
@given(
    steps=st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=1, max_size=12),
    segment_m=st.floats(1.0, 50.0),
)
def test_resample_polyline_never_exceeds_segment_length(steps: list[tuple[float, float]], segment_m: float) -> None:
    pts = np.concatenate([[[0.0, 0.0]], np.cumsum(np.asarray(steps), axis=0)])
    total = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    pieces = resample_polyline(pts, segment_m, 16)
    assert pieces
    for piece in pieces:
        # A chord path is never longer than the arc it samples.
        assert float(np.linalg.norm(np.diff(piece, axis=0), axis=1).sum()) <= segment_m + 1e-6
    if total > 1e-6:
        assert len(pieces) == max(1, int(np.ceil(total / segment_m - 1e-9)))


@settings(max_examples=60, deadline=None)
@given(
    points=st.lists(st.tuples(st.floats(-400, 400), st.floats(-400, 400)), min_size=1, max_size=10),
    segment_m=st.sampled_from([5.0, 30.0, 100.0]),
    radius_m=st.sampled_from([10.0, 80.0]),
)
def test_resample_polyline_within_keeps_every_near_piece(
    points: list[tuple[float, float]], segment_m: float, radius_m: float
) -> None:
    def near(pieces: list[np.ndarray]) -> list[np.ndarray]:
        return [p for p in pieces if float(np.linalg.norm(p, axis=1).min()) <= radius_m]

    pts = np.asarray(points, dtype=np.float64)
    full = resample_polyline(pts, segment_m, 16)
    lazy = resample_polyline(pts, segment_m, 16, within_m=radius_m)
    assert len(lazy) <= len(full)
    assert len(near(lazy)) == len(near(full))
    for a, b in zip(near(lazy), near(full), strict=True):
        np.testing.assert_array_equal(a, b)


def test_resample_polyline_within_bounds_the_work_of_a_very_long_polyline() -> None:
    # 4e7 m would be 1.3e6 pieces; only those near the origin are built
    pts = np.array([[10.0, 0.0], [4e7, 0.0]])
    pieces = resample_polyline(pts, 30.0, 16, within_m=80.0)
    assert 1 <= len(pieces) <= 6
    np.testing.assert_array_equal(pieces[0][0], [10.0, 0.0])
    assert float(np.linalg.norm(pieces[-1], axis=1).min()) > 80.0 - 30.0
