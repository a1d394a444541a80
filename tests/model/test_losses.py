"""Loss correctness on hand-computed cases, and agreement with the numpy GMM math."""

from __future__ import annotations

import math

import numpy as np
import torch

from cbp_prio.gmm import bivariate_normal_logpdf as np_logpdf
from cbp_prio.model.losses import bivariate_normal_logpdf, closest_mode_nll, overlap_loss


def test_logpdf_matches_numpy_reference() -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 2)) * 3
    ls = rng.normal(size=(50, 2)) * 0.5
    rho = rng.uniform(-0.9, 0.9, size=50)
    ours = bivariate_normal_logpdf(torch.from_numpy(d), torch.from_numpy(ls), torch.from_numpy(rho)).numpy()
    ref = np_logpdf(d[:, 0], d[:, 1], ls[:, 0], ls[:, 1], rho)
    np.testing.assert_allclose(ours, ref, rtol=1e-10)


def test_closest_mode_nll_hand_computed() -> None:
    # K = 2 modes, F = 2 steps; truth at (1, 0), (2, 0); mode 0 is exact, mode 1 is 5 m off.
    truth = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]], dtype=torch.float64)
    means = torch.tensor([[[[1.0, 0.0], [2.0, 0.0]], [[6.0, 0.0], [7.0, 0.0]]]], dtype=torch.float64)
    log_sig = torch.zeros(1, 2, 2, 2, dtype=torch.float64)
    log_sig[0, 0, 1] = math.log(2.0)  # step 2 of mode 0: sigma 2 m
    rho = torch.zeros(1, 2, 2, dtype=torch.float64)
    logits = torch.tensor([[0.0, math.log(3.0)]], dtype=torch.float64)  # pi = (1/4, 3/4)
    valid = torch.ones(1, 2, dtype=torch.float64)
    loss, best = closest_mode_nll(logits, means, log_sig, rho, truth, valid)
    # -log(1/4) - [log N(0; sigma 1)^2 + log N(0; sigma 2)^2] with log N(0) = -log(2 pi) - log sx - log sy
    expected = math.log(4.0) + (math.log(2 * math.pi)) + (math.log(2 * math.pi) + 2 * math.log(2.0))
    assert int(best[0]) == 0
    assert abs(float(loss[0]) - expected) < 1e-9
    # the invalid second step is skipped
    valid2 = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    loss2, _ = closest_mode_nll(logits, means, log_sig, rho, truth, valid2)
    assert abs(float(loss2[0]) - (math.log(4.0) + math.log(2 * math.pi))) < 1e-9
    # step_mean: the trajectory term is averaged over the valid steps, the mode term is not
    loss3, _ = closest_mode_nll(logits, means, log_sig, rho, truth, valid, step_mean=True)
    expected3 = math.log(4.0) + 0.5 * (2 * math.log(2 * math.pi) + 2 * math.log(2.0))
    assert abs(float(loss3[0]) - expected3) < 1e-9


def test_overlap_loss_hand_computed() -> None:
    # two agents, one mode each, closest approach 1 m at t = 1, alpha = 2 m^2 → exp(-1/2)
    means = torch.zeros(1, 2, 1, 2, 2, dtype=torch.float64)
    means[0, 0, 0, :, 0] = torch.tensor([0.0, 0.0])
    means[0, 1, 0, :, 0] = torch.tensor([5.0, 1.0])
    logits = torch.zeros(1, 2, 1, dtype=torch.float64)
    valid = torch.ones(1, 2, dtype=torch.float64)
    loss = overlap_loss(logits, means, valid, alpha_m2=2.0, stride=1)
    assert abs(float(loss) - math.exp(-0.5)) < 1e-12
    # an invalid partner contributes nothing
    assert float(overlap_loss(logits, means, torch.tensor([[1.0, 0.0]], dtype=torch.float64), 2.0, 1)) == 0.0
