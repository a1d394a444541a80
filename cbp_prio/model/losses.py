"""Training losses of the paper: closest-mode NLL and the overlap loss.

The per-step density is the torch twin of `cbp_prio.gmm.bivariate_normal_logpdf` (tests check
they agree). Shapes: R rows (any flattened batch), K modes, F steps.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

_LOG_2PI = math.log(2.0 * math.pi)


def bivariate_normal_logpdf(d: Tensor, log_sigmas: Tensor, rho: Tensor) -> Tensor:
    """Log density of a bivariate normal at offsets ``d`` from its mean.

    Args:
        d: (..., 2) point minus mean [m].
        log_sigmas: (..., 2) log standard deviations.
        rho: (...) correlation in (-1, 1).

    Returns:
        (...) log densities.
    """
    zx = d[..., 0] * torch.exp(-log_sigmas[..., 0])
    zy = d[..., 1] * torch.exp(-log_sigmas[..., 1])
    one_m_r2 = 1.0 - rho * rho
    quad = (zx * zx - 2.0 * rho * zx * zy + zy * zy) / one_m_r2
    return -_LOG_2PI - log_sigmas[..., 0] - log_sigmas[..., 1] - 0.5 * torch.log(one_m_r2) - 0.5 * quad


def closest_mode_nll(
    logits: Tensor,
    means: Tensor,
    log_sigmas: Tensor,
    rho: Tensor,
    truth: Tensor,
    truth_valid: Tensor,
    step_mean: bool = False,
) -> tuple[Tensor, Tensor]:
    """The paper's Eq. (loss): NLL under the mode whose mean is closest to the ground truth.

    ``k* = argmin_k sum_t ||s_t - mu_kt||`` over valid steps; the loss is
    ``-log pi_k* - sum_t log N(s_t | mu_k*t, Sigma_k*t)`` over valid steps, or with ``step_mean``
    ``-log pi_k* - mean_t log N(...)`` (the trajectory term per step, so the mode-probability term
    is not outweighed by the number of steps).

    Args:
        logits: (R, K).
        means: (R, K, F, 2).
        log_sigmas: (R, K, F, 2).
        rho: (R, K, F).
        truth: (R, F, 2) ground-truth future.
        truth_valid: (R, F) float mask.
        step_mean: average the trajectory term over valid steps instead of summing it.

    Returns:
        (R,) losses (0 where a row has no valid step) and (R,) int64 chosen modes.
    """
    err = torch.linalg.vector_norm(means - truth[:, None], dim=-1)  # (R, K, F)
    ade = (err * truth_valid[:, None]).sum(-1)
    best = ade.argmin(dim=-1)
    pick = best[:, None, None, None]
    mu = torch.gather(means, 1, pick.expand(-1, 1, means.shape[2], 2))[:, 0]
    ls = torch.gather(log_sigmas, 1, pick.expand(-1, 1, means.shape[2], 2))[:, 0]
    r = torch.gather(rho, 1, best[:, None, None].expand(-1, 1, rho.shape[2]))[:, 0]
    step_lp = bivariate_normal_logpdf(truth - mu, ls, r) * truth_valid
    log_pi = torch.log_softmax(logits, dim=-1).gather(1, best[:, None])[:, 0]
    n_valid = truth_valid.sum(-1)
    any_valid = (n_valid > 0).to(logits.dtype)
    traj = step_lp.sum(-1) / n_valid.clamp(min=1.0) if step_mean else step_lp.sum(-1)
    return -(log_pi + traj) * any_valid, best


def overlap_loss(logits: Tensor, means: Tensor, valid: Tensor, alpha_m2: float, stride: int) -> Tensor:
    """The paper's overlap loss between every pair of predicted agents of a row group.

    ``L_O = sum_{i != j} sum_k sum_l pi_ik pi_jl max_t exp(-||mu_ikt - mu_jlt||^2 / alpha)``,
    averaged over valid pairs.

    Args:
        logits: (G, N, K) mode logits of N agents in G groups (a group = one query of one scene).
        means: (G, N, K, F, 2).
        valid: (G, N) float mask of agents taking part.
        alpha_m2: length scale [m²].
        stride: time subsampling.

    Returns:
        Scalar loss.
    """
    pi = torch.softmax(logits, dim=-1)
    mu = means[..., stride - 1 :: stride, :]
    G, N, K = pi.shape
    if N < 2:
        return logits.sum() * 0.0
    diff = mu[:, :, None, :, None] - mu[:, None, :, None, :]  # (G, N, N, K, K, F', 2)
    close = torch.exp(-(diff * diff).sum(-1) / alpha_m2).amax(dim=-1)  # (G, N, N, K, K)
    weight = pi[:, :, None, :, None] * pi[:, None, :, None, :]
    pair = (weight * close).sum((-1, -2))  # (G, N, N)
    eye = torch.eye(N, dtype=pi.dtype, device=pi.device)
    pair_mask = valid[:, :, None] * valid[:, None, :] * (1.0 - eye)
    return (pair * pair_mask).sum() / pair_mask.sum().clamp(min=1.0)
