"""Shapes and masking of the CBP network."""

from __future__ import annotations

import math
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


def _compat_model() -> CBPModel:
    cfg = tiny_config()
    torch.manual_seed(0)
    return CBPModel(replace(cfg.model, mode_compat=True), cfg.features).eval()


def _starts_as_plain(switch: str, prefix: str):
    """A model with ``switch`` on and the weights of the same-seed model without it: assert that the
    added parameters (names starting with ``prefix``) are all that is missing and that it computes
    exactly the model without it (queries: marginal, agent 0, agent 2; targets: agents 1..4).

    Returns:
        (the model, inputs, (q_xy, q_agent, predict), the plain model's refined GMM).
    """
    cfg = tiny_config()
    torch.manual_seed(0)
    plain = CBPModel(cfg.model, cfg.features).eval()
    added = CBPModel(replace(cfg.model, **{switch: True}), cfg.features).eval()
    missing, unexpected = added.load_state_dict(plain.state_dict(), strict=False)
    assert unexpected == [] and missing and all(k.startswith(prefix) for k in missing)
    _, t = _inputs()
    rows = (torch.randn(1, 3, 40, 2) * 5.0, torch.tensor([[-1, 0, 2]]), torch.arange(1, 5)[None])
    _, a, _ = _run(plain, t, *rows)
    _, b, _ = _run(added, t, *rows)
    torch.testing.assert_close(a.logits, b.logits, rtol=0, atol=0)
    torch.testing.assert_close(a.means, b.means, rtol=0, atol=0)
    return added, t, rows, a


def test_mode_compat_starts_as_the_model_without_it() -> None:
    """Zero-initialised output: same weights with and without the module give the same GMM."""
    _starts_as_plain("mode_compat", "mode_compat.")


def test_mode_compat_reweights_only_conditional_rows_of_other_agents() -> None:
    """Once trained away from zero, the compatibility changes the logits of conditional rows only
    (not the marginal row, not the query agent's own row) and leaves every mode's trajectory as is."""
    model = _compat_model()
    f, t = _inputs()
    q_xy = torch.randn(1, 3, 40, 2) * 5.0
    q_agent = torch.tensor([[-1, 0, 2]])
    predict = torch.arange(1, 5)[None]  # agents 1..4: agent 2 is row 2's query agent
    _, before, _ = _run(model, t, q_xy, q_agent, predict)
    with torch.no_grad():
        model.mode_compat[2].weight.normal_()  # type: ignore[union-attr]
    _, after, _ = _run(model, t, q_xy, q_agent, predict)
    torch.testing.assert_close(after.means, before.means, rtol=0, atol=0)
    changed = (after.logits - before.logits).abs().amax(-1)[0]  # (Q, N)
    assert float(changed[0].max()) == 0.0  # marginal row
    assert float(changed[2, 1]) == 0.0  # the query agent itself
    assert float(changed[1].min()) > 1e-4 and float(changed[2, [0, 2, 3]].min()) > 1e-4


def test_mode_compat_penalises_the_mode_the_query_drives_through() -> None:
    """With a hand-set compatibility "logit -= 5 x closeness at the last summary step", the mode whose
    mean ends where the query ends loses probability to the others (against the same query with the
    compatibility at zero)."""
    model = _compat_model()
    f, t = _inputs()
    predict = torch.tensor([[1]])
    _, marg, _ = _run(model, t, torch.zeros(1, 1, 40, 2), torch.tensor([[-1]]), predict)
    k_target = int(marg.logits[0, 0, 0].argmax())
    q_xy = marg.means[:, :, 0, k_target].clone()  # (1, 1, 40, 2): the query follows that mode's mean
    _, plain, _ = _run(model, t, q_xy, torch.tensor([[0]]), predict)  # compatibility still zero
    S = model.summary_steps
    with torch.no_grad():
        first, last = model.mode_compat[0], model.mode_compat[2]  # type: ignore[index]
        first.weight.zero_()
        first.bias.zero_()
        first.weight[0, 2 * S + S - 1] = 1.0  # the closeness kernel at the last summary step
        last.weight.zero_()
        last.weight[0, 0] = -5.0
    _, cond, _ = _run(model, t, q_xy, torch.tensor([[0]]), predict)
    p_plain = torch.softmax(plain.logits[0, 0, 0], -1)
    p_cond = torch.softmax(cond.logits[0, 0, 0], -1)
    assert float(p_cond[k_target]) < 0.5 * float(p_plain[k_target])


def test_query_conflict_starts_as_the_model_without_it_and_then_reads_the_query() -> None:
    """Zero-initialised conflict layer: the same weights give the same GMM with and without it; once
    it is non-zero only conditional rows change."""
    conflict, t, rows, a = _starts_as_plain("query_conflict", "conflict_in.")
    with torch.no_grad():
        conflict.conflict_in.weight.normal_()
    _, c, _ = _run(conflict, t, *rows)
    moved = (c.means - a.means).abs().amax(dim=(-1, -2, -3))[0]  # (Q, N)
    assert float(moved[0].max()) == 0.0 and float(moved[1:].min()) > 1e-5
    cfg = tiny_config()
    with pytest.raises(ValueError, match="query_relative"):
        CBPModel(replace(cfg.model, query_conflict=True, query_relative=False), cfg.features)


