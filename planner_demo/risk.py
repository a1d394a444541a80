"""Collision risk against predicted modes, inflated by the predicted uncertainty (numpy side).

For the ego at position p (step t) and one predicted mode m of agent n (probability pi, mean mu_t,
covariance Sigma_t, heading psi_t, size L_n x W_n):

    (dlon, dlat) = R(psi_t)^T (p - mu_t)
    (u_t, v_t) = the variances of Sigma_t along and across psi_t (clipped to max_sigma_m^2)
    r_m(t) = w_n * pi * c_t * exp(-0.5 * (dlon^2 / (a_n^2 + u_t) + dlat^2 / (b_n^2 + v_t)))
    c_t = a_n b_n / sqrt((a_n^2 + u_t) (b_n^2 + v_t))
    a_n = lon_scale * (L_n + L_ego) / 2,   b_n = lat_scale * (W_n + W_ego) / 2

i.e. the expectation, under the predicted Gaussian position uncertainty, of a Gaussian footprint
kernel ``exp(-0.5 (dlon^2 / a^2 + dlat^2 / b^2))``: uncertainty widens the kernel (the ego keeps more
distance from uncertain agents) while the total "overlap mass" stays bounded, so far-future,
uncertain predictions do not make every plan look unsafe.

``w_n`` is 1, or ``rear_weight`` for agents behind the ego in its lane that drive the same way (they
must keep their distance; agents behind in other lanes keep weight 1, they matter for lane changes). The per-step
risk is the sum over agents and modes; the safety test compares its maximum over the first
``check_horizon_s`` with ``unsafe_threshold``. The optimiser (`planner_demo.optimizer`) evaluates
the same kernel on the flattened "obstacles" (agent-mode pairs) built here.

Shapes: N agents, K modes, F steps, T optimiser steps, M obstacles (agent-mode pairs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayInt
from planner_demo.config import RiskConfig, VehicleLimits


@dataclass(frozen=True, eq=False)
class Obstacles:
    """Agent-mode pairs on a time grid, ready for the kernel.

    Attributes:
        xy: (M, T, 2) mean positions [m].
        cos: (M, T) cos of the agent heading.
        sin: (M, T) sin of the agent heading.
        inv_lon2: (M, T) 1 / (a^2 + u) [1/m^2].
        inv_lat2: (M, T) 1 / (b^2 + v) [1/m^2].
        weight: (M, T) pi * w_n * c_t.
        agent: (M,) index of the agent (into the predicted agents) of each pair.
    """

    xy: NDArrayFloat
    cos: NDArrayFloat
    sin: NDArrayFloat
    inv_lon2: NDArrayFloat
    inv_lat2: NDArrayFloat
    weight: NDArrayFloat
    agent: NDArrayFloat

    @property
    def num(self) -> int:
        """M, obstacles."""
        return int(self.weight.shape[0])

    def take(self, index: NDArrayInt) -> Obstacles:
        """A subset of the obstacles.

        Args:
            index: (M',) indices.

        Returns:
            The subset.
        """
        return Obstacles(self.xy[index], self.cos[index], self.sin[index], self.inv_lon2[index],
                         self.inv_lat2[index], self.weight[index], self.agent[index])

    @staticmethod
    def concat(parts: list[tuple[Obstacles, int]]) -> Obstacles:
        """Obstacles of several tiers in one set, ``agent`` indices offset by the earlier tiers' agents.

        Args:
            parts: (obstacles, number of agents they were built from) per tier, same time grid.

        Returns:
            The union.
        """
        offsets = np.cumsum([0] + [n for _, n in parts[:-1]])
        obs = [o for o, _ in parts]
        return Obstacles(
            np.concatenate([o.xy for o in obs]), np.concatenate([o.cos for o in obs]),
            np.concatenate([o.sin for o in obs]), np.concatenate([o.inv_lon2 for o in obs]),
            np.concatenate([o.inv_lat2 for o in obs]), np.concatenate([o.weight for o in obs]),
            np.concatenate([o.agent + float(off) for o, off in zip(obs, offsets, strict=True)]),
        )

    def peak_weight(self) -> NDArrayFloat:
        """Largest weight of each obstacle over the steps.

        Returns:
            (M,) weights.
        """
        return self.weight.max(axis=1) if self.weight.size else np.zeros(self.num)


def mode_headings(means: NDArrayFloat, heading0: NDArrayFloat, min_step_m: float = 0.05) -> NDArrayFloat:
    """Heading of each predicted mode per step, from its mean's displacement.

    Args:
        means: (N, K, F, 2) mean positions.
        heading0: (N,) current headings [rad] (used until the mode moves).
        min_step_m: displacements shorter than this keep the previous heading.

    Returns:
        (N, K, F) headings [rad].
    """
    n, k, f, _ = means.shape
    d = np.diff(means, axis=2, prepend=means[:, :, :1])
    moving = np.linalg.norm(d, axis=-1) > min_step_m
    ang = np.arctan2(d[..., 1], d[..., 0])
    out = np.empty((n, k, f))
    prev = np.broadcast_to(heading0[:, None], (n, k)).astype(np.float64)
    for t in range(f):
        prev = np.where(moving[:, :, t], ang[:, :, t], prev)
        out[:, :, t] = prev
    return out


def along_across_variance(
    cov: NDArrayFloat, heading: NDArrayFloat, max_sigma_m: float
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Variances of 2x2 covariances along and across headings.

    Args:
        cov: (..., 2, 2) covariances [m^2].
        heading: (...) headings [rad].
        max_sigma_m: both are clipped to this standard deviation.

    Returns:
        (...) along-track and (...) cross-track variances [m^2].
    """
    c, s = np.cos(heading), np.sin(heading)
    sxx, sxy, syy = cov[..., 0, 0], 0.5 * (cov[..., 0, 1] + cov[..., 1, 0]), cov[..., 1, 1]
    u = c * c * sxx + 2 * c * s * sxy + s * s * syy
    v = s * s * sxx - 2 * c * s * sxy + c * c * syy
    cap = max_sigma_m**2
    return np.clip(u, 0.0, cap), np.clip(v, 0.0, cap)


def build_obstacles(
    probs: NDArrayFloat,
    means: NDArrayFloat,
    cov_m2: NDArrayFloat,
    size_lw: NDArrayFloat,
    heading0: NDArrayFloat,
    agent_weight: NDArrayFloat,
    cfg: RiskConfig,
    limits: VehicleLimits,
    steps: NDArrayInt | None = None,
    min_prob: float = 1e-3,
) -> Obstacles:
    """Flatten predicted modes into obstacles on a time grid.

    Args:
        probs: (N, K) mode probabilities.
        means: (N, K, F, 2) mean positions [m].
        cov_m2: (N, K, F, 2, 2) covariances [m^2].
        size_lw: (N, 2) agent length and width [m].
        heading0: (N,) current agent headings [rad].
        agent_weight: (N,) w_n.
        cfg: risk settings.
        limits: ego size.
        steps: (T,) indices into F to keep (default: all F).
        min_prob: modes below this probability are dropped.

    Returns:
        The obstacles (M = kept agent-mode pairs).
    """
    n, k, f, _ = means.shape
    idx = np.arange(f) if steps is None else np.asarray(steps, dtype=np.int64)
    heading = mode_headings(means, heading0)[:, :, idx]
    a = cfg.lon_scale * 0.5 * (size_lw[:, 0] + limits.length_m)
    b = cfg.lat_scale * 0.5 * (size_lw[:, 1] + limits.width_m)
    u, v = along_across_variance(cov_m2[:, :, idx], heading, cfg.max_sigma_m)
    a2, b2 = a[:, None, None] ** 2, b[:, None, None] ** 2
    inv_lon2 = 1.0 / (a2 + u)
    inv_lat2 = 1.0 / (b2 + v)
    c = np.sqrt(a2 * b2 / ((a2 + u) * (b2 + v)))
    weight = (probs * agent_weight[:, None])[..., None] * c
    keep = (probs > min_prob).reshape(-1)
    agent = np.broadcast_to(np.arange(n)[:, None], (n, k)).reshape(-1)
    t = idx.shape[0]
    return Obstacles(
        xy=means[:, :, idx].reshape(n * k, t, 2)[keep],
        cos=np.cos(heading).reshape(n * k, t)[keep],
        sin=np.sin(heading).reshape(n * k, t)[keep],
        inv_lon2=inv_lon2.reshape(n * k, t)[keep],
        inv_lat2=inv_lat2.reshape(n * k, t)[keep],
        weight=weight.reshape(n * k, t)[keep],
        agent=agent[keep].astype(np.float64),
    )


def risk_per_obstacle(ego_xy: NDArrayFloat, obs: Obstacles) -> NDArrayFloat:
    """The kernel of every obstacle at every step.

    Args:
        ego_xy: (..., T, 2) ego positions on the obstacles' grid.
        obs: obstacles (M, T).

    Returns:
        (..., M, T) weighted risk terms.
    """
    d = ego_xy[..., None, :, :] - obs.xy
    dlon = obs.cos * d[..., 0] + obs.sin * d[..., 1]
    dlat = -obs.sin * d[..., 0] + obs.cos * d[..., 1]
    return obs.weight * np.exp(-0.5 * (dlon**2 * obs.inv_lon2 + dlat**2 * obs.inv_lat2))


def risk_per_step(ego_xy: NDArrayFloat, obs: Obstacles) -> NDArrayFloat:
    """Summed risk per step.

    Args:
        ego_xy: (..., T, 2) ego positions.
        obs: obstacles.

    Returns:
        (..., T) risk.
    """
    if obs.num == 0:
        return np.zeros(ego_xy.shape[:-1])
    return risk_per_obstacle(ego_xy, obs).sum(axis=-2)


def agent_weights(
    ego_xy: NDArrayFloat, ego_heading: float, agent_xy: NDArrayFloat, agent_heading: NDArrayFloat,
    cfg: RiskConfig, limits: VehicleLimits,
) -> NDArrayFloat:
    """w_n: ``rear_weight`` for agents behind the ego in its lane heading the same way, else 1.

    Args:
        ego_xy: (2,) ego position.
        ego_heading: ego heading [rad].
        agent_xy: (N, 2) agent positions.
        agent_heading: (N,) agent headings [rad].
        cfg: risk settings.
        limits: ego size.

    Returns:
        (N,) weights.
    """
    rel = agent_xy - ego_xy
    lon = rel[:, 0] * np.cos(ego_heading) + rel[:, 1] * np.sin(ego_heading)
    lat = -rel[:, 0] * np.sin(ego_heading) + rel[:, 1] * np.cos(ego_heading)
    same_way = np.cos(agent_heading - ego_heading) > np.cos(np.deg2rad(45.0))
    behind = (lon < -0.5 * limits.length_m) & (np.abs(lat) < cfg.rear_lane_half_width_m)
    return np.where(behind & same_way, cfg.rear_weight, 1.0)


def plan_risk(
    ego_xy: NDArrayFloat,
    probs: NDArrayFloat,
    means: NDArrayFloat,
    cov_m2: NDArrayFloat,
    size_lw: NDArrayFloat,
    heading0: NDArrayFloat,
    agent_weight: NDArrayFloat,
    cfg: RiskConfig,
    limits: VehicleLimits,
) -> NDArrayFloat:
    """Per-step risk of several plans, each against its own (conditional) or shared predictions.

    Args:
        ego_xy: (P, F, 2) plans.
        probs: (Pp, N, K) mode probabilities, Pp in {1, P}.
        means: (Pp, N, K, F, 2).
        cov_m2: (Pp, N, K, F, 2, 2).
        size_lw: (N, 2).
        heading0: (N,) current agent headings.
        agent_weight: (N,) w_n.
        cfg: risk settings.
        limits: ego size.

    Returns:
        (P, F) summed risk per step.
    """
    pp, n, k, f, _ = means.shape
    if n == 0:
        return np.zeros(ego_xy.shape[:2])
    heading = mode_headings(means.reshape(pp * n, k, f, 2), np.tile(heading0, pp)).reshape(pp, n, k, f)
    a = cfg.lon_scale * 0.5 * (size_lw[:, 0] + limits.length_m)
    b = cfg.lat_scale * 0.5 * (size_lw[:, 1] + limits.width_m)
    u, v = along_across_variance(cov_m2, heading, cfg.max_sigma_m)
    d = ego_xy[:, None, None, :, :] - means  # (P, N, K, F, 2)
    c, s = np.cos(heading), np.sin(heading)
    dlon = c * d[..., 0] + s * d[..., 1]
    dlat = -s * d[..., 0] + c * d[..., 1]
    a2, b2 = a[:, None, None] ** 2, b[:, None, None] ** 2
    q = dlon**2 / (a2 + u) + dlat**2 / (b2 + v)
    c_t = np.sqrt(a2 * b2 / ((a2 + u) * (b2 + v)))
    w = (probs * agent_weight[:, None])[..., None] * c_t
    return (w * np.exp(-0.5 * q)).sum(axis=(1, 2))
