"""Tests of cbp_prio.interactivity: KL / MI estimators against closed forms and invariances."""

from __future__ import annotations

import numpy as np
import pytest

from cbp_prio.bench.mi import naive_mutual_information, perturbed, random_marginal
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.interactivity import (
    DEFAULT_ESTIMATOR,
    ESTIMATORS,
    delta_log_likelihood,
    kl_divergence,
    kl_matrix,
    kl_step_indices,
    mutual_information,
    query_mixture,
    query_modes,
)

ALL = sorted(ESTIMATORS)


def gaussian_kl(p: TrajectoryGMM, q: TrajectoryGMM) -> float:
    """Closed-form KL of two single-mode trajectory Gaussians (sum over steps of 2-D KLs)."""
    s0, s1 = p.covariance()[0], q.covariance()[0]
    d = q.means[0] - p.means[0]
    s1i = np.linalg.inv(s1)
    per_step = (
        np.trace(s1i @ s0, axis1=-2, axis2=-1)
        + np.einsum("fi,fij,fj->f", d, s1i, d)
        - 2.0
        + np.log(np.linalg.det(s1) / np.linalg.det(s0))
    )
    return float(0.5 * per_step.sum())


def single(rng: np.random.Generator, f: int, scale: float) -> TrajectoryGMM:
    return TrajectoryGMM(
        np.zeros(1),
        rng.normal(scale=scale, size=(1, f, 2)),
        rng.normal(scale=0.3, size=(1, f, 2)),
        rng.uniform(-0.7, 0.7, size=(1, f)),
    )


