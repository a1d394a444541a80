"""`select`, `predict_conditional`, `influence` and the ``select`` command on the committed tiny model (no torch)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import cbp_prio
from cbp_prio.cli import main as cli_main
from cbp_prio.maneuvers import AGENT_MANEUVERS
from cbp_prio.runtime import Predictor, Queries
from cbp_prio.scene import Scene, SceneError, save_scene
from cbp_prio.selection import (
    ROW_KEYS,
    STRATEGIES,
    TIMING_KEYS,
    Selection,
    SelectionConfig,
    default_strategy,
    exact_strategy,
    register_strategy,
)
from cbp_prio.sources.synthetic import synthetic_scene

pytestmark = pytest.mark.runtime


@pytest.fixture(scope="session")
def tiny_models(tiny_model_dir: Path) -> Path:
    """The committed tiny model (tests/data/tiny_model; torch-free)."""
    return tiny_model_dir


@pytest.fixture(scope="session")
def predictor(tiny_models: Path) -> Predictor:
    """The tiny model's predictor."""
    return Predictor.load(tiny_models)


@pytest.fixture(scope="session")
def combined_predictor(tiny_models: Path) -> Predictor:
    """The tiny model with a combiner and a fast scorer fitted on synthetic data (the tiny folder ships neither)."""
    from cbp_prio.combiner import Combiner, design_matrix, fit_combiner
    from cbp_prio.pair_scores import GEOMETRY_FEATURES

    rng = np.random.default_rng(0)
    n = 400
    scores = {k: rng.normal(size=n) ** 2 for k in ("mi", "reacts", "affects", "affects_shift_m", *GEOMETRY_FEATURES)}
    labels = scores["reacts"] + scores["affects"] > 2.0
    from cbp_prio.fast_scorer import GEOMETRY_INPUTS, fit_fast_scorer

    pred = Predictor.load(tiny_models)
    pred.combiner = Combiner({"either": fit_combiner(design_matrix(scores), labels, hidden=0, steps=100)})
    x = rng.normal(size=(64, 2 * pred.hidden + len(GEOMETRY_INPUTS)))
    pred.fast_scorer = fit_fast_scorer(x, x[:, 0], (4, 2), 1e-3, 20)
    return pred


class _RaisingSession:
    def run(self, output_names: Sequence[str] | None, input_feed: Mapping[str, Any]) -> list[Any]:
        raise AssertionError("a graph was run")


def _scene_with(scene: Scene, **changes: Any) -> Scene:
    kwargs = scene.to_arrays()
    kwargs.update(changes)
    return Scene(**kwargs)


def _ego_only(scene: Scene) -> Scene:
    e = scene.ego_index
    keep = {
        k: v[e : e + 1]
        for k, v in scene.to_arrays().items()
        if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == scene.num_agents
    }
    return _scene_with(scene, **keep, ego_index=0)


# ---------------------------------------------------------------------- basics
@pytest.mark.parametrize("strategy", sorted(STRATEGIES))
def test_select_contract(predictor: Predictor, combined_predictor: Predictor, strategy: str) -> None:
    if strategy in ("combined", "fast"):
        with pytest.raises(ValueError, match="needs a models folder with a"):
            cbp_prio.select(synthetic_scene(6, seed=1), 2, strategy=strategy, predictor=predictor)
        predictor = combined_predictor
    scene = synthetic_scene(14, seed=1, num_invalid=2)
    sel = cbp_prio.select(scene, 4, strategy=strategy, predictor=predictor)
    assert isinstance(sel, Selection) and sel.strategy == strategy and sel.budget == 4
    assert len(sel.selected_ids) == 4 and scene.ego_id not in sel.selected_ids
    assert len(set(sel.selected_ids) | set(sel.context_ids)) == 14 - 1 - 2
    assert not set(sel.selected_ids) & set(sel.context_ids)
    assert len(sel.invalid_ids) == 2 and not set(sel.invalid_ids) & set(sel.scores)
    assert set(sel.scores) == set(sel.selected_ids) | set(sel.context_ids)
    assert all(np.isfinite(v) for v in sel.scores.values())
    assert sel.marginals.batch_shape == (4,) and sel.marginals.num_steps == 40
    assert set(sel.timings_ms) == set(TIMING_KEYS) and sel.timings_ms["total"] > 0
    # marginals are world frame: first predicted step near each agent's current position
    rows = [scene.index_of(int(i)) for i in sel.selected_ids]
    first = sel.marginals.top_k(1).means[:, 0, 0]
    assert np.all(np.linalg.norm(first - scene.current_xy[rows], axis=-1) < 50.0)
    text = repr(sel)
    assert strategy in text and "selected=" in text
    json.dumps(sel.to_dict())


