"""Pair scores (`cbp_prio.pair_scores`), the removal graph call and the combiner (`cbp_prio.combiner`), tiny model."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import cbp_prio
from cbp_prio.causal.bench import auroc
from cbp_prio.combiner import COMBINER_FILE, COMBINER_KEY, INPUTS, Combiner, design_matrix, fit_combiner
from cbp_prio.errors import ModelFileError
from cbp_prio.interactivity import kl_divergence
from cbp_prio.io_utils import sha256_bytes
from cbp_prio.pair_scores import GEOMETRY_FEATURES, PairScoreConfig, pair_geometry, pair_signals, removal_effect
from cbp_prio.report.pruning import subset_scene
from cbp_prio.runtime import Predictor
from cbp_prio.selection import combined_inputs, default_strategy
from cbp_prio.sources.synthetic import synthetic_scene

pytestmark = pytest.mark.runtime


@pytest.fixture(scope="module")
def predictor(tiny_model_dir: Path) -> Predictor:
    return Predictor.load(tiny_model_dir)


def test_removal_equals_encoding_the_scene_without_the_agent(predictor: Predictor) -> None:
    scene = synthetic_scene(9, seed=3)
    enc = predictor.encode(scene)
    without = predictor.ego_marginal_without(enc, np.array([2, 5]))
    for row, j in enumerate((2, 5)):
        gone = int(enc.ids[j])
        sub = subset_scene(scene, [int(i) for i in enc.ids[1:] if int(i) != gone])
        ref = predictor.marginal(predictor.encode(sub), np.zeros(1, np.int64))[0]
        np.testing.assert_allclose(without.means[row], ref.means, atol=1e-4)
        np.testing.assert_allclose(without.logits[row], ref.logits, atol=1e-4)
    with pytest.raises(cbp_prio.SceneError, match="remove_index"):
        predictor.ego_marginal_without(enc, np.array([0]))


def test_removal_effect_limits_to_the_nearest(predictor: Predictor) -> None:
    scene = synthetic_scene(12, seed=4)
    enc = predictor.encode(scene)
    cand = np.arange(1, enc.num_agents)
    kl, shift = removal_effect(predictor, enc, cand, 4, 4)
    dist = np.linalg.norm(enc.features.agent_xy[cand], axis=-1)
    near = np.argsort(dist, kind="stable")[:4]
    assert np.all(kl >= 0) and np.count_nonzero(shift) <= 4 and set(np.flatnonzero(shift)) <= set(near.tolist())
    full = predictor.marginal(enc, np.zeros(1, np.int64))
    one = predictor.ego_marginal_without(enc, cand[near[:1]])
    assert kl[near[0]] == pytest.approx(float(max(kl_divergence(full.at_steps(np.arange(3, 40, 4)),
                                                                  one.at_steps(np.arange(3, 40, 4)), 1, None,
                                                                  "variational")[0], 0.0)), rel=1e-6)
    assert np.all(removal_effect(predictor, enc, cand, 0, 4)[0] == 0)


def test_geometry_leader_and_follower(predictor: Predictor) -> None:
    scene = synthetic_scene(14, seed=1)
    enc = predictor.encode(scene)
    geo = pair_geometry(enc, np.arange(1, enc.num_agents))
    assert set(geo) == set(GEOMETRY_FEATURES)
    xy = enc.features.agent_xy[1:].astype(np.float64)
    np.testing.assert_allclose(geo["distance_m"], np.linalg.norm(xy, axis=-1), rtol=1e-6)
    ahead = geo["corridor_rank_ahead"] > 0
    if ahead.any():  # the leader is the nearest agent ahead in the corridor
        lead = int(np.flatnonzero(geo["corridor_rank_ahead"] == 1)[0])
        assert geo["longitudinal_m"][lead] == geo["longitudinal_m"][ahead].min()
    assert np.all(geo["cv_min_distance_m"] <= geo["distance_m"] + 1e-9)


def test_signals_with_planner_plans(predictor: Predictor) -> None:
    scene = synthetic_scene(10, seed=2)
    enc = predictor.encode(scene)
    sig = pair_signals(predictor, enc, PairScoreConfig(removal_limit=3))
    assert sig.plan_names[:3] == ("keep", "brake", "accelerate")
    assert sig.plan_kl.shape == (len(sig.plan_names), enc.num_agents - 1)
    np.testing.assert_allclose(sig.reacts, sig.plan_kl.max(axis=0))
    plans = np.zeros((2, 40, 2))
    plans[1, :, 0] = 2.0 * np.arange(1, 41)
    own = pair_signals(predictor, enc, PairScoreConfig(removal_limit=0), plans)
    assert own.plan_names[-2:] == ("plan_0", "plan_1")
    np.testing.assert_allclose(own.reacts, own.plan_kl[-2:].max(axis=0))


def test_signal_parts_computed_alone_equal_the_full_call(predictor: Predictor) -> None:
    scene = synthetic_scene(9, seed=4)
    enc = predictor.encode(scene)
    config = PairScoreConfig(removal_limit=3)
    full = pair_signals(predictor, enc, config)
    assert full.affects.any() and full.affects_plan.any() and full.reacts.any()
    alone = {
        "removal": pair_signals(predictor, enc, config, with_ego_plans=False, with_agent_plans=False),
        "ego_plans": pair_signals(predictor, enc, config, with_removal=False, with_agent_plans=False),
        "agent_plans": pair_signals(predictor, enc, config, with_removal=False, with_ego_plans=False),
    }
    fields = {"removal": ("affects", "affects_shift_m"), "ego_plans": ("plan_kl", "reacts"),
              "agent_plans": ("agent_plan_kl", "affects_plan")}
    for part, sig in alone.items():
        assert sig.plan_names == full.plan_names
        for other, names in fields.items():
            for name in names:
                got, ref = getattr(sig, name), getattr(full, name)
                assert got.shape == ref.shape
                if other == part:
                    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-9)
                else:
                    assert not got.any(), (part, name)


def _table(n: int, rng: np.random.Generator) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Synthetic scores where reacting agents are followers with a high plan KL, affecting ones leaders."""
    scores = {name: rng.normal(size=n) ** 2 for name in ("mi", "reacts", "affects", "affects_shift_m")}
    geo = {name: rng.normal(size=n) for name in GEOMETRY_FEATURES}
    geo["distance_m"] = rng.uniform(1, 60, n)
    geo["corridor_rank_ahead"] = rng.integers(0, 3, n).astype(float)
    geo["corridor_rank_behind"] = np.where(geo["corridor_rank_ahead"] > 0, 0.0, rng.integers(0, 3, n))
    reacts = (scores["reacts"] + (geo["corridor_rank_behind"] == 1) > 1.5)
    affects = (scores["affects"] + (geo["corridor_rank_ahead"] == 1) > 1.5)
    return {**scores, **geo}, {"reacts_to_ego": reacts, "affects_ego": affects, "either": reacts | affects}


