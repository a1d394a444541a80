"""Prediction metrics of the paper's Results section, over the top-6 modes, and a constant-velocity baseline.

All per-row metrics take a `TrajectoryGMM` of batch shape (...), the ground truth ``truth (..., F, 2)``
and its mask ``valid (..., F)``, keep the ``top_k`` most likely modes (renormalised), and return one
value per row, shape (...). A row with no valid step returns NaN; `mean_and_se` ignores NaN rows.

- ``wADE^6 = (1/T_valid) sum_t sum_k pi_k ||s_t - mu_kt||`` (`weighted_ade`).
- ``minADE^6 = min_k (1/T_valid) sum_t ||s_t - mu_kt||`` (`min_ade`).
- ``minFDE^6 = min_k ||s_T - mu_kT||`` at the last valid step T (`min_fde`).
- miss (Argoverse): ``minFDE^6 > threshold_m`` (`miss_rate`; 1.0 miss, 0.0 hit; its mean is the rate).

Ranking agreement: `top_k_overlap` (the share of one ranking's top k in another's).

Beside the paper's definitions, the leaderboards' own conventions (see docs/real_data.md for where
our numbers can and cannot be compared with published ones):

- `av2_metrics` (Argoverse 2 motion forecasting): over the first 6 s; the best of the top-6 modes
  is the one with the smallest displacement at the *last* step (not the last valid one; rows whose
  truth is missing there are not scored); minADE^6, minFDE^6, miss @ 2 m and brier-minFDE^6 =
  minFDE^6 + (1 - p_best)^2 are all taken for that mode.
- `womd_metrics` (Waymo Open Motion): at 3, 5 and 8 s, minADE (each mode's mean error over WOMD's
  2 Hz instants up to the horizon, minimum over modes), minFDE (at the horizon step; not scored where
  the truth is missing there) and miss rate with lateral / longitudinal thresholds in the
  ground-truth heading frame scaled by the current speed (`WOMD_MISS_THRESHOLDS`,
  `womd_speed_scale`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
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


def top_k_overlap(a: NDArrayInt, b: NDArrayInt, k: int) -> float:
    """|top-k of ``a`` ∩ top-k of ``b``| / k of two rankings (ids or positions, best first), ``k`` long or more.

    Raises:
        ValueError: a ranking shorter than ``k``.
    """
    if min(a.size, b.size) < k:
        raise ValueError(f"top-{k} overlap needs rankings of at least {k} agents, got {a.size} and {b.size}")
    return len(set(a[:k].tolist()) & set(b[:k].tolist())) / k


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


# ---------------------------------------------------------------------------------------------
# Leaderboard conventions

AV2_HORIZON_S: Final = 6.0
"""Argoverse 2 forecast horizon (60 steps at 10 Hz = 30 at 5 Hz)."""
AV2_MISS_THRESHOLD_M: Final = 2.0
"""Argoverse 2 miss radius on the endpoint of the best (min-FDE) mode."""


def _horizon_steps(horizon_s: float, dt_s: float, num_steps: int) -> int:
    """Number of model steps that end exactly at ``horizon_s``; raises if it is not on the grid or too long."""
    steps = int(round(horizon_s / dt_s))
    if steps < 1 or abs(steps * dt_s - horizon_s) > 1e-6:
        raise ValueError(f"horizon {horizon_s} s is not a whole number of {dt_s} s steps")
    if steps > num_steps:
        raise ValueError(f"horizon {horizon_s} s needs {steps} steps; the predictions have {num_steps}")
    return steps


def av2_metrics(
    gmm: TrajectoryGMM,
    truth: NDArrayFloat,
    valid: NDArrayBool,
    dt_s: float = DT_S,
    horizon_s: float = AV2_HORIZON_S,
    miss_threshold_m: float = AV2_MISS_THRESHOLD_M,
    top_k: int = TOP_MODES,
) -> dict[str, NDArrayFloat]:
    """Argoverse 2 metrics per row: the best of the top-k modes chosen by endpoint error at the horizon.

    For the top-k modes (probabilities renormalised over them, as AV2 requires probabilities that
    sum to one), ``FDE_k = ||s_T - mu_kT||`` at the horizon step T, ``best = argmin_k FDE_k``, then
    ``minFDE = FDE_best``, ``minADE = mean_t ||s_t - mu_best,t||`` over the valid steps t <= T,
    ``miss = minFDE > miss_threshold_m`` and ``brier-minFDE = minFDE + (1 - p_best)^2``.

    Args:
        gmm: predictions, batch shape (...), F >= the horizon's steps.
        truth: (..., F, 2) ground-truth positions.
        valid: (..., F) validity of ``truth``.
        dt_s: step length of the predictions.
        horizon_s: evaluation horizon (6 s).
        miss_threshold_m: miss radius (2 m).
        top_k: modes considered (6).

    Returns:
        ``{"minade6", "minfde6", "miss_rate", "brier_minfde6"}``, each (...) per-row values (miss:
        1.0 / 0.0); NaN where the truth is not valid at the horizon step.

    Raises:
        ValueError: the horizon is not on the step grid or beyond the predictions.
    """
    T = _horizon_steps(horizon_s, dt_s, gmm.num_steps)
    top = gmm.top_k(top_k)
    v = np.asarray(valid, dtype=bool)[..., :T]
    x = np.where(v[..., None], np.asarray(truth, dtype=np.float64)[..., :T, :], 0.0)
    d = np.linalg.norm(x[..., None, :, :] - top.means[..., :T, :], axis=-1)  # (..., K, T)
    scored = v[..., -1]
    best = np.argmin(d[..., -1], axis=-1)  # (...)
    d_best = np.take_along_axis(d, best[..., None, None], axis=-2)[..., 0, :]  # (..., T)
    p_best = np.take_along_axis(top.mode_probs(), best[..., None], axis=-1)[..., 0]
    fde = d_best[..., -1]
    ade = np.where(v, d_best, 0.0).sum(axis=-1) / np.maximum(v.sum(axis=-1), 1)
    nan = np.full(fde.shape, np.nan)
    return {
        "minade6": np.where(scored, ade, nan),
        "minfde6": np.where(scored, fde, nan),
        "miss_rate": np.where(scored, (fde > miss_threshold_m).astype(np.float64), nan),
        "brier_minfde6": np.where(scored, fde + (1.0 - p_best) ** 2, nan),
    }


@dataclass(frozen=True)
class WomdMissThreshold:
    """One WOMD measurement step: its time and the miss thresholds before speed scaling.

    Attributes:
        horizon_s: time after the current step [s].
        lateral_m: threshold on the lateral error (ground-truth heading frame) [m].
        longitudinal_m: threshold on the longitudinal error [m].
    """

    horizon_s: float
    lateral_m: float
    longitudinal_m: float


WOMD_MISS_THRESHOLDS: Final = (
    WomdMissThreshold(3.0, 1.0, 2.0),
    WomdMissThreshold(5.0, 1.8, 3.6),
    WomdMissThreshold(8.0, 3.0, 6.0),
)
"""WOMD's default motion-metrics config (tutorial ``default_metrics_config``): measurement steps 5, 9
and 15 of the 2 Hz prediction = 3, 5 and 8 s."""
WOMD_SPEED_LOWER_MPS: Final = 1.4
"""Below this current speed the thresholds are scaled by `WOMD_SCALE_LOWER`."""
WOMD_SPEED_UPPER_MPS: Final = 11.0
"""Above this current speed the thresholds are scaled by `WOMD_SCALE_UPPER` (linear in between)."""
WOMD_SCALE_LOWER: Final = 0.5
"""Threshold scale at low speed."""
WOMD_SCALE_UPPER: Final = 1.0
"""Threshold scale at high speed."""
WOMD_PREDICTION_HZ: Final = 2.0
"""WOMD scores predictions at 2 Hz (0.5 s, 1.0 s, ...): minADE averages over these instants."""


def _at_times(
    x: NDArrayFloat, valid: NDArrayBool, times_s: NDArrayFloat, dt_s: float
) -> tuple[NDArrayFloat, NDArrayBool]:
    """Linear interpolation of a step series (step i at time (i + 1) dt) at other times after the current one.

    Args:
        x: (..., F, 2) values at the model steps.
        valid: (..., F) their validity (broadcastable to ``x``'s leading shape).
        times_s: (J,) times in (0, F dt] [s].
        dt_s: step length [s].

    Returns:
        (..., J, 2) interpolated values and (..., J) validity (both neighbouring steps valid; on a
        step, that step).
    """
    pos = np.asarray(times_s, dtype=np.float64) / dt_s - 1.0
    near = np.round(pos)
    on_step = np.abs(pos - near) < 1e-6
    lo = np.where(on_step, near, np.floor(pos)).astype(np.int64)
    hi = np.where(on_step, near, np.ceil(pos)).astype(np.int64)
    w = np.where(on_step, 0.0, pos - lo)[:, None]
    out = (1.0 - w) * x[..., lo, :] + w * x[..., hi, :]
    v = np.asarray(valid, dtype=bool)
    return out, v[..., lo] & v[..., hi]


def womd_speed_scale(speed_mps: NDArrayFloat) -> NDArrayFloat:
    """WOMD's miss-threshold scale from the agent's speed at the current step.

    ``0.5`` below 1.4 m/s, ``1.0`` above 11 m/s, linear in between (motion_metrics_utils
    ``SpeedScaleFactor``).

    Args:
        speed_mps: (...) current speeds [m/s].

    Returns:
        (...) scale factors in [0.5, 1].
    """
    v = np.asarray(speed_mps, dtype=np.float64)
    frac = np.clip((v - WOMD_SPEED_LOWER_MPS) / (WOMD_SPEED_UPPER_MPS - WOMD_SPEED_LOWER_MPS), 0.0, 1.0)
    return WOMD_SCALE_LOWER + (WOMD_SCALE_UPPER - WOMD_SCALE_LOWER) * frac


def womd_metrics(
    gmm: TrajectoryGMM,
    truth: NDArrayFloat,
    valid: NDArrayBool,
    truth_heading: NDArrayFloat,
    current_speed_mps: NDArrayFloat,
    dt_s: float = DT_S,
    thresholds: tuple[WomdMissThreshold, ...] = WOMD_MISS_THRESHOLDS,
    top_k: int = TOP_MODES,
) -> dict[str, NDArrayFloat]:
    """Waymo Open Motion metrics per row at each measurement time of ``thresholds``.

    At horizon T: ``minADE@T = min_k mean_{t<=T, valid} ||s_t - mu_kt||`` over WOMD's 2 Hz instants
    t = 0.5 s, 1.0 s, ..., T (model steps and truth linearly interpolated between the neighbouring
    5 Hz steps at the half seconds; an instant is valid where both neighbours are; NaN without a
    valid instant); ``minFDE@T = min_k ||s_T - mu_kT||`` and the miss
    indicator are scored only where the truth is valid at T. A mode hits when its error at T,
    rotated into the ground-truth heading frame at T, has ``|lateral| <= lateral_m * scale`` and
    ``|longitudinal| <= longitudinal_m * scale`` with ``scale = womd_speed_scale(current speed)``;
    a row is a miss when none of the top-k modes hits.

    Args:
        gmm: predictions, batch shape (...), F >= the last horizon's steps.
        truth: (..., F, 2) ground-truth positions.
        valid: (..., F) validity of ``truth``.
        truth_heading: (..., F) ground-truth headings [rad] (read at the horizon steps only).
        current_speed_mps: (...) speed of each agent at the current step [m/s].
        dt_s: step length of the predictions.
        thresholds: measurement times and thresholds (WOMD's default).
        top_k: modes considered (6).

    Returns:
        For each horizon of ``h`` seconds, ``"minade@{h:g}s"``, ``"minfde@{h:g}s"`` and
        ``"miss_rate@{h:g}s"`` (...) per-row values (miss: 1.0 / 0.0, NaN where not scored).

    Raises:
        ValueError: a horizon is not on the step grid or beyond the predictions.
    """
    top = gmm.top_k(top_k)
    v_all = np.asarray(valid, dtype=bool)
    x_all = np.where(v_all[..., None], np.asarray(truth, dtype=np.float64), 0.0)
    heading = np.where(v_all, np.asarray(truth_heading, dtype=np.float64), 0.0)
    scale = womd_speed_scale(current_speed_mps)
    out: dict[str, NDArrayFloat] = {}
    for th in thresholds:
        T = _horizon_steps(th.horizon_s, dt_s, gmm.num_steps)
        v = v_all[..., :T]
        err = top.means[..., :T, :] - x_all[..., None, :T, :]  # (..., K, T, 2)
        d = np.where(v[..., None, :], np.linalg.norm(err, axis=-1), 0.0)
        times = np.arange(1, int(round(th.horizon_s * WOMD_PREDICTION_HZ)) + 1) / WOMD_PREDICTION_HZ
        mu_j, _ = _at_times(top.means, v_all[..., None, :], times, dt_s)  # (..., K, J, 2)
        x_j, v_j = _at_times(x_all, v_all, times, dt_s)  # (..., J, 2), (..., J)
        d_j = np.where(v_j[..., None, :], np.linalg.norm(mu_j - x_j[..., None, :, :], axis=-1), 0.0)
        count = v_j.sum(axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            ade = np.where(count > 0, d_j.sum(axis=-1).min(axis=-1) / np.maximum(count, 1), np.nan)
        at_t = v[..., -1]
        c, s_ = np.cos(heading[..., T - 1]), np.sin(heading[..., T - 1])
        e = err[..., -1, :]  # (..., K, 2)
        lon = e[..., 0] * c[..., None] + e[..., 1] * s_[..., None]
        lat = -e[..., 0] * s_[..., None] + e[..., 1] * c[..., None]
        hit = (np.abs(lat) <= th.lateral_m * scale[..., None]) & (np.abs(lon) <= th.longitudinal_m * scale[..., None])
        key = f"{th.horizon_s:g}s"
        out[f"minade@{key}"] = ade
        out[f"minfde@{key}"] = np.where(at_t, d[..., -1].min(axis=-1), np.nan)
        out[f"miss_rate@{key}"] = np.where(at_t, (~hit.any(axis=-1)).astype(np.float64), np.nan)
    return out


def heading_from_path(
    xy: NDArrayFloat, valid: NDArrayBool, fallback_rad: NDArrayFloat, min_step_m: float = 0.5
) -> NDArrayFloat:
    """Headings of a ground-truth path from its positions (for `womd_metrics` where no heading is stored).

    At step t the heading is the direction from the previous to the next valid position (central
    difference; one-sided at the ends); where those are closer than ``min_step_m`` (a standing
    agent) the previous step's heading is kept, starting from ``fallback_rad`` (the current heading).

    Args:
        xy: (..., F, 2) positions [m].
        valid: (..., F) validity.
        fallback_rad: (...) heading at the current step [rad].
        min_step_m: smallest displacement trusted as a direction [m].

    Returns:
        (..., F) headings [rad] (meaningless where ``valid`` is false).
    """
    p = np.asarray(xy, dtype=np.float64)
    v = np.asarray(valid, dtype=bool)
    F = p.shape[-2]
    out = np.empty(p.shape[:-1])
    prev = np.broadcast_to(np.asarray(fallback_rad, dtype=np.float64), p.shape[:-2]).copy()
    for t in range(F):
        lo = p[..., max(t - 1, 0), :]
        lo_ok = v[..., max(t - 1, 0)]
        hi = p[..., min(t + 1, F - 1), :]
        hi_ok = v[..., min(t + 1, F - 1)]
        here, here_ok = p[..., t, :], v[..., t]
        a = np.where((lo_ok & here_ok)[..., None], lo, here)
        b = np.where((hi_ok & here_ok)[..., None], hi, here)
        delta = b - a
        moving = here_ok & (np.linalg.norm(delta, axis=-1) >= min_step_m)
        prev = np.where(moving, np.arctan2(delta[..., 1], delta[..., 0]), prev)
        out[..., t] = prev
    return out


def extend_constant_velocity(xy: NDArrayFloat, horizon: int, dt_s: float) -> NDArrayFloat:
    """Trajectories known for ``horizon`` steps, continued at their last velocity to all F steps.

    Used where data ends before the model's horizon (Argoverse 2: 6 s of 8 s) and a ground-truth
    future must serve as a full-length query trajectory.

    Args:
        xy: (..., F, 2) positions; steps ``>= horizon`` are ignored.
        horizon: known steps (>= 2 to estimate a velocity; 1 holds the position).
        dt_s: step length [s].

    Returns:
        (..., F, 2) positions: unchanged up to ``horizon``, then extrapolated.
    """
    out = np.array(xy, dtype=np.float64)
    F = out.shape[-2]
    if horizon >= F:
        return out
    last = out[..., horizon - 1, :]
    vel = (last - out[..., horizon - 2, :]) / dt_s if horizon >= 2 else np.zeros_like(last)
    t = dt_s * np.arange(1, F - horizon + 1)[:, None]
    out[..., horizon:, :] = last[..., None, :] + vel[..., None, :] * t
    return out