def test_mi_scores_rank_selection(predictor: Predictor) -> None:
    scene = synthetic_scene(20, seed=2)
    sel = cbp_prio.select(scene, 5, predictor=predictor)
    chosen = [sel.scores[int(i)] for i in sel.selected_ids]
    assert chosen == sorted(chosen, reverse=True)
    assert min(chosen) >= max(sel.scores[int(i)] for i in sel.context_ids)


def test_distance_strategy_picks_nearest(predictor: Predictor) -> None:
    scene = synthetic_scene(15, seed=3)
    sel = cbp_prio.select(scene, 3, strategy="distance", predictor=predictor)
    others = [i for i in range(scene.num_agents) if i != scene.ego_index]
    d = np.linalg.norm(scene.current_xy[others] - scene.current_xy[scene.ego_index], axis=-1)
    nearest = scene.ids[np.array(others)[np.argsort(d)[:3]]]
    assert sel.selected_ids.tolist() == nearest.tolist()
    np.testing.assert_allclose([-sel.scores[int(i)] for i in nearest], np.sort(d)[:3], atol=1e-3)
    assert sel.timings_ms["conditionals"] == 0.0 and sel.timings_ms["mi"] == 0.0


@pytest.mark.parametrize("strategy", sorted(STRATEGIES))
def test_context_marginals_and_query_rows(combined_predictor: Predictor, strategy: str) -> None:
    """Context marginals come from the all-agents marginal select already made (free for mi/hybrid),
    world frame."""
    predictor = combined_predictor
    scene = synthetic_scene(12, seed=31)
    sel = cbp_prio.select(scene, 3, strategy=strategy, predictor=predictor)
    enc = sel.encoded
    assert enc is not None and set(sel.query_rows) == set(ROW_KEYS)
    A, C = enc.num_agents, enc.num_agents - 1
    assert sel.query_rows["final"] == 3
    if strategy in ("reacts", "affects", "affects_plan", "combined"):
        assert sel.query_rows["conditionals"] == 0
        # each strategy pays only for the signals it reads
        agent_plan_rows = 1 + len(AGENT_MANEUVERS) * C
        expected = {"affects": 0, "affects_plan": agent_plan_rows}
        if strategy in expected:
            assert sel.query_rows["plans"] == expected[strategy]
        else:
            assert sel.query_rows["plans"] > (agent_plan_rows if strategy == "combined" else 0)
        assert (sel.query_rows["removals"] > 0) == (strategy == "affects")
    if strategy in ("distance", "reacts", "affects", "affects_plan", "combined", "fast"):
        assert sel.context_marginals is None and sel.query_rows["ego_marginal"] == 0
        forced = cbp_prio.select(
            scene, 3, strategy=strategy, predictor=predictor, config=SelectionConfig(context_marginals=True)
        )
        assert forced.query_rows["context"] == A and forced.timings_ms["context"] > 0
        sel = forced
    else:
        assert sel.query_rows["ego_marginal"] == A and sel.query_rows["context"] == 0
        assert sel.query_rows["conditionals"] == (1 + 6) * C
    ctx = sel.context_marginals
    assert ctx is not None and ctx.batch_shape == (len(sel.context_ids),)
    want = predictor.to_world(enc, predictor.marginal(enc)[enc.indices_of(sel.context_ids)])
    np.testing.assert_allclose(ctx.means, want.means, atol=1e-6)