def test_combiner_learns_and_round_trips(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    scores, labels = _table(3000, rng)
    x = design_matrix(scores)
    assert x.shape == (3000, len(INPUTS))
    heads = {k: fit_combiner(x, labels[k], hidden=4, steps=400) for k in ("reacts_to_ego", "affects_ego")}
    comb = Combiner(heads, {"data": "synthetic"})
    test_scores, test_labels = _table(2000, np.random.default_rng(1))
    logit = comb.logit(test_scores)
    assert auroc(logit, test_labels["either"]) > 0.9
    # control: the same combiner on shuffled rows of the labels is at chance
    assert abs(auroc(logit, rng.permutation(test_labels["either"])) - 0.5) < 0.05
    p = comb.probabilities(test_scores)
    np.testing.assert_allclose(1 / (1 + np.exp(-logit)), 1 - (1 - p["reacts_to_ego"]) * (1 - p["affects_ego"]),
                               atol=1e-9)
    back = Combiner.from_json(json.loads(json.dumps(comb.to_json())))
    np.testing.assert_allclose(back.logit(test_scores), logit)
    bad = comb.to_json()
    bad["inputs"] = bad["inputs"][:-1]
    with pytest.raises(ModelFileError, match="inputs"):
        Combiner.from_json(bad)
    bad = comb.to_json()
    bad["heads"]["reacts_to_ego"]["w2"] = [1.0]
    with pytest.raises(ModelFileError, match="shapes"):
        Combiner.from_json(bad)
    with pytest.raises(ValueError, match="single class"):
        fit_combiner(x, np.zeros(3000), steps=2)


def test_models_folder_with_a_combiner(tiny_model_dir: Path, tmp_path: Path) -> None:
    root = tmp_path / "models"
    shutil.copytree(tiny_model_dir, root)
    assert default_strategy(Predictor.load(root)) == "mi"
    scores, labels = _table(500, np.random.default_rng(2))
    comb = Combiner({"either": fit_combiner(design_matrix(scores), labels["either"], hidden=0, steps=200)})
    data = json.dumps(comb.to_json()).encode()
    (root / COMBINER_FILE).write_bytes(data)
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["graphs"][COMBINER_KEY] = {"file": COMBINER_FILE, "sha256": sha256_bytes(data)}
    (root / "manifest.json").write_text(json.dumps(manifest))
    pred = Predictor.load(root)
    assert pred.combiner is not None and default_strategy(pred) == "combined"
    scene = synthetic_scene(12, seed=5)
    sel = cbp_prio.select(scene, 3, predictor=pred)
    assert sel.strategy == "combined" and len(sel.selected_ids) == 3
    assert sel.query_rows["plans"] > 0 and sel.query_rows["removals"] >= 0 and sel.timings_ms["signals"] > 0
    enc = sel.encoded
    assert enc is not None
    assert sel.query_rows["conditionals"] == 0  # the combiner takes no MI: no MI decoding
    sig = pair_signals(pred, enc, with_removal=False)  # the default combined computes no removals
    expect = comb.logit(combined_inputs(sig))
    np.testing.assert_allclose([sel.scores[int(i)] for i in enc.ids[1:]], expect, rtol=1e-6, atol=1e-9)
    (root / COMBINER_FILE).write_bytes(data + b" ")
    with pytest.raises(ModelFileError, match="sha256"):
        Predictor.load(root)
