"""Prediction metrics of the paper's Results section, over the top-6 modes, and a constant-velocity baseline.

All per-row metrics take a `TrajectoryGMM` of batch shape (...), the ground truth ``truth (..., F, 2)``
and its mask ``valid (..., F)``, keep the ``top_k`` most likely modes (renormalised), and return one
value per row, shape (...). A row with no valid step returns NaN; `mean_and_se` ignores NaN rows.

- ``wADE^6 = (1/T_valid) sum_t sum_k pi_k ||s_t - mu_kt||`` (`weighted_ade`).
- ``minADE^6 = min_k (1/T_valid) sum_t ||s_t - mu_kt||`` (`min_ade`).
- ``minFDE^6 = min_k ||s_T - mu_kT||`` at the last valid step T (`min_fde`).
- miss (Argoverse): ``minFDE^6 > threshold_m`` (`miss_rate`; 1.0 miss, 0.0 hit; its mean is the rate).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat
from cbp_prio.config import DT_S, FUTURE_STEPS, TOP_MODES
from cbp_prio.gmm import TrajectoryGMM

MISS_THRESHOLD_M: Final = 2.0
"""Final-displacement threshold of a miss (Argoverse)."""


def _distances(
    gmm: TrajectoryGMM, truth: NDArrayFloat, valid: NDArrayBool, top_k: int
) -> tuple[TrajectoryGMM, NDArrayFloat, NDArrayBool, NDArrayFloat]:
    """Top-k modes, per-mode per-step distances (0 where invalid), the mask and valid counts."""
    top = gmm.top_k(top_k)
    v = np.asarray(valid, dtype=bool)
    x = np.where(v[..., None], np.asarray(truth, dtype=np.float64), 0.0)
    d = np.linalg.norm(x[..., None, :, :] - top.means, axis=-1)  # (..., K, F)
    d = np.where(v[..., None, :], d, 0.0)
    count = v.sum(axis=-1).astype(np.float64)
    return top, d, v, count


def weighted_ade(gmm: TrajectoryGMM, truth: NDArrayFloat, valid: NDArrayBool, top_k: int = TOP_MODES) -> NDArrayFloat:
    """Probability-weighted average displacement error over the top-k modes (paper's wADE^6).

    Args:
        gmm: predictions, batch shape (...).
        truth: (..., F, 2) ground-truth positions.
        valid: (..., F) validity of ``truth``.
        top_k: modes kept, renormalised.

    Returns:
        (...) wADE in metres; NaN where no step is valid.
    """
    top, d, _, count = _distances(gmm, truth, valid, top_k)
    total = np.einsum("...k,...kf->...", top.mode_probs(), d)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


def min_ade(gmm: TrajectoryGMM, truth: NDArrayFloat, valid: NDArrayBool, top_k: int = TOP_MODES) -> NDArrayFloat:
    """Minimum over the top-k modes of the average displacement error (minADE^6).

    Args:
        gmm: predictions, batch shape (...).
        truth: (..., F, 2) ground-truth positions.
        valid: (..., F) validity of ``truth``.
        top_k: modes considered.

    Returns:
        (...) minADE in metres; NaN where no step is valid.
    """
    _, d, _, count = _distances(gmm, truth, valid, top_k)
    best = d.sum(axis=-1).min(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, best / count, np.nan)


def _final_distance(gmm: TrajectoryGMM, truth: NDArrayFloat, valid: NDArrayBool, top_k: int) -> NDArrayFloat:
    _, d, v, count = _distances(gmm, truth, valid, top_k)
    f = v.shape[-1]
    last = f - 1 - np.argmax(v[..., ::-1], axis=-1)  # (...) index of the last valid step
    at_last = np.take_along_axis(d, np.broadcast_to(last[..., None, None], d.shape[:-1] + (1,)), axis=-1)
    return np.where(count > 0, at_last[..., 0].min(axis=-1), np.nan)


def min_fde(gmm: TrajectoryGMM, truth: NDArrayFloat, valid: NDArrayBool, top_k: int = TOP_MODES) -> NDArrayFloat:
    """Minimum over the top-k modes of the displacement at the last valid step (minFDE^6).

    Args:
        gmm: predictions, batch shape (...).
        truth: (..., F, 2) ground-truth positions.
        valid: (..., F) validity of ``truth``.
        top_k: modes considered.

    Returns:
        (...) minFDE in metres; NaN where no step is valid.
    """
    return _final_distance(gmm, truth, valid, top_k)


def miss_rate(
    gmm: TrajectoryGMM,
    truth: NDArrayFloat,
    valid: NDArrayBool,
    threshold_m: float = MISS_THRESHOLD_M,
    top_k: int = TOP_MODES,
) -> NDArrayFloat:
    """Per-row miss indicator (Argoverse): every top-k mode ends farther than the threshold.

    Args:
        gmm: predictions, batch shape (...).
        truth: (..., F, 2) ground-truth positions.
        valid: (..., F) validity of ``truth``.
        threshold_m: miss threshold on the final (last valid) displacement.
        top_k: modes considered.

    Returns:
        (...) 1.0 for a miss, 0.0 otherwise, NaN where no step is valid; the mean over rows
        (`mean_and_se`) is the miss rate.
    """
    fde = _final_distance(gmm, truth, valid, top_k)
    with np.errstate(invalid="ignore"):
        return np.where(np.isnan(fde), np.nan, (fde > threshold_m).astype(np.float64))


def mean_and_se(values: NDArrayFloat) -> tuple[float, float]:
    """Mean and its standard error, ignoring NaN entries.

    Args:
        values: (...) per-row metric values.

    Returns:
        ``(mean, std(ddof=1) / sqrt(n))`` over the n non-NaN values; ``(nan, nan)`` if n = 0 and
        ``(mean, nan)`` if n = 1.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[~np.isnan(v)]
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size))