def test_query_mixture_reference(predictor: Predictor) -> None:
    """``mi_reference="query_mixture"`` (the default) scores every candidate against the conditionals averaged
    over the ego's modes: over all steps (``kl_stride=1``) the scores equal that MI recomputed here and are
    never below 0 beyond rounding; the marginal-head reference gives others; bad configs are refused."""
    from cbp_prio.interactivity import mutual_information, query_mixture

    scene = synthetic_scene(14, seed=5)
    cfg = SelectionConfig(mi_reference="query_mixture", kl_stride=1)
    assert SelectionConfig().mi_reference == "query_mixture"
    sel = cbp_prio.select(scene, 4, predictor=predictor, config=cfg, seed=2)
    enc = sel.encoded
    assert enc is not None
    cands = np.array([i for i in range(enc.num_agents) if i != 0])
    ego = predictor.mode_queries(enc, 0, cfg.top_modes, marginal=predictor.marginal(enc)[0])
    out = predictor.conditional_and_marginal(enc, 0, ego.xy, cands)
    mi = mutual_information(ego.weights, out.conditional, query_mixture(ego.weights, out.conditional),
                            cfg.num_samples, np.random.default_rng(2), "variational")
    np.testing.assert_allclose([sel.scores[int(enc.ids[c])] for c in cands], mi, rtol=1e-6, atol=1e-9)
    assert min(mi) > -1e-6
    paper = cbp_prio.select(scene, 4, predictor=predictor, seed=2, config=SelectionConfig(mi_reference="marginal"))
    assert not np.allclose([paper.scores[int(i)] for i in enc.ids[cands]], mi)  # another reference
    for bad in ({"mi_reference": "mean"}, {"estimator": "exact"}, {"num_samples": 0}):
        with pytest.raises(ValueError, match="SelectionConfig"):
            SelectionConfig(**bad)  # type: ignore[arg-type]


def test_select_is_deterministic(predictor: Predictor) -> None:
    scene = synthetic_scene(18, seed=4)
    a = cbp_prio.select(scene, 6, predictor=predictor, seed=3)
    b = cbp_prio.select(scene, 6, predictor=predictor, seed=3)
    assert a.selected_ids.tolist() == b.selected_ids.tolist() and dict(a.scores) == dict(b.scores)
    np.testing.assert_array_equal(a.marginals.means, b.marginals.means)


def test_budget_edges(predictor: Predictor) -> None:
    scene = synthetic_scene(6, seed=5)
    everyone = cbp_prio.select(scene, 50, predictor=predictor)
    assert len(everyone.selected_ids) == 5 and len(everyone.context_ids) == 0
    none = cbp_prio.select(scene, 0, predictor=predictor)
    assert len(none.selected_ids) == 0 and len(none.scores) == 5 and none.marginals.batch_shape == (0,)


@pytest.mark.parametrize("budget", [-1, 2.5, True, "3", None])
def test_bad_budget_is_a_scene_error(predictor: Predictor, budget: Any) -> None:
    with pytest.raises(SceneError, match="budget"):
        cbp_prio.select(synthetic_scene(4, seed=0), budget, predictor=predictor)


def test_unknown_strategy_and_bad_scene(predictor: Predictor) -> None:
    with pytest.raises(ValueError, match="unknown strategy"):
        cbp_prio.select(synthetic_scene(4, seed=0), 2, strategy="nearest", predictor=predictor)
    with pytest.raises(SceneError, match="scene"):
        cbp_prio.select({"ids": [1]}, 2, predictor=predictor)  # type: ignore[arg-type]


def test_strategy_registry_is_extensible(predictor: Predictor) -> None:
    @register_strategy("_farthest_test")
    def farthest(ctx: Any) -> tuple[np.ndarray, np.ndarray]:
        d = ctx.distance_m()
        return np.argsort(-d, kind="stable"), d

    try:
        scene = synthetic_scene(7, seed=6)
        sel = cbp_prio.select(scene, 1, strategy="_farthest_test", predictor=predictor)
        assert sel.scores[int(sel.selected_ids[0])] == max(sel.scores.values())
    finally:
        STRATEGIES.pop("_farthest_test")


