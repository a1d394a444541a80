"""Interactivity scores between agents from marginal and conditional trajectory GMMs (paper Sec. III-IV).

- `delta_log_likelihood`: change in log likelihood of a target's observed future (Eq. 1).
- `kl_divergence`: KL of a conditional prediction from the marginal one (Eq. 2), estimated.
- `mutual_information`: the interactivity score (Eq. 3), estimated as in the paper's Method section: the
  outer expectation over the query agent's plans uses the top-6 modes of its marginal prediction
  (`query_modes`) weighted by their renormalised probabilities, and each inner KL is estimated by
  sampling the target's conditional GMM:

      I(A, B) ~= sum_q w_q KL[p(S^B | s^A_q) || p(S^B)].

KL estimators (the registry `ESTIMATORS`, keyed by name; `DEFAULT_ESTIMATOR` is used when none is named):

- ``"mc"``: plain Monte Carlo, ``mean_s log p(x_s) / q(x_s)`` with ``x_s ~ p`` i.i.d. (the paper's).
- ``"stratified"``: the same with the mixture components drawn by systematic sampling (component k gets
  ``floor`` or ``ceil`` of ``S pi_k`` samples, randomly rounded); unbiased.
- ``"stratified_cv"`` (default): stratified sampling plus a control variate. For a sample drawn from
  p's component k, the log ratio is corrected by ``log f_k(x) - log g_j(x)`` (f_k that component, g_j
  the component of q closest to it in KL) whose expectation ``KL(f_k || g_j)`` is known in closed form
  and added back exactly: ``KL ~= sum_k pi_k KL(f_k||g_j(k)) + mean_s [log p/q - log f_k/g_j](x_s)``.
  Unbiased; the large chi-square fluctuations of the Gaussian log densities (80 dimensions for 40
  steps) cancel, so it is exact for single Gaussians and for well-separated modes.
- ``"variational"``: Hershey & Olsen (2007) variational approximation, closed form, deterministic, biased.

Unbiased estimators can return slightly negative values when the true KL / MI is close to zero; they
are returned as computed (no clipping), so that averages over scenes stay unbiased.

Densities inside the estimators are evaluated as a matrix product: the log density of every component
is a quadratic in the trajectory, so with features ``phi(x) = [x_t^2, y_t^2, -x_t y_t, -x_t, -y_t]_t``
(D = 5F) one ``(S, D) @ (D, K)`` product gives all S x K component log densities. Coordinates are first
centred per target and step (on the marginal's mean) for precision. Arithmetic follows the inputs:
float32 if every mixture is float32 (about twice as fast; per-sample log-ratio errors of a few 1e-3 nats
at F = 40, far below the sampling noise), float64 otherwise. KL and MI are invariant under rigid
transforms, so they can be computed on ego-frame predictions directly.

Random numbers (component uniforms, standard normals) are drawn per query row and shared by all targets
(common random numbers): every estimate keeps its distribution, targets are compared on the same draws,
and permuting the targets permutes the estimates exactly. Results are deterministic for a given ``rng``.

Shapes: Q queries, N targets, K modes, F steps, S samples, D = 5F quadratic features.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, NamedTuple

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from cbp_prio.config import TOP_MODES
from cbp_prio.gmm import LOG_2PI, TrajectoryGMM, logsumexp

DEFAULT_NUM_SAMPLES: Final = 16
"""Samples per (query, target) KL estimate used by default."""


class _Mix(NamedTuple):
    """Raw arrays of a batch of mixtures (internal; avoids re-validating in hot loops)."""

    log_w: NDArrayFloat  # (..., K) log mode probabilities
    means: NDArrayFloat  # (..., K, F, 2)
    log_sigmas: NDArrayFloat  # (..., K, F, 2)
    rho: NDArrayFloat  # (..., K, F)


def _mix(g: TrajectoryGMM) -> _Mix:
    return _Mix(g.log_mode_probs(), g.means, g.log_sigmas, g.rho)


class _Prepared(NamedTuple):
    """A centred mixture batch with its quadratic form (see the module docstring); (...) batch."""

    log_w: NDArrayFloat  # (..., K)
    mx: NDArrayFloat  # (..., K, F) centred means, contiguous
    my: NDArrayFloat  # (..., K, F)
    sx: NDArrayFloat  # (..., K, F) Cholesky factor [[sx, 0], [rho sy, sqrt(1 - rho^2) sy]]
    rsy: NDArrayFloat  # (..., K, F) rho sy
    qsy: NDArrayFloat  # (..., K, F) sqrt(1 - rho^2) sy
    neg_entropy: NDArrayFloat  # (..., K) E_{f_k}[log f_k]
    Wt: NDArrayFloat  # (..., K, D): log f_k(x) = c[..., k] - phi(x) @ Wt[..., k, :]
    c: NDArrayFloat  # (..., K)


def _prepare(m: _Mix, centre: NDArrayFloat, dtype: np.dtype[Any]) -> _Prepared:
    """Centre a mixture batch and build its quadratic form (in-place arithmetic: this is the hot path).

    ``c_k - log f_k(x) = sum_t [A x^2 + B y^2 + E (-x y) + G (-x) + H (-y)]`` with ``A = a / 2``,
    ``B = b / 2`` (a, b the precision diagonal), ``E = -P_xy`` (minus its off-diagonal),
    ``G = a mx + P_xy my``, ``H = b my + P_xy mx``. Feature order is step-minor:
    ``phi = [x^2 (F values), y^2, -x y, -x, -y]``, D = 5F.

    Args:
        m: mixtures of batch shape (..., N).
        centre: (N, F, 2) per-target, per-step centre subtracted from the means.
        dtype: compute dtype.

    Returns:
        The prepared mixtures.
    """
    rho = np.ascontiguousarray(m.rho, dtype=dtype)
    log_sigmas = np.ascontiguousarray(m.log_sigmas, dtype=dtype)
    f = rho.shape[-1]
    coef = np.empty(rho.shape[:-1] + (5, f), dtype=dtype)
    A, B, E, G, H = (coef[..., i, :] for i in range(5))
    mx = np.subtract(m.means[..., 0], centre[:, None, :, 0], dtype=dtype)
    my = np.subtract(m.means[..., 1], centre[:, None, :, 1], dtype=dtype)
    sx = np.exp(log_sigmas[..., 0])
    sy = np.exp(log_sigmas[..., 1])
    root = np.multiply(rho, rho)
    np.subtract(1.0, root, out=root)
    np.sqrt(root, out=root)  # sqrt(1 - rho^2)
    qsy = root * sy
    rsy = rho * sy
    tmp = sx * root
    np.reciprocal(tmp, out=A)  # sqrt(a), squared below
    np.reciprocal(qsy, out=B)  # sqrt(b)
    np.multiply(A, B, out=E)
    E *= rho  # -P_xy
    np.square(A, out=A)
    np.square(B, out=B)
    np.multiply(A, mx, out=G)
    np.multiply(E, my, out=tmp)
    G -= tmp
    np.multiply(B, my, out=H)
    np.multiply(E, mx, out=tmp)
    H -= tmp
    half_log_det = log_sigmas.sum(axis=(-1, -2)) + np.log(root, out=root).sum(axis=-1)
    quad_mean = np.einsum("...f,...f->...", G, mx) + np.einsum("...f,...f->...", H, my)
    c = -f * LOG_2PI - half_log_det - 0.5 * quad_mean
    coef[..., 0:2, :] *= 0.5
    return _Prepared(
        log_w=np.asarray(m.log_w, dtype=dtype),
        mx=mx,
        my=my,
        sx=sx,
        rsy=rsy,
        qsy=qsy,
        neg_entropy=-(f * (LOG_2PI + 1.0) + half_log_det),
        Wt=coef.reshape(rho.shape[:-1] + (5 * f,)),
        c=np.asarray(c, dtype=dtype),
    )


def _expected_features(p: _Prepared) -> NDArrayFloat:
    """Expected quadratic features under each component.

    Args:
        p: prepared mixtures of batch shape (...).

    Returns:
        (..., K, D) ``E_{f_k}[phi(x)]``.
    """
    phi = np.empty(p.mx.shape[:-1] + (5, p.mx.shape[-1]), dtype=p.mx.dtype)
    ex2, ey2, exy, ex, ey = (phi[..., i, :] for i in range(5))
    tmp = np.multiply(p.sx, p.sx)
    np.multiply(p.mx, p.mx, out=ex2)
    ex2 += tmp
    np.multiply(p.qsy, p.qsy, out=tmp)
    np.multiply(p.rsy, p.rsy, out=ey2)
    ey2 += tmp
    np.multiply(p.my, p.my, out=tmp)
    ey2 += tmp
    np.negative(p.mx, out=ex)
    np.negative(p.my, out=ey)
    np.multiply(p.mx, ey, out=exy)  # -mx my
    np.multiply(p.sx, p.rsy, out=tmp)
    exy -= tmp  # -E[x y] = -(mx my + rho sx sy)
    return phi.reshape(p.mx.shape[:-1] + (5 * p.mx.shape[-1],))


def _prepare_pair(p: _Mix, q: _Mix) -> tuple[_Prepared, _Prepared]:
    """Prepare p (Q, N) and q (N,) on a common centre: q's mean trajectory per target (KL is invariant).

    Args:
        p: (Q, N) mixtures.
        q: (N,) mixtures.

    Returns:
        The prepared p and q, in float32 if both inputs are float32, else float64.
    """
    dtype = np.result_type(p.means, q.means, p.log_sigmas, q.log_sigmas, np.float32)
    centre = np.einsum("nk,nkfc->nfc", np.exp(q.log_w), q.means)  # (N, F, 2)
    return _prepare(p, centre, dtype), _prepare(q, centre, dtype)


def _draw(
    p: _Prepared, num_samples: int, rng: np.random.Generator, systematic: bool
) -> tuple[NDArrayFloat, NDArrayInt]:
    """Sample trajectories from a batch of mixtures, returned as quadratic features.

    The random numbers (component uniforms and standard normals) are drawn per query and shared by all
    targets (common random numbers): each estimate keeps its distribution, targets are compared on the
    same draws, and permuting the targets permutes the estimates exactly.

    Args:
        p: (Q, N) prepared mixtures.
        num_samples: S.
        rng: random generator.
        systematic: draw components by systematic sampling (else i.i.d.).

    Returns:
        Features phi (Q, N, S, D) of the samples and their component indices (Q, N, S).
    """
    nq, n, k = p.log_w.shape
    f = p.mx.shape[-1]
    dtype = p.mx.dtype
    cum = np.cumsum(np.exp(p.log_w), axis=-1)
    u: NDArrayFloat
    if systematic:
        u = (np.arange(num_samples, dtype=dtype) + rng.random((nq, 1, 1), dtype=dtype)) / num_samples
    else:
        u = rng.random((nq, 1, num_samples), dtype=dtype)
    comp = np.minimum((cum[..., None, :] < u[..., None]).sum(axis=-1), k - 1)
    rows = (np.arange(nq * n).reshape(nq, n, 1) * k + comp).reshape(-1)
    shape = (nq, n, num_samples, f)

    def gather(a: NDArrayFloat) -> NDArrayFloat:
        return a.reshape(-1, f)[rows].reshape(shape)

    z = rng.standard_normal((2, nq, 1, num_samples, f), dtype=dtype)
    phi = np.empty((nq, n, num_samples, 5, f), dtype=dtype)
    x = gather(p.sx)
    x *= z[0]
    x += gather(p.mx)
    y = gather(p.rsy)
    y *= z[0]
    y += gather(p.my)
    t = gather(p.qsy)
    t *= z[1]
    y += t
    np.square(x, out=phi[..., 0, :])
    np.square(y, out=phi[..., 1, :])
    np.negative(y, out=phi[..., 4, :])
    np.multiply(x, phi[..., 4, :], out=phi[..., 2, :])  # -x y
    np.negative(x, out=phi[..., 3, :])
    return phi.reshape(shape[:-1] + (5 * f,)), comp


class _SampleTerms(NamedTuple):
    comp_p: NDArrayFloat  # (Q, N, S, Kp) component log densities under p
    comp_q: NDArrayFloat  # (Q, N, S, Kq) component log densities under q
    log_p: NDArrayFloat  # (Q, N, S)
    log_q: NDArrayFloat  # (Q, N, S)
    comp: NDArrayInt  # (Q, N, S) component of p each sample was drawn from


def _sample_terms(
    p: _Prepared, q: _Prepared, num_samples: int, rng: np.random.Generator, systematic: bool
) -> _SampleTerms:
    phi, comp = _draw(p, num_samples, rng, systematic)
    comp_p = np.subtract(p.c[:, :, None, :], phi @ np.swapaxes(p.Wt, -1, -2))
    comp_q = np.subtract(q.c[:, None, :], phi @ np.swapaxes(q.Wt, -1, -2))
    log_p = logsumexp(comp_p + p.log_w[:, :, None, :], axis=-1)
    log_q = logsumexp(comp_q + q.log_w[:, None, :], axis=-1)
    return _SampleTerms(comp_p, comp_q, log_p, log_q, comp)


def _kl_mc(p: _Mix, q: _Mix, num_samples: int, rng: np.random.Generator, systematic: bool = False) -> NDArrayFloat:
    pp, qq = _prepare_pair(p, q)
    t = _sample_terms(pp, qq, num_samples, rng, systematic)
    return np.mean(t.log_p - t.log_q, axis=-1, dtype=np.float64)


def _kl_stratified(p: _Mix, q: _Mix, num_samples: int, rng: np.random.Generator) -> NDArrayFloat:
    return _kl_mc(p, q, num_samples, rng, systematic=True)


def _kl_stratified_cv(p: _Mix, q: _Mix, num_samples: int, rng: np.random.Generator) -> NDArrayFloat:
    pp, qq = _prepare_pair(p, q)
    # E_{f_k}[log g_j] for every pair of components: (Q, N, Kp, D) @ (N, D, Kq).
    e_pq = np.subtract(qq.c[:, None, :], _expected_features(pp) @ np.swapaxes(qq.Wt, -1, -2))
    match = np.argmax(e_pq, axis=-1)  # (Q, N, Kp): q's component closest in KL to each of p's
    kl_match = pp.neg_entropy - np.take_along_axis(e_pq, match[..., None], axis=-1)[..., 0]
    t = _sample_terms(pp, qq, num_samples, rng, systematic=True)
    own = np.take_along_axis(t.comp_p, t.comp[..., None], axis=-1)[..., 0]
    j = np.take_along_axis(match, t.comp, axis=-1)
    matched = np.take_along_axis(t.comp_q, j[..., None], axis=-1)[..., 0]
    residual = (t.log_p - own) - (t.log_q - matched)
    exact = np.sum(np.exp(pp.log_w) * kl_match, axis=-1, dtype=np.float64)
    return np.asarray(exact + np.mean(residual, axis=-1, dtype=np.float64))


def _kl_variational(p: _Mix, q: _Mix, num_samples: int, rng: np.random.Generator) -> NDArrayFloat:
    del num_samples, rng  # closed form
    pp, qq = _prepare_pair(p, q)
    ef = _expected_features(pp)
    neg_h = pp.neg_entropy[..., None]
    kl_pp = neg_h - (pp.c[:, :, None, :] - ef @ np.swapaxes(pp.Wt, -1, -2))  # (Q, N, Kp, Kp)
    kl_pq = neg_h - (qq.c[:, None, :] - ef @ np.swapaxes(qq.Wt, -1, -2))  # (Q, N, Kp, Kq)
    num = logsumexp(pp.log_w[:, :, None, :] - kl_pp, axis=-1)
    den = logsumexp(qq.log_w[:, None, :] - kl_pq, axis=-1)
    return np.sum(np.exp(pp.log_w) * (num - den), axis=-1, dtype=np.float64)


KLFn = Callable[[_Mix, _Mix, int, np.random.Generator], NDArrayFloat]


@dataclass(frozen=True)
class Estimator:
    """A KL estimator of the registry.

    Attributes:
        name: registry key.
        fn: ``fn(p (Q, N), q (N,), num_samples, rng) -> (Q, N)`` on raw mixture arrays.
        unbiased: whether its expectation is the true KL.
        description: one line for help texts and reports.
    """

    name: str
    fn: KLFn
    unbiased: bool
    description: str


ESTIMATORS: Final[dict[str, Estimator]] = {
    e.name: e
    for e in (
        Estimator("mc", _kl_mc, True, "plain Monte Carlo, i.i.d. samples of p"),
        Estimator("stratified", _kl_stratified, True, "systematic sampling over p's mixture components"),
        Estimator(
            "stratified_cv",
            _kl_stratified_cv,
            True,
            "stratified + closed-form matched-Gaussian control variate",
        ),
        Estimator("variational", _kl_variational, False, "Hershey & Olsen variational approximation (closed form)"),
    )
}
DEFAULT_ESTIMATOR: Final = "stratified_cv"


def _estimator(name: str) -> Estimator:
    try:
        return ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"unknown KL estimator {name!r}; known: {sorted(ESTIMATORS)}") from None


def _check_compatible(p: TrajectoryGMM, q: TrajectoryGMM) -> None:
    if p.num_steps != q.num_steps:
        raise ValueError(f"mixtures have different step counts F: {p.num_steps} and {q.num_steps}")


def kl_divergence(
    p: TrajectoryGMM,
    q: TrajectoryGMM,
    num_samples: int = DEFAULT_NUM_SAMPLES,
    rng: np.random.Generator | None = None,
    estimator: str = DEFAULT_ESTIMATOR,
) -> NDArrayFloat:
    """Estimate ``KL[p || q]`` between trajectory GMMs (paper Eq. 2), in nats.

    Args:
        p: mixtures of batch shape (...p), e.g. conditional predictions.
        q: mixtures of batch shape (...q) broadcasting with (...p), e.g. marginal predictions;
            K may differ from p's, F must match.
        num_samples: samples of p per estimate (ignored by ``"variational"``).
        rng: random generator; ``None`` uses ``np.random.default_rng(0)`` (deterministic).
        estimator: a key of `ESTIMATORS`.

    Returns:
        (...) the estimates, the broadcast batch shape; unbiased estimators may be slightly negative
        when the KL is near zero.
    """
    _check_compatible(p, q)
    est = _estimator(estimator)
    rng = np.random.default_rng(0) if rng is None else rng
    batch = np.broadcast_shapes(p.batch_shape, q.batch_shape)
    size = math.prod(batch)
    pm = _mix(p.broadcast_to(batch).reshape((1, size)))
    qm = _mix(q.broadcast_to(batch).reshape((size,)))
    return est.fn(pm, qm, num_samples, rng).reshape(batch)


def kl_matrix(
    conditionals: TrajectoryGMM,
    marginal: TrajectoryGMM,
    num_samples: int = DEFAULT_NUM_SAMPLES,
    rng: np.random.Generator | None = None,
    estimator: str = DEFAULT_ESTIMATOR,
) -> NDArrayFloat:
    """KL of every target's conditional prediction (per query) from its marginal.

    Args:
        conditionals: (Q, N) mixtures: target n's prediction given query q.
        marginal: (N,) the targets' marginal predictions.
        num_samples: samples per (query, target) estimate.
        rng: random generator; ``None`` uses ``np.random.default_rng(0)``.
        estimator: a key of `ESTIMATORS`.

    Returns:
        (Q, N) ``KL[p(S^n | s_q) || p(S^n)]`` estimates, nats.
    """
    _check_compatible(conditionals, marginal)
    if len(conditionals.batch_shape) != 2 or len(marginal.batch_shape) != 1:
        raise ValueError(
            f"conditionals must have batch (Q, N) and marginal (N,); got {conditionals.batch_shape} "
            f"and {marginal.batch_shape}"
        )
    if conditionals.batch_shape[1] != marginal.batch_shape[0]:
        raise ValueError(
            f"conditionals have N={conditionals.batch_shape[1]} targets, marginal N={marginal.batch_shape[0]}"
        )
    est = _estimator(estimator)
    rng = np.random.default_rng(0) if rng is None else rng
    return est.fn(_mix(conditionals), _mix(marginal), num_samples, rng)


def mutual_information(
    query_weights: NDArrayFloat,
    conditionals: TrajectoryGMM,
    marginal: TrajectoryGMM,
    num_samples: int = DEFAULT_NUM_SAMPLES,
    rng: np.random.Generator | None = None,
    estimator: str = DEFAULT_ESTIMATOR,
) -> NDArrayFloat:
    """Interactivity score: mutual information between a query agent's and each target's future.

    ``I(A, B_n) ~= sum_q w_q KL[p(S^{B_n} | s^A_q) || p(S^{B_n})]`` (paper Eq. 3 and Method), where
    the queries ``s^A_q`` are the top-6 modes of A's marginal (`query_modes`) and ``w_q`` their
    renormalised probabilities.

    Args:
        query_weights: (Q,) non-negative query weights, used as given (normally summing to 1).
        conditionals: (Q, N) mixtures: target n's prediction given query q.
        marginal: (N,) the targets' marginal predictions.
        num_samples: samples per (query, target) KL estimate (`DEFAULT_NUM_SAMPLES`).
        rng: random generator; ``None`` uses ``np.random.default_rng(0)`` (deterministic).
        estimator: a key of `ESTIMATORS` (`DEFAULT_ESTIMATOR`).

    Returns:
        (N,) MI estimates in nats. Not clipped: with unbiased estimators a target whose conditionals
        equal its marginal scores 0 up to noise, which may be slightly negative.
    """
    w = np.asarray(query_weights, dtype=np.float64)
    if w.shape != conditionals.batch_shape[:1]:
        raise ValueError(f"query_weights: expected shape {conditionals.batch_shape[:1]}, got {w.shape}")
    if np.any(w < 0.0) or not np.all(np.isfinite(w)):
        raise ValueError("query_weights: must be finite and non-negative")
    kl = kl_matrix(conditionals, marginal, num_samples, rng, estimator)
    return np.asarray(w @ kl)


def kl_step_indices(num_steps: int, stride: int) -> NDArrayInt:
    """Future steps a strided KL uses: every ``stride``-th step, ending at the horizon.

    A KL between trajectory mixtures over a subset of the steps is the KL of their marginals on those
    steps, a lower bound of the full one (data processing); the fast select path (``SelectionConfig.
    kl_stride``, the fused graph's metadata) ranks with it because the ranking, not the value, decides.

    Args:
        num_steps: F.
        stride: >= 1 (1: all steps).

    Returns:
        (F',) int64 indices ``stride - 1, 2 stride - 1, ...`` (F' = F // stride; the last is F - 1 when
        ``stride`` divides F).

    Raises:
        ValueError: ``stride`` < 1 or > F.
    """
    if not 1 <= stride <= num_steps:
        raise ValueError(f"KL stride: expected 1 <= stride <= F = {num_steps}, got {stride}")
    return np.arange(stride - 1, num_steps, stride, dtype=np.int64)


MI_REFERENCES: Final = ("marginal", "query_mixture")
"""What the conditionals are compared with in `mutual_information`: the model's marginal prediction
(``"marginal"``, paper Eq. 3) or `query_mixture`, the conditionals averaged over the queries."""


def query_mixture(query_weights: NDArrayFloat, conditionals: TrajectoryGMM) -> TrajectoryGMM:
    """The targets' predictions averaged over the queries: ``sum_q w_q p(S^n | s_q)``.

    This is the marginal that the query distribution implies, so with it as the reference the score is
    the exact mutual information between the (discrete) query and the target's future: it is >= 0 and
    exactly 0 for a target whose conditionals do not depend on the query, whatever the model's own
    marginal head predicts. With the marginal head as the reference (the paper's Eq. 3), any
    disagreement between the two heads adds to every target's score, query-independent or not.

    Args:
        query_weights: (Q,) non-negative query weights (normalised here).
        conditionals: (Q, N) mixtures with K modes.

    Returns:
        (N,) mixtures with Q * K modes (mode q * K + k is query q's mode k, weight w_q pi_qk).

    Raises:
        ValueError: weights of the wrong shape, negative, non-finite or all zero.
    """
    w = np.asarray(query_weights, dtype=np.float64)
    if len(conditionals.batch_shape) != 2 or w.shape != conditionals.batch_shape[:1]:
        raise ValueError(f"query_weights: expected shape {conditionals.batch_shape[:1]} for conditionals of batch "
                         f"(Q, N), got {w.shape} and {conditionals.batch_shape}")
    if np.any(w < 0.0) or not np.all(np.isfinite(w)) or w.sum() <= 0.0:
        raise ValueError("query_weights: must be finite, non-negative and not all zero")
    q, n = conditionals.batch_shape
    k, f = conditionals.num_modes, conditionals.num_steps
    with np.errstate(divide="ignore"):
        log_w = np.log(w / w.sum())
    logits = log_w[:, None, None] + conditionals.log_mode_probs().astype(np.float64)  # (Q, N, K)

    def to_targets(a: NDArrayFloat, tail: tuple[int, ...]) -> NDArrayFloat:
        return np.moveaxis(np.asarray(a), 0, 1).reshape((n, q * k, *tail))

    return TrajectoryGMM(
        logits=np.maximum(to_targets(logits, ()), -1e30),  # a zero-weight query: finite, never drawn
        means=to_targets(conditionals.means, (f, 2)),
        log_sigmas=to_targets(conditionals.log_sigmas, (f, 2)),
        rho=to_targets(conditionals.rho, (f,)),
    )


def query_modes(query_marginal: TrajectoryGMM, top_k: int = TOP_MODES) -> tuple[NDArrayFloat, NDArrayFloat]:
    """The conditional queries of the MI estimate: the query agent's most likely marginal modes.

    Args:
        query_marginal: the query agent's marginal prediction, batch shape ``()``.
        top_k: modes kept (6 in the paper).

    Returns:
        Trajectories (Q, F, 2) and their renormalised probabilities (Q,), Q = min(top_k, K), most
        likely first.
    """
    if query_marginal.batch_shape:
        raise ValueError(f"query_marginal: expected batch shape (), got {query_marginal.batch_shape}")
    top = query_marginal.top_k(top_k)
    return top.means, top.mode_probs()


def delta_log_likelihood(
    future_xy: NDArrayFloat,
    conditional: TrajectoryGMM,
    marginal: TrajectoryGMM,
    valid: NDArrayBool | None = None,
) -> NDArrayFloat:
    """Change in log likelihood of the targets' observed futures due to conditioning (paper Eq. 1).

    Args:
        future_xy: (N, F, 2) ground-truth futures of the targets.
        conditional: (N,) predictions given the query's observed future.
        marginal: (N,) marginal predictions.
        valid: (N, F) validity of ``future_xy``; ``None`` means all valid.

    Returns:
        (N,) ``log p(s^B | s^A) - log p(s^B)``; rows with no valid step give 0.
    """
    return conditional.log_prob(future_xy, valid) - marginal.log_prob(future_xy, valid)