def constant_velocity_gmm(
    current_xy: NDArrayFloat,
    velocity: NDArrayFloat,
    future_steps: int = FUTURE_STEPS,
    dt_s: float = DT_S,
    sigma_m: float = 0.5,
    sigma_growth_mps: float = 0.5,
) -> TrajectoryGMM:
    """Single-mode constant-velocity prediction (baseline for evaluation and the planner's ``cv``).

    ``mu_t = current + velocity * t dt``, isotropic ``sigma_t = sigma_m + sigma_growth_mps * t dt``.

    Args:
        current_xy: (..., 2) current positions, metres.
        velocity: (..., 2) velocities, m/s.
        future_steps: F.
        dt_s: step length.
        sigma_m: standard deviation at t = 0.
        sigma_growth_mps: growth of the standard deviation per second of horizon.

    Returns:
        Mixture of batch shape (...) with K = 1, F = ``future_steps``.
    """
    if sigma_m <= 0.0 or sigma_growth_mps < 0.0:
        raise ValueError("constant_velocity_gmm: sigma_m must be > 0 and sigma_growth_mps >= 0")
    xy = np.asarray(current_xy, dtype=np.float64)
    v = np.asarray(velocity, dtype=np.float64)
    batch = np.broadcast_shapes(xy.shape[:-1], v.shape[:-1])
    t = dt_s * np.arange(1, future_steps + 1, dtype=np.float64)  # (F,)
    means = xy[..., None, None, :] + v[..., None, None, :] * t[:, None]  # (..., 1, F, 2)
    means = np.broadcast_to(means, batch + (1, future_steps, 2))
    log_sigmas = np.broadcast_to(np.log(sigma_m + sigma_growth_mps * t)[:, None], means.shape)
    return TrajectoryGMM(
        np.zeros(batch + (1,)),
        np.ascontiguousarray(means),
        np.ascontiguousarray(log_sigmas),
        np.zeros(batch + (1, future_steps)),
    )