# ---------------------------------------------------------------------- no inference when nothing to do
def test_ego_only_scene_runs_no_graph(predictor: Predictor) -> None:
    raising = Predictor(predictor.manifest, _RaisingSession(), _RaisingSession())
    scene = _ego_only(synthetic_scene(5, seed=7))
    for strategy in STRATEGIES:
        sel = cbp_prio.select(scene, 3, strategy=strategy, predictor=raising)
        assert len(sel.selected_ids) == 0 and len(sel.context_ids) == 0 and sel.scores == {}
        assert sel.marginals.batch_shape == (0,)
    gmm = cbp_prio.predict_conditional(scene, sel, np.zeros((2, 40, 2)), predictor=raising)
    assert gmm.batch_shape == (2, 0)
    kl, ids = cbp_prio.influence(scene, np.zeros((2, 40, 2)), predictor=raising)
    assert kl.shape == (2, 0) and ids.size == 0


def test_invalid_agents_are_never_selected(predictor: Predictor, combined_predictor: Predictor) -> None:
    scene = synthetic_scene(12, seed=8, num_invalid=5)
    for strategy in STRATEGIES:
        sel = cbp_prio.select(scene, 100, strategy=strategy, predictor=combined_predictor)
        assert len(sel.invalid_ids) == 5
        assert not set(sel.invalid_ids) & (set(sel.selected_ids) | set(sel.context_ids))
    # everyone but the ego invalid now: empty selection, no graph
    valid = scene.history_valid.copy()
    valid[:, -1] = False
    valid[scene.ego_index, -1] = True
    alone = _scene_with(scene, history_valid=valid)
    raising = Predictor(predictor.manifest, _RaisingSession(), _RaisingSession())
    sel = cbp_prio.select(alone, 3, predictor=raising)
    assert len(sel.selected_ids) == 0 and len(sel.invalid_ids) == 11


def test_agents_beyond_cap_are_dropped(predictor: Predictor) -> None:
    cap = predictor.feature_config.max_agents
    scene = synthetic_scene(cap + 6, seed=9)
    sel = cbp_prio.select(scene, 4, predictor=predictor)
    assert len(sel.dropped_ids) == 6
    assert not set(sel.dropped_ids) & (set(sel.selected_ids) | set(sel.context_ids) | set(sel.scores))


# ---------------------------------------------------------------------- hybrid
def test_hybrid_keeps_an_agent_close_to_the_ego_path(predictor: Predictor) -> None:
    base = synthetic_scene(16, seed=10)
    e = scene_ego = base.ego_index
    # agent right beside the ego (2 m to its left, same speed): must be kept by hybrid at budget 1
    close = (e + 1) % base.num_agents
    xy, vel = base.history_xy.copy(), base.history_velocity.copy()
    xy[close] = xy[scene_ego] + np.array([0.0, 2.0])
    vel[close] = vel[scene_ego]
    valid = base.history_valid.copy()
    valid[close] = True
    heading = base.history_heading.copy()
    heading[close] = heading[scene_ego]
    scene = _scene_with(base, history_xy=xy, history_velocity=vel, history_valid=valid, history_heading=heading)
    sel = cbp_prio.select(scene, 1, strategy="hybrid", predictor=predictor)
    assert sel.selected_ids.tolist() == [int(scene.ids[close])]
    mi = cbp_prio.select(scene, 1, strategy="mi", predictor=predictor)
    assert dict(mi.scores) == dict(sel.scores)  # hybrid reports MI scores


# ---------------------------------------------------------------------- planner API
@pytest.mark.parametrize("num_plans", [1, 32])
def test_predict_conditional_shape(predictor: Predictor, num_plans: int) -> None:
    scene = synthetic_scene(12, seed=11)
    sel = cbp_prio.select(scene, 3, predictor=predictor)
    ego = scene.current_xy[scene.ego_index]
    speeds = np.linspace(2.0, 12.0, num_plans)
    plans = ego + speeds[:, None, None] * (np.arange(1, 41)[None, :, None] * 0.2) * np.array([1.0, 0.0])
    gmm = cbp_prio.predict_conditional(scene, sel, plans, predictor=predictor)
    assert gmm.batch_shape == (num_plans, 3) and np.isfinite(gmm.means).all()
    # same as one predictor call with the ego as query agent, freshly encoded
    enc = predictor.encode(scene)
    ref = predictor.predict(enc, Queries.for_agent(scene.ego_id, plans), sel.selected_ids)
    np.testing.assert_allclose(gmm.means, ref.means, atol=1e-6)