@pytest.mark.parametrize("estimator", ALL)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kl_single_gaussians_closed_form(estimator: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    p, q = single(rng, 3, 1.0), single(rng, 3, 1.0)
    ref = gaussian_kl(p, q)
    samples = 200_000 if estimator in ("mc", "stratified") else 16
    est = float(kl_divergence(p, q, samples, np.random.default_rng(seed), estimator))
    assert est == pytest.approx(ref, rel=0.01)


def test_kl_batch_broadcasts() -> None:
    rng = np.random.default_rng(3)
    q = random_marginal((5,), 4, 6, rng)
    p = perturbed(q, rng, 1.0, 1.0, batch=(2,))
    kl = kl_divergence(p, q, 32, rng)
    assert kl.shape == (2, 5)
    np.testing.assert_allclose(kl_divergence(q, q, 32, rng), 0.0, atol=1e-9)


@pytest.mark.parametrize("dtype", [np.float64, np.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("estimator", ALL)
def test_mi_zero_when_conditionals_equal_marginal(estimator: str, dtype: type) -> None:
    rng = np.random.default_rng(4)
    marginal = random_marginal((8,), 16, 40, rng)
    marginal = TrajectoryGMM(
        *(a.astype(dtype) for a in (marginal.logits, marginal.means, marginal.log_sigmas, marginal.rho))
    )
    conditionals = marginal.broadcast_to((6, 8))
    w = np.full(6, 1.0 / 6.0)
    mi = mutual_information(w, conditionals, marginal, 16, rng, estimator)
    assert mi.shape == (8,)
    np.testing.assert_allclose(mi, 0.0, atol=1e-3)


@pytest.mark.parametrize("estimator", ALL)
def test_mi_well_separated_equals_query_entropy(estimator: str) -> None:
    rng = np.random.default_rng(5)
    nq, k, f = 4, 3, 10
    w = np.array([0.4, 0.3, 0.2, 0.1])
    # Query q puts the target in its own place, 1 km from the others.
    base = random_marginal((nq,), k, f, rng)
    offset = 1000.0 * np.arange(nq)[:, None, None, None] * np.array([1.0, 0.0])
    cond = TrajectoryGMM(base.logits, base.means + offset, base.log_sigmas, base.rho)
    log_w = np.log(w)[:, None] + cond.log_mode_probs()  # marginal = sum_q w_q p(. | q)
    marg = TrajectoryGMM(
        log_w.reshape(1, nq * k),
        cond.means.reshape(1, nq * k, f, 2),
        cond.log_sigmas.reshape(1, nq * k, f, 2),
        cond.rho.reshape(1, nq * k, f),
    )
    mi = mutual_information(w, cond[:, None], marg, 16, rng, estimator)
    assert float(mi[0]) == pytest.approx(float(-(w * np.log(w)).sum()), rel=0.01)


@pytest.mark.parametrize("estimator", ALL)
def test_mi_permuting_targets_permutes_scores(estimator: str) -> None:
    rng = np.random.default_rng(6)
    marginal = random_marginal((7,), 5, 12, rng)
    conditionals = perturbed(marginal, rng, 2.0, 1.0, batch=(3,))
    w = np.array([0.5, 0.3, 0.2])
    perm = rng.permutation(7)
    a = mutual_information(w, conditionals, marginal, 16, np.random.default_rng(0), estimator)
    b = mutual_information(w, conditionals[:, perm], marginal[perm], 16, np.random.default_rng(0), estimator)
    np.testing.assert_allclose(b, a[perm], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("estimator", ALL)
def test_mi_invariant_to_common_scaling(estimator: str) -> None:
    rng = np.random.default_rng(7)
    marginal = random_marginal((5,), 6, 10, rng)
    conditionals = perturbed(marginal, rng, 2.0, 1.0, batch=(3,))
    w = np.array([0.5, 0.3, 0.2])

    def scaled(g: TrajectoryGMM, c: float) -> TrajectoryGMM:
        return TrajectoryGMM(g.logits, g.means * c, g.log_sigmas + np.log(c), g.rho)

    a = mutual_information(w, conditionals, marginal, 16, np.random.default_rng(1), estimator)
    b = mutual_information(w, scaled(conditionals, 7.5), scaled(marginal, 7.5), 16, np.random.default_rng(1), estimator)
    np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6)


def test_mi_agrees_with_naive_loop() -> None:
    rng = np.random.default_rng(8)
    marginal = random_marginal((3,), 8, 20, rng)
    conditionals = perturbed(marginal, rng, 1.5, 1.0, batch=(2,))
    w = np.array([0.6, 0.4])
    naive = naive_mutual_information(w, conditionals, marginal, 20_000, rng)
    fast = mutual_information(w, conditionals, marginal, 20_000, rng, "mc")
    cv = mutual_information(w, conditionals, marginal, 256, rng)
    np.testing.assert_allclose(fast, naive, rtol=0.05, atol=0.05)
    np.testing.assert_allclose(cv, naive, rtol=0.05, atol=0.05)


def test_kl_matrix_matches_kl_divergence_and_default() -> None:
    rng = np.random.default_rng(9)
    marginal = random_marginal((4,), 3, 5, rng)
    conditionals = perturbed(marginal, rng, 1.0, 1.0, batch=(2,))
    m = kl_matrix(conditionals, marginal, 16, rng, "variational")
    np.testing.assert_allclose(m, kl_divergence(conditionals, marginal, 16, rng, "variational"), rtol=1e-10)
    assert DEFAULT_ESTIMATOR in ESTIMATORS and ESTIMATORS[DEFAULT_ESTIMATOR].unbiased


def test_unknown_estimator_and_bad_weights() -> None:
    rng = np.random.default_rng(10)
    marginal = random_marginal((2,), 2, 3, rng)
    cond = marginal.broadcast_to((2, 2))
    with pytest.raises(ValueError, match="unknown KL estimator"):
        mutual_information(np.array([0.5, 0.5]), cond, marginal, 4, rng, "nope")
    with pytest.raises(ValueError, match="query_weights"):
        mutual_information(np.array([1.0]), cond, marginal, 4, rng)


def test_query_modes() -> None:
    rng = np.random.default_rng(11)
    g = random_marginal((), 10, 5, rng)
    traj, w = query_modes(g)
    assert traj.shape == (6, 5, 2) and w.shape == (6,)
    assert w.sum() == pytest.approx(1.0) and np.all(np.diff(w) <= 0)
    np.testing.assert_array_equal(traj[0], g.means[np.argmax(g.logits)])


def test_delta_log_likelihood() -> None:
    rng = np.random.default_rng(12)
    marginal = random_marginal((3,), 4, 6, rng)
    cond = perturbed(marginal, rng, 1.0, 1.0, batch=())
    fut = marginal.sample(1, rng)[0]
    valid = np.ones((3, 6), dtype=bool)
    valid[1, 3:] = False
    d = delta_log_likelihood(fut, cond, marginal, valid)
    np.testing.assert_allclose(d, cond.log_prob(fut, valid) - marginal.log_prob(fut, valid))
    np.testing.assert_allclose(delta_log_likelihood(fut, marginal, marginal, valid), 0.0, atol=1e-12)


@pytest.mark.parametrize(("estimator", "rtol"), [("variational", 1e-6), (DEFAULT_ESTIMATOR, 0.05)])
def test_mi_invariant_to_rigid_transform(estimator: str, rtol: float) -> None:
    rng = np.random.default_rng(13)
    marginal = random_marginal((4,), 5, 10, rng)
    conditionals = perturbed(marginal, rng, 1.0, 1.0, batch=(3,))
    w = np.array([0.5, 0.3, 0.2])
    th = 1.1
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    o = np.array([120.0, -35.0])
    a = mutual_information(w, conditionals, marginal, 256, np.random.default_rng(2), estimator)
    b = mutual_information(
        w, conditionals.transform(R, o), marginal.transform(R, o), 256, np.random.default_rng(2), estimator
    )
    np.testing.assert_allclose(b, a, rtol=rtol, atol=0.05)


def test_empty_target_set() -> None:
    rng = np.random.default_rng(14)
    marginal = random_marginal((0,), 4, 6, rng)
    mi = mutual_information(np.full(2, 0.5), marginal.broadcast_to((2, 0)), marginal, 16, rng)
    assert mi.shape == (0,)


@pytest.mark.parametrize("estimator", ALL)
def test_query_mixture_reference_is_zero_for_a_target_the_query_does_not_move(estimator: str) -> None:
    """With the query mixture as the reference, a target whose conditionals are the same for every query
    scores 0 even where the model's marginal head disagrees with them (which the paper's reference
    turns into a positive score for every target); a target the query moves keeps a positive score."""
    rng = np.random.default_rng(7)
    nq, n, k, f = 5, 6, 4, 12
    w = rng.dirichlet(np.ones(nq))
    base = random_marginal((n,), k, f, rng)
    moved = perturbed(base, rng, 6.0, 1.0, batch=(nq,))  # (Q, N): every target reacts
    still = perturbed(base, rng, 6.0, 1.0, batch=(1,)).broadcast_to((nq, n))  # ignores the query
    keep = np.arange(n) < n // 2
    cond = TrajectoryGMM(*(np.where(keep.reshape((1, n) + (1,) * (a.ndim - 2)), a, b) for a, b in (
        (still.logits, moved.logits), (still.means, moved.means), (still.log_sigmas, moved.log_sigmas),
        (still.rho, moved.rho))))
    head = perturbed(base, rng, 3.0, 0.5, batch=(1,)).reshape((n,))  # a marginal head that disagrees
    mix = query_mixture(w, cond)
    assert mix.batch_shape == (n,) and mix.num_modes == nq * k
    np.testing.assert_allclose(mix.mode_probs().sum(-1), 1.0)
    mi_mix = mutual_information(w, cond, mix, 16, np.random.default_rng(0), estimator)
    mi_head = mutual_information(w, cond, head, 16, np.random.default_rng(0), estimator)
    np.testing.assert_allclose(mi_mix[keep], 0.0, atol=1e-6)
    assert np.all(mi_head[keep] > 1.0)  # the paper's reference: a floor from the heads' disagreement
    assert np.all(mi_mix[~keep] > 0.1)


def test_query_mixture_matches_the_explicit_mixture_and_refuses_bad_weights() -> None:
    rng = np.random.default_rng(8)
    nq, k, f = 3, 2, 5
    w = np.array([2.0, 1.0, 1.0])  # normalised inside
    cond = random_marginal((nq, 1), k, f, rng)
    mix = query_mixture(w, cond)
    expected = np.log(w / w.sum())[:, None] + cond.log_mode_probs()[:, 0]
    np.testing.assert_allclose(mix.log_mode_probs()[0], expected.reshape(nq * k), atol=1e-9)
    np.testing.assert_array_equal(mix.means[0], cond.means[:, 0].reshape(nq * k, f, 2))
    for bad in (np.ones(2), np.array([1.0, -1.0, 1.0]), np.zeros(3), np.array([1.0, np.nan, 1.0])):
        with pytest.raises(ValueError, match="query_weights"):
            query_mixture(bad, cond)
    one = query_mixture(np.array([1.0, 0.0, 0.0]), cond)  # a zero-weight query is never drawn
    np.testing.assert_allclose(one.mode_probs()[0, k:], 0.0, atol=1e-12)


def test_kl_step_indices_end_at_the_horizon_and_reject_bad_strides() -> None:
    assert kl_step_indices(40, 1).tolist() == list(range(40))
    assert kl_step_indices(40, 4).tolist() == [3, 7, 11, 15, 19, 23, 27, 31, 35, 39]
    assert kl_step_indices(40, 40).tolist() == [39]
    for bad in (0, -1, 41):
        with pytest.raises(ValueError, match="stride"):
            kl_step_indices(40, bad)


@pytest.mark.parametrize("estimator", ["variational", "stratified_cv"])
def test_kl_over_a_subset_of_steps_is_a_lower_bound(estimator: str) -> None:
    """Single Gaussians: the KL of the step marginals is the sum over those steps (exact), below the full KL."""
    rng = np.random.default_rng(11)
    p, q = single(rng, 12, 2.0), single(rng, 12, 2.0)
    steps = kl_step_indices(12, 3)
    full = float(kl_divergence(p, q, estimator=estimator))
    part = float(kl_divergence(p.at_steps(steps), q.at_steps(steps), estimator=estimator))
    assert part == pytest.approx(gaussian_kl(p.at_steps(steps), q.at_steps(steps)), rel=1e-6)
    assert 0.0 < part < full
