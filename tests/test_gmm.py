"""Tests of cbp_prio.gmm: densities against scipy, masking, sampling, top-k, frames, validation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.special import logsumexp as sp_logsumexp
from scipy.stats import multivariate_normal

from cbp_prio.gmm import TrajectoryGMM, bivariate_normal_logpdf


def random_gmm(rng: np.random.Generator, batch: tuple[int, ...], k: int, f: int) -> TrajectoryGMM:
    return TrajectoryGMM(
        rng.normal(size=batch + (k,)),
        np.cumsum(rng.normal(size=batch + (k, f, 2)), axis=-2) * 2.0,
        rng.normal(scale=0.4, size=batch + (k, f, 2)),
        rng.uniform(-0.9, 0.9, size=batch + (k, f)),
    )


def scipy_log_prob(g: TrajectoryGMM, traj: np.ndarray) -> float:
    """Reference density of one trajectory under a batch-() mixture with scipy."""
    cov = g.covariance()
    per_mode = [
        sum(multivariate_normal(g.means[k, t], cov[k, t]).logpdf(traj[t]) for t in range(g.num_steps))
        for k in range(g.num_modes)
    ]
    return float(sp_logsumexp(np.log(g.mode_probs()) + np.array(per_mode)))


@pytest.mark.parametrize("seed", range(4))
def test_log_prob_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    g = random_gmm(rng, (), k=int(rng.integers(1, 5)), f=int(rng.integers(1, 6)))
    traj = g.means[0] + rng.normal(scale=1.5, size=g.means.shape[1:])
    assert float(g.log_prob(traj)) == pytest.approx(scipy_log_prob(g, traj), rel=1e-9, abs=1e-9)


def test_bivariate_logpdf_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    for _ in range(10):
        ls = rng.normal(size=2)
        r = rng.uniform(-0.95, 0.95)
        s = np.exp(ls)
        cov = np.array([[s[0] ** 2, r * s[0] * s[1]], [r * s[0] * s[1], s[1] ** 2]])
        d = rng.normal(size=2) * 3
        ref = multivariate_normal(np.zeros(2), cov).logpdf(d)
        assert bivariate_normal_logpdf(d[0], d[1], ls[0], ls[1], r) == pytest.approx(ref, rel=1e-10)


def test_log_prob_far_away_is_finite() -> None:
    rng = np.random.default_rng(1)
    g = random_gmm(rng, (3,), k=4, f=10)
    far = np.full((3, 10, 2), 1e6)
    lp = g.log_prob(far)
    assert np.all(np.isfinite(lp)) and np.all(lp < -1e9)


def test_log_prob_skips_invalid_steps() -> None:
    rng = np.random.default_rng(2)
    g = random_gmm(rng, (2,), k=3, f=6)
    traj = rng.normal(size=(2, 6, 2))
    valid = np.array([[True, True, False, True, False, False], [True] * 6])
    with_nan = traj.copy()
    with_nan[~valid] = np.nan
    lp = g.log_prob(with_nan, valid)
    keep = valid[0]
    sub = TrajectoryGMM(g.logits[0], g.means[0][:, keep], g.log_sigmas[0][:, keep], g.rho[0][:, keep])
    assert np.all(np.isfinite(lp))
    assert lp[0] == pytest.approx(float(sub.log_prob(traj[0][keep])), rel=1e-12)
    assert lp[1] == pytest.approx(float(g[1].log_prob(traj[1])), rel=1e-12)
    assert float(g[0].log_prob(traj[0], np.zeros(6, dtype=bool))) == pytest.approx(0.0, abs=1e-12)


def test_log_prob_broadcasts_samples() -> None:
    rng = np.random.default_rng(3)
    g = random_gmm(rng, (4, 5), k=3, f=7)
    x = g.sample(11, rng)
    assert x.shape == (11, 4, 5, 7, 2)
    lp = g.log_prob(x)
    assert lp.shape == (11, 4, 5)
    assert lp[3, 2, 1] == pytest.approx(float(g[2, 1].log_prob(x[3, 2, 1])), rel=1e-12)


def test_sample_moments() -> None:
    rng = np.random.default_rng(4)
    g = random_gmm(rng, (), k=3, f=2)
    x = g.sample(200_000, rng)
    mean = np.einsum("k,kfc->fc", g.mode_probs(), g.means)
    np.testing.assert_allclose(x.mean(axis=0), mean, atol=0.05)
    # Covariance of one component's sample via a single-mode mixture.
    one = g.top_k(1)
    y = one.sample(200_000, rng)
    np.testing.assert_allclose(np.cov(y[:, 1].T), one.covariance()[0, 1], rtol=0.03, atol=0.01)


def test_top_k_sorted_and_renormalised() -> None:
    g = TrajectoryGMM(
        np.log([[0.1, 0.5, 0.15, 0.25]]),
        np.arange(8.0).reshape(1, 4, 1, 2),
        np.zeros((1, 4, 1, 2)),
        np.zeros((1, 4, 1)),
    )
    top = g.top_k(2)
    np.testing.assert_allclose(top.mode_probs(), [[0.5 / 0.75, 0.25 / 0.75]])
    np.testing.assert_allclose(top.means[0, :, 0], [[2.0, 3.0], [6.0, 7.0]])
    assert g.top_k(10).num_modes == 4


def test_transform_round_trip_and_density() -> None:
    rng = np.random.default_rng(5)
    g = random_gmm(rng, (3,), k=4, f=5)
    th = 0.7
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    o = np.array([10.0, -4.0])
    w = g.transform(R, o)
    back = w.transform(R.T, -R.T @ o)
    np.testing.assert_allclose(back.means, g.means, atol=1e-10)
    np.testing.assert_allclose(back.log_sigmas, g.log_sigmas, atol=1e-10)
    np.testing.assert_allclose(back.rho, g.rho, atol=1e-10)
    np.testing.assert_allclose(w.covariance(), np.einsum("ij,...jk,lk->...il", R, g.covariance(), R), atol=1e-10)
    traj = rng.normal(size=(3, 5, 2)) * 3
    np.testing.assert_allclose(w.log_prob(traj @ R.T + o), g.log_prob(traj), rtol=1e-10)


def test_indexing_and_dict_round_trip() -> None:
    rng = np.random.default_rng(6)
    g = random_gmm(rng, (2, 3), k=2, f=4)
    assert g[1].batch_shape == (3,)
    assert g[:, [0, 2]].batch_shape == (2, 2)
    assert g.take((1, 2)).batch_shape == ()
    np.testing.assert_array_equal(g[1, 2].means, g.means[1, 2])
    with pytest.raises(IndexError):
        g[0, 0, 0]
    d = json.loads(json.dumps(g.to_dict()))
    back = TrajectoryGMM.from_dict(d)
    np.testing.assert_array_equal(back.means, g.means)
    np.testing.assert_array_equal(back.rho, g.rho)


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("logits", {"logits": np.zeros(())}),
        ("means", {"means": np.zeros((2, 3, 3))}),
        ("log_sigmas", {"log_sigmas": np.zeros((2, 3, 1))}),
        ("rho", {"rho": np.zeros((2, 4))}),
        ("rho", {"rho": np.ones((2, 3))}),
        ("means", {"means": np.full((2, 3, 2), np.nan)}),
    ],
    ids=["scalar-logits", "means-last-dim-3", "sigmas-shape", "rho-shape", "rho-is-1", "means-nan"],
)
def test_validation_names_field(field: str, kwargs: dict[str, np.ndarray]) -> None:
    base = {
        "logits": np.zeros(2),
        "means": np.zeros((2, 3, 2)),
        "log_sigmas": np.zeros((2, 3, 2)),
        "rho": np.zeros((2, 3)),
    }
    base.update(kwargs)
    with pytest.raises(ValueError, match=field):
        TrajectoryGMM(**base)


def test_at_steps_keeps_weights_and_slices_every_step_field() -> None:
    rng = np.random.default_rng(3)
    g = TrajectoryGMM(
        rng.normal(size=(2, 3)), rng.normal(size=(2, 3, 8, 2)), rng.normal(size=(2, 3, 8, 2)) * 0.1,
        rng.uniform(-0.5, 0.5, size=(2, 3, 8)),
    )
    sub = g.at_steps([1, 5, 7])
    assert sub.num_steps == 3 and sub.batch_shape == (2,)
    np.testing.assert_array_equal(sub.logits, g.logits)
    np.testing.assert_array_equal(sub.means, g.means[:, :, [1, 5, 7]])
    np.testing.assert_array_equal(sub.log_sigmas, g.log_sigmas[:, :, [1, 5, 7]])
    np.testing.assert_array_equal(sub.rho, g.rho[:, :, [1, 5, 7]])
