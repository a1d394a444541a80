"""Tests of cbp_prio.metrics on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.metrics import constant_velocity_gmm, mean_and_se, min_ade, min_fde, miss_rate, weighted_ade


def two_mode_gmm() -> TrajectoryGMM:
    """pi = (0.75, 0.25); mode 0 along +x (1, 0), (2, 0); mode 1 along +y (0, 3), (0, 4)."""
    means = np.array([[[1.0, 0.0], [2.0, 0.0]], [[0.0, 3.0], [0.0, 4.0]]])
    return TrajectoryGMM(np.log([0.75, 0.25]), means, np.zeros((2, 2, 2)), np.zeros((2, 2)))


ORIGIN = np.zeros((2, 2))
CASES = [
    # truth, valid, wADE, minADE, minFDE, miss at 2 m
    (ORIGIN, [True, True], (0.75 * 3 + 0.25 * 7) / 2, 1.5, 2.0, 0.0),
    (ORIGIN, [True, False], 0.75 * 1 + 0.25 * 3, 1.0, 1.0, 0.0),
    (ORIGIN, [False, True], 0.75 * 2 + 0.25 * 4, 2.0, 2.0, 0.0),
    (
        np.array([[0.0, 0.0], [0.0, -5.0]]),
        [True, True],
        (0.75 * (1 + math.sqrt(29)) + 0.25 * 12) / 2,
        (1 + math.sqrt(29)) / 2,
        math.sqrt(29),
        1.0,
    ),
    (ORIGIN, [False, False], math.nan, math.nan, math.nan, math.nan),
]
IDS = ["all-valid", "last-step-invalid", "first-step-invalid", "miss-far-below", "no-valid-step-nan"]


@pytest.mark.parametrize(("truth", "valid", "wade", "made", "mfde", "miss"), CASES, ids=IDS)
def test_metrics_hand_computed(
    truth: np.ndarray, valid: list[bool], wade: float, made: float, mfde: float, miss: float
) -> None:
    g = two_mode_gmm()
    v = np.array(valid)
    np.testing.assert_allclose(weighted_ade(g, truth, v), wade, rtol=1e-12)
    np.testing.assert_allclose(min_ade(g, truth, v), made, rtol=1e-12)
    np.testing.assert_allclose(min_fde(g, truth, v), mfde, rtol=1e-12)
    np.testing.assert_allclose(miss_rate(g, truth, v, threshold_m=2.0), miss)


def test_metrics_batched_rows() -> None:
    g = two_mode_gmm()
    gb = TrajectoryGMM(*(np.stack([a, a]) for a in (g.logits, g.means, g.log_sigmas, g.rho)))
    truth = np.stack([ORIGIN, ORIGIN])
    valid = np.array([[True, True], [True, False]])
    np.testing.assert_allclose(weighted_ade(gb, truth, valid), [2.0, 1.5])
    np.testing.assert_allclose(min_fde(gb, truth, valid), [2.0, 1.0])


def test_only_top_six_modes_count() -> None:
    # Seven modes; the least likely one sits exactly on the truth but is not among the top 6.
    k = 7
    means = np.zeros((k, 1, 2))
    means[:6, 0, 0] = 10.0
    probs = np.array([0.2, 0.2, 0.2, 0.15, 0.1, 0.1, 0.05])
    g = TrajectoryGMM(np.log(probs), means, np.zeros((k, 1, 2)), np.zeros((k, 1)))
    truth, valid = np.zeros((1, 2)), np.ones(1, dtype=bool)
    assert float(min_ade(g, truth, valid)) == pytest.approx(10.0)
    assert float(weighted_ade(g, truth, valid)) == pytest.approx(10.0)
    assert float(miss_rate(g, truth, valid)) == 1.0
    assert float(min_ade(g, truth, valid, top_k=7)) == pytest.approx(0.0)


@pytest.mark.parametrize(
    ("values", "mean", "se"),
    [
        ([1.0, 2.0, 3.0, math.nan], 2.0, 1.0 / math.sqrt(3.0)),
        ([4.0], 4.0, math.nan),
        ([math.nan, math.nan], math.nan, math.nan),
    ],
    ids=["three-values-one-nan", "single-value", "all-nan"],
)
def test_mean_and_se(values: list[float], mean: float, se: float) -> None:
    m, s = mean_and_se(np.array(values))
    np.testing.assert_allclose([m, s], [mean, se])


def test_constant_velocity_gmm() -> None:
    g = constant_velocity_gmm(
        np.array([[1.0, 2.0]]),
        np.array([[3.0, 0.0]]),
        future_steps=3,
        dt_s=0.5,
        sigma_m=0.5,
        sigma_growth_mps=0.5,
    )
    assert g.batch_shape == (1,) and g.num_modes == 1
    np.testing.assert_allclose(g.means[0, 0], [[2.5, 2.0], [4.0, 2.0], [5.5, 2.0]])
    np.testing.assert_allclose(np.exp(g.log_sigmas[0, 0, :, 0]), [0.75, 1.0, 1.25])
    assert float(min_fde(g, g.means[:, 0], np.ones((1, 3), dtype=bool))[0]) == 0.0