def test_predict_conditional_rejects_bad_plans(predictor: Predictor) -> None:
    scene = synthetic_scene(6, seed=12)
    sel = cbp_prio.select(scene, 2, predictor=predictor)
    for bad in (np.zeros((0, 40, 2)), np.zeros((3, 39, 2)), np.full((1, 40, 2), np.inf)):
        with pytest.raises(SceneError, match="ego_plans"):
            cbp_prio.predict_conditional(scene, sel, bad, predictor=predictor)


def test_influence_shape_and_ids(predictor: Predictor) -> None:
    scene = synthetic_scene(9, seed=13, num_invalid=1)
    plans = scene.current_xy[scene.ego_index] + np.arange(1, 41)[None, :, None] * np.array([[[1.0, 0.0]], [[0.0, 1.0]]])
    kl, ids = cbp_prio.influence(scene, plans, predictor=predictor)
    assert kl.shape == (2, 7) and ids.shape == (7,) and np.isfinite(kl).all()
    assert scene.ego_id not in ids
    kl2, ids2 = cbp_prio.influence(scene, plans, predictor=predictor, agent_ids=ids[:2])
    np.testing.assert_array_equal(ids2, ids[:2])
    assert kl2.shape == (2, 2)


# ---------------------------------------------------------------------- real scene, CLI
def test_av2_end_to_end(predictor: Predictor, combined_predictor: Predictor, av2_scene: Scene) -> None:
    for strategy in STRATEGIES:
        sel = cbp_prio.select(av2_scene, 4, strategy=strategy, predictor=combined_predictor)
        assert len(sel.selected_ids) == 4 and set(sel.selected_ids) <= set(av2_scene.ids.tolist())
        assert np.isfinite(sel.marginals.means).all()
    plans = np.repeat(sel.marginals.means[:1, 0], 5, axis=0)
    assert cbp_prio.predict_conditional(av2_scene, sel, plans, predictor=predictor).batch_shape == (5, 4)


