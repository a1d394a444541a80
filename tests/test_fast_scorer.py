"""The fast scorer (`cbp_prio.fast_scorer`): fitting, its file format, and ``strategy="fast"`` (tiny model)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import cbp_prio
from cbp_prio.errors import ModelFileError
from cbp_prio.fast_scorer import GEOMETRY_INPUTS, FastScorer, fast_inputs, fit_fast_scorer
from cbp_prio.pair_scores import pair_geometry
from cbp_prio.runtime import Predictor
from cbp_prio.sources.synthetic import synthetic_scene

pytestmark = pytest.mark.runtime


def test_fit_learns_and_a_shuffled_target_does_not() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1500, 6))
    y = np.tanh(x[:, 0]) + 0.5 * x[:, 1] * x[:, 2]
    fit = fit_fast_scorer(x[:1000], y[:1000], (16, 8), 1e-4, 800)
    assert np.corrcoef(fit.score_of(x[1000:]), y[1000:])[0, 1] > 0.9
    control = fit_fast_scorer(x[:1000], rng.permutation(y[:1000]), (16, 8), 1e-4, 800)
    assert abs(np.corrcoef(control.score_of(x[1000:]), y[1000:])[0, 1]) < 0.2
    assert fit.score_of(x[:5]).shape == (5,)
    back = FastScorer.from_json(json.loads(json.dumps(fit.to_json())))
    np.testing.assert_allclose(back.score_of(x), fit.score_of(x))
    bad = fit.to_json()
    bad["w2"] = bad["w2"][:-1]
    with pytest.raises(ModelFileError, match="shapes"):
        FastScorer.from_json(bad)
    bad = fit.to_json()
    bad["geometry_inputs"] = list(GEOMETRY_INPUTS[:-1])
    with pytest.raises(ModelFileError, match="format"):
        FastScorer.from_json(bad)
    with pytest.raises(ValueError, match="do not match"):
        fit_fast_scorer(x, y[:10])


def test_fast_strategy_runs_the_encoder_only(tiny_model_dir: Path) -> None:
    pred = Predictor.load(tiny_model_dir)
    scene = synthetic_scene(12, seed=3)
    with pytest.raises(ValueError, match="fast scorer"):
        cbp_prio.select(scene, 3, strategy="fast", predictor=pred)
    enc = pred.encode(scene)
    x = fast_inputs(enc.agent_emb[0], pair_geometry(enc, np.arange(1, enc.num_agents)))
    assert x.shape == (enc.num_agents - 1, 2 * enc.agent_emb.shape[-1] + len(GEOMETRY_INPUTS))
    rng = np.random.default_rng(1)
    pred.fast_scorer = fit_fast_scorer(np.concatenate([x, x]), rng.normal(size=2 * x.shape[0]), (8, 4), 1e-3, 50)
    sel = cbp_prio.select(scene, 3, strategy="fast", predictor=pred)
    assert sel.strategy == "fast" and len(sel.selected_ids) == 3
    assert sel.query_rows["conditionals"] == 0 and sel.query_rows["plans"] == 0 and sel.query_rows["final"] == 3
    want = pred.fast_scorer.score_of(x)
    np.testing.assert_allclose([sel.scores[int(i)] for i in enc.ids[1:]], want, rtol=1e-6)
