"""Evaluation controls: a query-blind model shows no gain, no wrong-query gap and no brake shift."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from model_helpers import following_scene, tiny_config

from cbp_prio.model.config import Fusion
from cbp_prio.model.evaluate import score_pairs, summarise
from cbp_prio.model.train import build_model


@pytest.mark.parametrize("fusion", [Fusion.NONE, Fusion.EARLY], ids=["query_blind", "early"])
def test_controls(fusion: Fusion) -> None:
    cfg = tiny_config()
    model = build_model(replace(cfg, model=replace(cfg.model, fusion=fusion))).eval()
    rng = np.random.default_rng(3)
    scenes = [following_scene(rng, 8) for _ in range(4)]
    s = summarise(score_pairs(model, scenes, progress=False))
    for key in ("marginal", "conditional", "conditional_shuffled", "constant_velocity"):
        assert set(s[key]) >= {"wade6", "minade6", "minfde6", "miss_rate", "pairs"}
    assert s["conditional_shuffled"]["pairs"] == s["conditional"]["pairs"] > 0
    assert set(s["by_pair_type"]) == {"leader_follower", "crossing", "other", "leader_follower+crossing"}
    assert (
        sum(s["by_pair_type"][k]["pairs"] for k in ("leader_follower", "crossing", "other"))
        == s["conditional"]["pairs"]
    )
    surprise = s["by_query_surprise"]
    assert surprise["bins_m"] == [1.0, 3.0] and set(surprise["all"]) == {"<1m", "1-3m", ">=3m"}
    assert sum(r["pairs"] for r in surprise["all"].values()) == s["conditional"]["pairs"]
    assert (
        sum(r["pairs"] for r in surprise["leader_follower+crossing"].values())
        == s["by_pair_type"]["leader_follower+crossing"]["pairs"]
    )
    assert s["brake_test"]["pairs"] > 0
    if fusion == Fusion.NONE:
        # a query-blind model gains nothing from any query; the rows differ only by float32 rounding, which
        # depends on the batch shape and the CPU's kernels (2e-9 relative seen on one machine)
        assert s["conditional"]["wade6"] == pytest.approx(s["marginal"]["wade6"], rel=1e-6)
        assert s["conditional_shuffled"]["wade6"] == pytest.approx(s["conditional"]["wade6"], rel=1e-6)
        assert s["brake_test"]["predicted_shift_m_median"] == pytest.approx(0.0, abs=1e-6)
    else:  # an untrained network still reads the query: the brake plan moves its output
        assert s["brake_test"]["predicted_shift_m_median"] > 1e-4


def test_query_surprise_is_the_query_agents_own_marginal_error() -> None:
    """Every pair carries the marginal wADE^6 of its query agent on that agent's true future: the same
    value for all pairs of one query, and equal to the marginal error the same scene gives that agent
    as a target (it is one of the targets)."""
    cfg = tiny_config()
    model = build_model(cfg).eval()
    scenes = [following_scene(np.random.default_rng(5), 6)]
    scores = score_pairs(model, scenes, max_queries=2, progress=False)
    values = np.unique(scores.query_surprise_m)
    assert values.size == 2 and np.isfinite(values).all() and (values > 0).all()
    marginal = scores.values["marginal/wade6"]
    # the marginal row of a target is the same whichever query the pair has: each query's own error is there
    assert all(np.isclose(marginal, v, rtol=1e-6).any() for v in values)