def test_select_cli(
    tiny_models: Path, tmp_path: Path, av2_scenario_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cbp_prio.sources.shards import write_shard

    scene_file = save_scene(synthetic_scene(8, seed=14), tmp_path / "scene.npz")
    assert cli_main(["select", str(scene_file), "--budget", "3", "--models", str(tiny_models), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["selected_ids"]) == 3 and out["strategy"] == "mi"
    shard = tmp_path / "shard.npz"
    write_shard(shard, [synthetic_scene(5, seed=s) for s in range(3)])
    assert (
        cli_main(
            [
                "select",
                str(shard),
                "--index",
                "1",
                "--budget",
                "2",
                "--strategy",
                "distance",
                "--models",
                str(tiny_models),
            ]
        )
        == 0
    )
    assert "distance" in capsys.readouterr().out
    assert cli_main(["select", str(shard), "--budget", "2", "--models", str(tiny_models)]) == 2
    assert cli_main(["select", str(av2_scenario_dir), "--budget", "4", "--models", str(tiny_models)]) == 0
    assert "4 selected" in capsys.readouterr().out
    assert cli_main(["select", str(scene_file), "--budget", "2", "--models", str(tiny_models)]) == 0
    assert "nats" in capsys.readouterr().out  # MI
    assert cli_main(["select", str(scene_file), "--budget", "2"]) == 0  # the shipped model: fast, a logit
    out = capsys.readouterr().out
    assert "strategy fast" in out and "logit" in out and "nats" not in out


# ---------------------------------------------------------------------- property test
@st.composite
def random_scenes(draw: st.DrawFn) -> dict[str, Any]:
    """Random scenes, mostly valid; about one draw in eight breaks one field."""

    def rarely() -> bool:
        return draw(st.integers(0, 7)) == 0

    A = draw(st.integers(1, 12))
    H = 3 if rarely() else draw(st.sampled_from([6, 8]))
    L = draw(st.integers(0, 3))
    P = draw(st.integers(1, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    scale = draw(st.sampled_from([1.0, 50.0, 1e4]))
    valid = rng.random((A, H)) < draw(st.sampled_from([0.5, 0.9, 1.0]))
    ego = int(rng.integers(A))
    valid[ego, -1] = not rarely()
    xy = rng.normal(0.0, scale, (A, H, 2))
    if draw(st.booleans()):
        xy[~valid] = np.nan
    return {
        "ids": np.zeros(A, np.int64) if rarely() else rng.permutation(10 * A)[:A].astype(np.int64),
        "types": rng.integers(1, 6 if rarely() else 5, A).astype(np.int64),
        "history_xy": xy,
        "history_heading": rng.uniform(-10, 10, (A, H)),
        "history_velocity": rng.normal(0.0, 20.0, (A, H, 2)),
        "history_valid": valid,
        "size_lw": rng.uniform(0.0 if rarely() else 0.3, 6.0, (A, 2)),
        "ego_index": ego,
        "lane_xy": rng.normal(0.0, scale, (L, P, 2)),
        "lane_valid": rng.random((L, P)) < 0.8,
        "dt_s": 0.1 if rarely() else 0.2,
        "budget": draw(st.integers(-1, 12)),
        "strategy": draw(st.sampled_from(sorted(STRATEGIES))),
    }


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=random_scenes())
def test_random_scenes_never_crash(combined_predictor: Predictor, case: dict[str, Any]) -> None:
    budget, strategy = case.pop("budget"), case.pop("strategy")
    try:
        scene = Scene(**case)
        sel = cbp_prio.select(scene, budget, strategy=strategy, predictor=combined_predictor)
    except SceneError as e:
        event(f"SceneError {str(e).split(':')[0]}")
        return
    event("selected" if len(sel.selected_ids) else "empty selection")
    assert all(np.isfinite(v) for v in sel.scores.values())
    assert len(sel.selected_ids) <= budget
    assert np.isfinite(sel.marginals.means).all()
    assert not set(sel.selected_ids.tolist()) & set(sel.invalid_ids.tolist())


def test_planner_plans_rank_reacts(combined_predictor: Predictor) -> None:
    """``plans=`` makes ``reacts`` score the planner's own candidates (the max KL over them), world frame in."""
    from cbp_prio.pair_scores import pair_signals

    pred = combined_predictor
    scene = synthetic_scene(12, seed=9)
    origin = scene.history_xy[scene.ego_index, -1]
    yaw = scene.history_heading[scene.ego_index, -1]
    t = 0.2 * np.arange(1, 41)
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    plans = np.stack([origin + np.outer(v * t, fwd) for v in (0.0, 6.0, 14.0)])
    sel = cbp_prio.select(scene, 4, strategy="reacts", predictor=pred, plans=plans)
    enc = sel.encoded
    assert enc is not None
    sig = pair_signals(pred, enc, SelectionConfig().pair, enc.frame.to_ego(plans))
    np.testing.assert_allclose([sel.scores[int(i)] for i in enc.ids[1:]], sig.plan_kl[-3:].max(axis=0))
    plain = cbp_prio.select(scene, 4, strategy="reacts", predictor=pred)
    assert [plain.scores[int(i)] for i in enc.ids[1:]] != [sel.scores[int(i)] for i in enc.ids[1:]]
    with pytest.raises(SceneError, match="plans"):
        cbp_prio.select(scene, 4, predictor=pred, plans=plans[:, :10])
    # the default is the fast scorer; with plans the exact scorer, which ranks by them
    assert default_strategy(pred) == "fast" and exact_strategy(pred) == "combined"
    assert cbp_prio.select(scene, 4, predictor=pred).strategy == "fast"
    assert cbp_prio.select(scene, 4, predictor=pred, plans=plans).strategy == "combined"
    assert default_strategy(pred, with_plans=True) == "combined"