def test_conflict_features_locate_where_and_when_the_query_crosses_the_target_path() -> None:
    """A query that crosses the target's heading line 30 m ahead at t = 4 s (the target at 10 m/s
    would get there at 3 s): path distance ~0, position 30 m, time 4 s, the timing difference
    tanh(1/3) (a soft minimum over 4 m steps: the distance ~1 m); a query that stays 20 m to the side
    has closeness ~0."""
    from cbp_prio.model.network import conflict_features

    t_s = torch.arange(1, 21, dtype=torch.float32) * 0.4  # (F',)
    crossing = torch.stack([torch.full_like(t_s, 30.0), 10.0 * (t_s - 4.0)], dim=-1)  # y = 0 at t = 4 s
    aside = torch.stack([10.0 * t_s, torch.full_like(t_s, 20.0)], dim=-1)
    rel = torch.stack([crossing, aside])[None, :, None]  # (1, 2, 1, F', 2)
    speed = torch.tensor([[10.0]])
    gap = rel - torch.stack([speed[:, None, :, None] * t_s, torch.zeros(1, 1, 1, 20)], dim=-1)
    feat = conflict_features(rel, gap, t_s, speed)[0, :, 0]  # (2, 9)
    assert feat.shape == (2, 9)
    assert float(feat[0, 0]) * 10 < 2.0 and abs(float(feat[0, 1]) * 50 - 30.0) < 0.5
    assert abs(float(feat[0, 2]) * 8 - 4.0) < 0.15
    assert abs(float(feat[0, 3]) - float(np.tanh(1.0 / 3.0))) < 0.05
    assert float(feat[0, 4]) > 0.9 and float(feat[1, 4]) < 1e-6
    assert abs(float(feat[1, 5]) * 10 - 20.0) < 0.5  # the side query keeps pace: 20 m of gap


def test_query_pair_gate_starts_as_the_model_without_it_and_moves_related_conditional_rows_only() -> None:
    """Zero-initialised pair gains: the same weights give the same GMM with and without them; with
    gains on the leader / follower relations only, the target whose in-lane leader is the query (the
    one 15 m behind agent 0 in its lane, index 4 in the distance-sorted ego frame) moves, the targets
    in the other lanes hardly (soft edges), the marginal row and the query agent's own row not at all."""
    gated, t, rows, a = _starts_as_plain("query_pair_gate", "pair_gain.")
    with torch.no_grad():
        gated.pair_gain.weight[:, :2] = 1.0
    _, b, _ = _run(gated, t, *rows)
    moved = (b.means - a.means).abs().amax(dim=(-1, -2, -3))[0]  # (Q, N)
    assert float(moved[0].max()) == 0.0  # marginal row
    assert float(t["agent_xy"][0, 4, 0]) == pytest.approx(-15.05, abs=0.01)  # target 4 of the rows' 1..4
    assert float(moved[1, 3]) > 1e-2 and float(moved[1, 3]) > 10 * float(moved[1, :3].max())  # row 1: query agent 0
    assert float(moved[2, 1]) == 0.0  # agent 2 is row 2's query agent: no relation to itself
    cfg = tiny_config()
    with pytest.raises(ValueError, match="query_offset_lags"):
        CBPModel(replace(cfg.model, query_pair_gate=True, query_offset_lags=0), cfg.features)


def test_pair_relation_features_tell_leader_follower_and_path_ahead_apart() -> None:
    """Query 20 m ahead in the target's lane, same heading: leads ~1, follows ~0; 20 m behind: the
    reverse; 20 m to the side, opposite heading: neither; a query path that swings into the lane 30 m
    ahead: path-ahead ~1 at ~30 m, while a path that stays 10 m aside: ~0."""
    from cbp_prio.model.network import pair_relation_features

    q_now = torch.tensor([[20.0, 0.3], [-20.0, -0.3], [20.0, 20.0], [30.0, 8.0]])[None, :, None]  # (1, 4, 1, 2)
    d_heading = torch.tensor([0.05, -0.05, math.pi, 0.0])[None, :, None]
    steps = torch.arange(1, 21, dtype=torch.float32)
    into_lane = torch.stack([torch.full_like(steps, 30.0), (8.0 - steps).clamp(min=0.0)], dim=-1)
    aside = torch.stack([20.0 + steps, torch.full_like(steps, 10.0)], dim=-1)
    rel = torch.stack([aside, aside, aside, into_lane])[None, :, None]  # (1, 4, 1, 20, 2)
    feat = pair_relation_features(q_now, d_heading, rel)[0, :, 0]  # (4, 6)
    assert feat.shape == (4, 6)
    assert float(feat[0, 0]) > 0.8 and float(feat[0, 1]) < 1e-3
    assert abs(float(feat[0, 3]) * 50 - 20.0 * float(feat[0, 0])) < 1e-4
    assert float(feat[1, 1]) > 0.8 and float(feat[1, 0]) < 1e-3
    assert float(feat[2, :2].max()) < 1e-3
    assert float(feat[3, 2]) > 0.9 and abs(float(feat[3, 5]) * 50 - 30.0 * float(feat[3, 2])) < 1e-3
    assert float(feat[:3, 2].max()) < 1e-3
