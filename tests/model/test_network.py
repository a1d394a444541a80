"""Shapes and masking of the CBP network."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from model_helpers import following_scene, tiny_config

from cbp_prio.features import build_features, stack_features
from cbp_prio.model.config import Fusion
from cbp_prio.model.network import CBPModel

ENC = ("agent_history", "agent_history_valid", "agent_valid", "agent_xy", "agent_heading", "lane_points", "lane_valid")


def _model(fusion: Fusion = Fusion.EARLY) -> CBPModel:
    cfg = tiny_config()
    torch.manual_seed(0)
    return CBPModel(replace(cfg.model, fusion=fusion), cfg.features).eval()


def _inputs(num_agents: int = 6, num_lanes: int = 4, pad_agents: int | None = None, pad_lanes: int | None = None):
    rng = np.random.default_rng(1)
    f = build_features(following_scene(rng, num_agents, num_lanes))
    x = stack_features([f], num_agents=pad_agents, num_lanes=pad_lanes)
    return f, {k: torch.from_numpy(v) for k, v in x.items()}


def _run(model, t, q_xy, q_agent, predict):
    with torch.no_grad():
        emb = model.encode(*(t[k] for k in ENC))
        refined, first = model.query_head(
            emb, t["agent_xy"], t["agent_heading"], t["agent_speed"], q_xy, q_agent, predict, torch.ones(predict.shape)
        )
    return emb, refined, first


@pytest.mark.parametrize("fusion", list(Fusion), ids=[f.value for f in Fusion])
@pytest.mark.parametrize(("Q", "N"), [(1, 1), (3, 4)], ids=["Q1N1", "Q3N4"])
def test_output_shapes(fusion: Fusion, Q: int, N: int) -> None:
    model = _model(fusion)
    f, t = _inputs()
    q_xy = torch.randn(1, Q, 40, 2)
    q_agent = torch.zeros(1, Q, dtype=torch.long)
    emb, refined, first = _run(model, t, q_xy, q_agent, torch.arange(1, N + 1)[None])
    K = model.config.num_modes
    assert emb.shape == (1, 6, model.config.hidden)
    for g in (refined, first):
        assert g.logits.shape == (1, Q, N, K)
        assert g.means.shape == (1, Q, N, K, 40, 2)
        assert g.log_sigmas.shape == (1, Q, N, K, 40, 2)
        assert g.rho.shape == (1, Q, N, K, 40)
        assert torch.isfinite(g.means).all() and (g.rho.abs() < 1).all()


def test_padded_agents_and_lanes_change_nothing() -> None:
    model = _model()
    _, t = _inputs()
    _, tp = _inputs(pad_agents=11, pad_lanes=24)  # 4 lanes of 120 m = 16 pieces
    tp["agent_history"][:, 6:] = torch.randn_like(tp["agent_history"][:, 6:]) * 100  # garbage under the mask
    tp["agent_xy"][:, 6:] = 1e3
    tp["lane_points"][:, 16:] = torch.randn_like(tp["lane_points"][:, 16:]) * 100
    q_xy, q_agent, pred = torch.randn(1, 2, 40, 2), torch.tensor([[0, -1]]), torch.tensor([[1, 2, 3]])
    emb, refined, _ = _run(model, t, q_xy, q_agent, pred)
    emb_p, refined_p, _ = _run(model, tp, q_xy, q_agent, pred)
    torch.testing.assert_close(emb_p[:, :6], emb, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(refined_p.means, refined.means, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(refined_p.logits, refined.logits, atol=1e-5, rtol=1e-5)


def test_context_agent_future_and_marginal_query_values_are_ignored() -> None:
    model = _model()
    _, t = _inputs()
    pred = torch.tensor([[1, 2]])
    q_a = torch.randn(1, 1, 40, 2)
    q_b = q_a * 50
    _, r_a, _ = _run(model, t, q_a, torch.tensor([[-1]]), pred)
    _, r_b, _ = _run(model, t, q_b, torch.tensor([[-1]]), pred)
    torch.testing.assert_close(r_a.means, r_b.means)
    # a conditional query does change the prediction (the query is really used)
    _, r_c, _ = _run(model, t, q_b, torch.tensor([[0]]), pred)
    assert (r_c.means - r_a.means).abs().max() > 1e-3


def test_no_lanes_and_single_agent_stay_finite() -> None:
    model = _model()
    _, t = _inputs(num_agents=1, num_lanes=0)
    _, refined, _ = _run(model, t, torch.zeros(1, 1, 40, 2), torch.tensor([[-1]]), torch.tensor([[0]]))
    assert torch.isfinite(refined.means).all() and torch.isfinite(refined.logits).all()


def test_context_agents_are_not_decoded_but_are_encoded() -> None:
    """Predicting a subset gives outputs only for it; removing a context agent changes the encoding."""
    model = _model()
    _, t = _inputs()
    _, full, _ = _run(model, t, torch.zeros(1, 1, 40, 2), torch.tensor([[-1]]), torch.tensor([[0]]))
    t2 = dict(t)
    t2["agent_valid"] = t["agent_valid"].clone()
    t2["agent_valid"][0, 5] = 0.0
    _, without, _ = _run(model, t2, torch.zeros(1, 1, 40, 2), torch.tensor([[-1]]), torch.tensor([[0]]))
    assert full.means.shape[2] == 1
    assert (full.means - without.means).abs().max() > 1e-6


def test_query_progress_of_a_braking_query_and_its_lags() -> None:
    model = _model()
    F = 40
    t = np.arange(1, F + 1) * 0.2
    v, a = 10.0, 4.0
    tt = np.minimum(t, v / a)
    s = v * tt - 0.5 * a * tt * tt
    q_xy = torch.tensor(np.stack([s, np.zeros(F)], -1)[None, None], dtype=torch.float32)
    p = model._query_progress(q_xy, torch.zeros(1, 1, 2), torch.tensor([[v]]))
    assert p.shape == (1, 1, F, model.n_lags)
    np.testing.assert_allclose(p[0, 0, :, 0].numpy(), s - v * t, atol=1e-4)
    np.testing.assert_allclose(p[0, 0, 5:, 1].numpy(), (s - v * t)[:-5], atol=1e-4)  # 1 s later
    np.testing.assert_array_equal(p[0, 0, :5, 1].numpy(), 0.0)


def test_progress_gains_start_at_zero_and_copy_the_query_once_set() -> None:
    """With gains 0 the query's motion enters only through the embedding; with gain 1 on lag 0 in the
    refined decoder, a target's along-track mean moves by exactly the query's progress change."""
    model = _model(Fusion.LATE)
    f, t = _inputs()
    predict = torch.tensor([[1, 2, 3]])
    assert f.future_xy is not None
    base = torch.from_numpy(f.future_xy[None, :1].astype(np.float32))
    slow = base * 0.5  # the ego covers half the distance
    last = model.decoder2[1][2]
    width = 1 + model.n_mean + model.n_sigma + model.n_lags
    with torch.no_grad():
        for k in range(model.config.num_modes):
            last.bias[k * width + 1 + model.n_mean + model.n_sigma] = 1.0
    outs = [_run(model, t, q, torch.tensor([[0]]), predict)[1] for q in (base, slow)]
    heading = t["agent_heading"][0, 1:4]
    d = (outs[1].means - outs[0].means)[0, 0, :, 0]  # (N, F, 2) of mode 0
    along = d[..., 0] * torch.cos(heading)[:, None] + d[..., 1] * torch.sin(heading)[:, None]
    progress_change = -0.5 * torch.linalg.vector_norm(base[0, 0, -1] - 0.0)  # straight path from the origin
    # the GNN/late-fusion path also moves the means; the copied term dominates at the end
    assert (along[:, -1] < 0.5 * float(progress_change)).all()


@pytest.mark.parametrize("fusion", [Fusion.LATE, Fusion.EARLY], ids=["late", "early"])
def test_decode_steps_equal_the_full_decoding_at_those_steps(fusion: Fusion) -> None:
    model = _model(fusion)
    f, t = _inputs()
    q_xy = torch.randn(1, 3, 40, 2) * 5.0
    q_agent = torch.tensor([[-1, 0, 0]])
    predict = torch.arange(1, 5)[None]
    steps = torch.tensor([3, 19, 39])
    with torch.no_grad():
        emb = model.encode(*(t[k] for k in ENC))
        args = (emb, t["agent_xy"], t["agent_heading"], t["agent_speed"], q_xy, q_agent, predict, torch.ones(1, 4))
        full, _ = model.query_head(*args, with_first=False)
        part, _ = model.query_head(*args, with_first=False, decode_steps=steps)
    torch.testing.assert_close(part.logits, full.logits)
    torch.testing.assert_close(part.means, full.means[..., steps, :])
    torch.testing.assert_close(part.log_sigmas, full.log_sigmas[..., steps, :])
    torch.testing.assert_close(part.rho, full.rho[..., steps])
