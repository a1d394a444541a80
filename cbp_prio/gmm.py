"""Trajectory Gaussian mixtures: the distribution a CBP model predicts for one agent (paper Eqs. 4-6).

A `TrajectoryGMM` holds K modes whose weights are shared by every time step, and per step an
independent bivariate Gaussian (sigma_x, sigma_y, correlation rho) around each mode's waypoint:

    p(s) = sum_k pi_k prod_t N(s_t | mu_kt, Sigma_kt).

Any leading batch shape ``(...)`` is allowed (agents, queries x agents, ...). All densities are
computed in log space (`bivariate_normal_logpdf`, a log-sum-exp over modes), so points far from every
mode give large negative, finite log densities, never ``-inf`` or NaN.

Shapes: K modes, F future steps; ``(...)`` the batch shape.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt

LOG_2PI: Final = math.log(2.0 * math.pi)
RHO_LIMIT: Final = 1.0 - 1e-6
"""Correlations produced by `TrajectoryGMM.transform` / `from_covariance` are clipped to +-this."""


def bivariate_normal_logpdf(
    dx: NDArrayFloat, dy: NDArrayFloat, log_sx: NDArrayFloat, log_sy: NDArrayFloat, rho: NDArrayFloat
) -> NDArrayFloat:
    """Log density of a bivariate normal at an offset from its mean (the one formula used everywhere).

    ``log N = -log(2 pi) - log sx - log sy - 0.5 log(1 - rho^2)
    - (zx^2 + zy^2 - 2 rho zx zy) / (2 (1 - rho^2))`` with ``zx = dx / sx``, ``zy = dy / sy``.
    The torch training loss mirrors this function and is tested against it.

    Args:
        dx: (...) x offset of the point from the mean, metres.
        dy: (...) y offset, metres.
        log_sx: (...) log of the x standard deviation.
        log_sy: (...) log of the y standard deviation.
        rho: (...) correlation coefficient, in (-1, 1).

    Returns:
        (...) the log density (all inputs broadcast together).
    """
    one_minus_r2 = 1.0 - rho * rho
    zx = dx * np.exp(-log_sx)
    zy = dy * np.exp(-log_sy)
    quad = (zx * zx + zy * zy - 2.0 * rho * zx * zy) / one_minus_r2
    return -LOG_2PI - log_sx - log_sy - 0.5 * np.log(one_minus_r2) - 0.5 * quad


def logsumexp(a: NDArrayFloat, axis: int = -1) -> NDArrayFloat:
    """Stable ``log(sum(exp(a)))`` along one axis (numpy only); all ``-inf`` gives ``-inf``.

    Args:
        a: (...) values.
        axis: the axis reduced.

    Returns:
        ``a`` with ``axis`` removed.
    """
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    out = np.log(np.sum(np.exp(a - m), axis=axis)) + np.squeeze(m, axis=axis)
    return np.asarray(out)


def log_softmax(logits: NDArrayFloat, axis: int = -1) -> NDArrayFloat:
    """Log of the softmax along one axis.

    Args:
        logits: (..., K) unnormalised log weights.
        axis: the normalised axis.

    Returns:
        (..., K) log probabilities.
    """
    return logits - np.expand_dims(logsumexp(logits, axis=axis), axis)


def _as_float(name: str, value: Any) -> NDArrayFloat:
    arr = np.asarray(value)
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"TrajectoryGMM.{name}: contains NaN or infinite values")
    return arr


@dataclass(frozen=True)
class TrajectoryGMM:
    """A batch of trajectory Gaussian mixtures (MultiPath-style, weights shared over time).

    Attributes:
        logits: (..., K) unnormalised log mode weights (softmax gives pi).
        means: (..., K, F, 2) per-step waypoint means, metres.
        log_sigmas: (..., K, F, 2) log of the per-step x and y standard deviations.
        rho: (..., K, F) per-step x-y correlation, strictly inside (-1, 1).

    Raises:
        ValueError: naming the field, on inconsistent shapes, NaN/inf or ``|rho| >= 1``.
    """

    logits: NDArrayFloat
    means: NDArrayFloat
    log_sigmas: NDArrayFloat
    rho: NDArrayFloat

    def __post_init__(self) -> None:
        logits = _as_float("logits", self.logits)
        means = _as_float("means", self.means)
        log_sigmas = _as_float("log_sigmas", self.log_sigmas)
        rho = _as_float("rho", self.rho)
        if logits.ndim < 1 or logits.shape[-1] < 1:
            raise ValueError(f"TrajectoryGMM.logits: expected shape (..., K) with K >= 1, got {logits.shape}")
        if means.ndim != logits.ndim + 2 or means.shape[:-2] != logits.shape or means.shape[-1] != 2:
            raise ValueError(
                f"TrajectoryGMM.means: expected shape {logits.shape + ('F', 2)} to match logits, got {means.shape}"
            )
        if log_sigmas.shape != means.shape:
            raise ValueError(f"TrajectoryGMM.log_sigmas: expected shape {means.shape}, got {log_sigmas.shape}")
        if rho.shape != means.shape[:-1]:
            raise ValueError(f"TrajectoryGMM.rho: expected shape {means.shape[:-1]}, got {rho.shape}")
        if rho.size and float(np.max(np.abs(rho))) >= 1.0:
            raise ValueError("TrajectoryGMM.rho: correlations must lie strictly inside (-1, 1)")
        object.__setattr__(self, "logits", logits)
        object.__setattr__(self, "means", means)
        object.__setattr__(self, "log_sigmas", log_sigmas)
        object.__setattr__(self, "rho", rho)

    # ------------------------------------------------------------------ shape helpers
    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The leading batch shape ``(...)``."""
        return tuple(self.logits.shape[:-1])

    @property
    def num_modes(self) -> int:
        """K, the number of modes."""
        return int(self.logits.shape[-1])

    @property
    def num_steps(self) -> int:
        """F, the number of future steps."""
        return int(self.means.shape[-2])

    def __getitem__(self, index: Any) -> TrajectoryGMM:
        """Index the leading batch dimensions (numpy basic or advanced indexing, no Ellipsis).

        Args:
            index: an index valid for an array of shape ``batch_shape``.

        Returns:
            The selected mixtures, batch shape as numpy indexing gives.
        """
        if index is Ellipsis or (isinstance(index, tuple) and any(i is Ellipsis for i in index)):
            raise IndexError("TrajectoryGMM: Ellipsis is not supported; index the batch dimensions only")
        if not self.batch_shape:
            raise IndexError("TrajectoryGMM: a mixture with empty batch shape cannot be indexed")
        np.empty(self.batch_shape, dtype=np.bool_)[index]  # raises IndexError on too many indices
        return TrajectoryGMM(self.logits[index], self.means[index], self.log_sigmas[index], self.rho[index])

    def take(self, index: Any) -> TrajectoryGMM:
        """Same as ``gmm[index]``: index the leading batch dimensions.

        Args:
            index: an index valid for an array of shape ``batch_shape``.

        Returns:
            The selected mixtures.
        """
        return self[index]

    def at_steps(self, steps: Any) -> TrajectoryGMM:
        """The mixtures at a subset of future steps (weights unchanged: the marginal over the other steps).

        Args:
            steps: (F',) step indices (numpy indexing of the step axis).

        Returns:
            The mixtures with F' steps.
        """
        idx = np.asarray(steps)
        return TrajectoryGMM(self.logits, self.means[..., idx, :], self.log_sigmas[..., idx, :], self.rho[..., idx])

    def reshape(self, batch_shape: Sequence[int]) -> TrajectoryGMM:
        """Reshape the batch dimensions.

        Args:
            batch_shape: the new batch shape (same number of elements; -1 allowed once).

        Returns:
            The same mixtures with batch shape ``batch_shape``.
        """
        shape = tuple(batch_shape)
        k, f = self.num_modes, self.num_steps
        return TrajectoryGMM(
            self.logits.reshape(shape + (k,)),
            self.means.reshape(shape + (k, f, 2)),
            self.log_sigmas.reshape(shape + (k, f, 2)),
            self.rho.reshape(shape + (k, f)),
        )

    def broadcast_to(self, batch_shape: Sequence[int]) -> TrajectoryGMM:
        """Broadcast the batch dimensions (read-only views, no copy).

        Args:
            batch_shape: the target batch shape.

        Returns:
            The mixtures with batch shape ``batch_shape``.
        """
        shape = tuple(batch_shape)
        k, f = self.num_modes, self.num_steps
        return TrajectoryGMM(
            np.broadcast_to(self.logits, shape + (k,)),
            np.broadcast_to(self.means, shape + (k, f, 2)),
            np.broadcast_to(self.log_sigmas, shape + (k, f, 2)),
            np.broadcast_to(self.rho, shape + (k, f)),
        )

    @staticmethod
    def stack(gmms: Sequence[TrajectoryGMM], axis: int = 0) -> TrajectoryGMM:
        """Stack mixtures of equal batch shape, K and F along a new batch axis.

        Args:
            gmms: the mixtures, each of batch shape ``(...)``.
            axis: where the new batch axis goes (non-negative, at most ``len(...)``).

        Returns:
            Mixtures of batch shape ``(...)`` with ``len(gmms)`` inserted at ``axis``.
        """
        if axis < 0:
            raise ValueError("TrajectoryGMM.stack: axis must be non-negative (batch axes only)")
        return TrajectoryGMM(
            np.stack([g.logits for g in gmms], axis=axis),
            np.stack([g.means for g in gmms], axis=axis),
            np.stack([g.log_sigmas for g in gmms], axis=axis),
            np.stack([g.rho for g in gmms], axis=axis),
        )

    # ------------------------------------------------------------------ probabilities
    def mode_probs(self) -> NDArrayFloat:
        """Mode probabilities pi (softmax of the logits).

        Returns:
            (..., K) probabilities summing to one.
        """
        return np.exp(log_softmax(self.logits))

    def log_mode_probs(self) -> NDArrayFloat:
        """Log mode probabilities.

        Returns:
            (..., K) log pi.
        """
        return log_softmax(self.logits)

    def covariance(self) -> NDArrayFloat:
        """Per-step 2x2 covariance matrices.

        Returns:
            (..., K, F, 2, 2) covariances ``[[sx^2, rho sx sy], [rho sx sy, sy^2]]``.
        """
        s = np.exp(self.log_sigmas)
        sx, sy = s[..., 0], s[..., 1]
        cxy = self.rho * sx * sy
        row0 = np.stack([sx * sx, cxy], axis=-1)
        row1 = np.stack([cxy, sy * sy], axis=-1)
        return np.stack([row0, row1], axis=-2)

    @staticmethod
    def from_covariance(logits: NDArrayFloat, means: NDArrayFloat, covariance: NDArrayFloat) -> TrajectoryGMM:
        """Build a mixture from full 2x2 covariances.

        Args:
            logits: (..., K) mode logits.
            means: (..., K, F, 2) means.
            covariance: (..., K, F, 2, 2) symmetric positive-definite covariances.

        Returns:
            The mixture; correlations are clipped to +-`RHO_LIMIT`.
        """
        cov = np.asarray(covariance)
        if cov.shape != np.shape(means) + (2,):
            raise ValueError(f"TrajectoryGMM.covariance: expected shape {np.shape(means) + (2,)}, got {cov.shape}")
        var_x, var_y = cov[..., 0, 0], cov[..., 1, 1]
        if np.any(var_x <= 0.0) or np.any(var_y <= 0.0):
            raise ValueError("TrajectoryGMM.covariance: variances must be positive")
        cxy = 0.5 * (cov[..., 0, 1] + cov[..., 1, 0])
        log_sigmas = 0.5 * np.log(np.stack([var_x, var_y], axis=-1))
        rho = np.clip(cxy / np.sqrt(var_x * var_y), -RHO_LIMIT, RHO_LIMIT)
        return TrajectoryGMM(np.asarray(logits), np.asarray(means), log_sigmas, rho)

    def step_log_density(self, traj: NDArrayFloat) -> NDArrayFloat:
        """Per-mode, per-step log densities of trajectories (no mode weights, no masking).

        Args:
            traj: (..., F, 2) trajectories whose batch shape broadcasts against ``batch_shape``.

        Returns:
            (..., K, F) ``log N(traj_t | mu_kt, Sigma_kt)``.
        """
        x = np.asarray(traj)[..., None, :, :]
        d = x - self.means
        return bivariate_normal_logpdf(d[..., 0], d[..., 1], self.log_sigmas[..., 0], self.log_sigmas[..., 1], self.rho)

    def log_prob(self, traj: NDArrayFloat, valid: NDArrayBool | None = None) -> NDArrayFloat:
        """Log density of trajectories under the mixture (paper Eq. 5), invalid steps skipped.

        ``log p(s) = logsumexp_k [log pi_k + sum_{t valid} log N(s_t | mu_kt, Sigma_kt)]``.
        A row with no valid step gets ``log 1 = 0`` (the empty product).

        Args:
            traj: (..., F, 2) trajectories; the batch shape ``(...)`` broadcasts against the
                mixture's (e.g. samples ``(S, ...)`` against a mixture of batch ``(...)``).
            valid: (..., F) mask broadcasting like ``traj``; ``None`` means all steps valid.
                Values of ``traj`` at invalid steps are never read.

        Returns:
            (...) log densities, the broadcast batch shape.
        """
        x = np.asarray(traj)
        if x.shape[-2:] != (self.num_steps, 2):
            raise ValueError(f"TrajectoryGMM.log_prob: traj must end in ({self.num_steps}, 2), got {x.shape}")
        if valid is not None:
            v = np.asarray(valid, dtype=bool)
            x = np.where(v[..., None], x, 0.0)
            lp = self.step_log_density(x)
            lp = np.where(v[..., None, :], lp, 0.0)
        else:
            lp = self.step_log_density(x)
        return logsumexp(self.log_mode_probs() + lp.sum(axis=-1), axis=-1)

    # ------------------------------------------------------------------ sampling, modes
    def sample(self, n: int, rng: np.random.Generator) -> NDArrayFloat:
        """Draw independent trajectories.

        Args:
            n: number of samples S per mixture.
            rng: the random generator.

        Returns:
            (S, ..., F, 2) samples.
        """
        batch = self.batch_shape
        cum = np.cumsum(self.mode_probs(), axis=-1)
        u = rng.random((n,) + batch)
        k = np.minimum((cum < u[..., None]).sum(axis=-1), self.num_modes - 1)
        z = rng.standard_normal((n,) + batch + (self.num_steps, 2))
        return self._component_draw(k, z)

    def _component_draw(self, k: NDArrayInt, z: NDArrayFloat) -> NDArrayFloat:
        """Map standard normals through chosen components: ``x = mu_k + L_k z``.

        Args:
            k: (S, ...) component index of each sample.
            z: (S, ..., F, 2) standard normal draws.

        Returns:
            (S, ..., F, 2) samples.
        """
        idx = np.moveaxis(k, 0, -1)  # (..., S)
        mu = np.moveaxis(np.take_along_axis(self.means, idx[..., None, None], axis=-3), -3, 0)
        ls = np.moveaxis(np.take_along_axis(self.log_sigmas, idx[..., None, None], axis=-3), -3, 0)
        r = np.moveaxis(np.take_along_axis(self.rho, idx[..., None], axis=-2), -2, 0)
        s = np.exp(ls)
        x = mu[..., 0] + s[..., 0] * z[..., 0]
        y = mu[..., 1] + s[..., 1] * (r * z[..., 0] + np.sqrt(1.0 - r * r) * z[..., 1])
        return np.stack([x, y], axis=-1)

    def top_k(self, k: int) -> TrajectoryGMM:
        """Keep the k most likely modes, renormalised, sorted by probability (descending).

        Args:
            k: modes kept (capped at K).

        Returns:
            A mixture with ``min(k, K)`` modes.
        """
        if k < 1:
            raise ValueError(f"TrajectoryGMM.top_k: k must be >= 1, got {k}")
        k = min(k, self.num_modes)
        order = np.argsort(-self.logits, axis=-1, kind="stable")[..., :k]
        logits = np.take_along_axis(self.logits, order, axis=-1)
        means = np.take_along_axis(self.means, order[..., None, None], axis=-3)
        log_sigmas = np.take_along_axis(self.log_sigmas, order[..., None, None], axis=-3)
        rho = np.take_along_axis(self.rho, order[..., None], axis=-2)
        return TrajectoryGMM(log_softmax(logits), means, log_sigmas, rho)

    # ------------------------------------------------------------------ frames, export
    def transform(self, world_from_local: NDArrayFloat, origin_xy: NDArrayFloat) -> TrajectoryGMM:
        """Express the mixture in another frame: ``x' = R x + origin``, ``Sigma' = R Sigma R^T``.

        Args:
            world_from_local: (2, 2) rotation R (any invertible matrix is accepted).
            origin_xy: (2,) position of this frame's origin in the target frame.

        Returns:
            The mixture in the target frame (same weights; covariances transformed exactly).
        """
        R = np.asarray(world_from_local, dtype=self.means.dtype)
        o = np.asarray(origin_xy, dtype=self.means.dtype)
        if R.shape != (2, 2) or o.shape != (2,):
            raise ValueError(f"TrajectoryGMM.transform: expected (2, 2) and (2,), got {R.shape} and {o.shape}")
        means = self.means @ R.T + o
        cov = np.einsum("ij,...jk,lk->...il", R, self.covariance(), R, optimize=True)
        return TrajectoryGMM.from_covariance(self.logits, means, cov)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested lists.

        Returns:
            ``{"logits": ..., "means": ..., "log_sigmas": ..., "rho": ...}``.
        """
        return {
            "logits": self.logits.tolist(),
            "means": self.means.tolist(),
            "log_sigmas": self.log_sigmas.tolist(),
            "rho": self.rho.tolist(),
        }

    @staticmethod
    def from_dict(data: dict[str, Any]) -> TrajectoryGMM:
        """Inverse of `to_dict`.

        Args:
            data: a mapping with keys ``logits``, ``means``, ``log_sigmas``, ``rho``.

        Returns:
            The mixture (float64).
        """
        return TrajectoryGMM(
            np.asarray(data["logits"], dtype=np.float64),
            np.asarray(data["means"], dtype=np.float64),
            np.asarray(data["log_sigmas"], dtype=np.float64),
            np.asarray(data["rho"], dtype=np.float64),
        )
