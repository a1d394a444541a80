"""`cbp_prio.report.pairs` and the pruning experiment on the tiny model and synthetic / AV2 scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbp_prio.config import TrafficLightState
from cbp_prio.report.pairs import (
    COLUMNS,
    PairConfig,
    PairTable,
    SceneRef,
    correlated_rule,
    iter_scene_refs,
    lane_signals,
    pair_prediction,
    scene_agents,
    score_scene,
)
from cbp_prio.report.pruning import PruningConfig, PruningSummary, prune_scene, subset_scene
from cbp_prio.runtime import Predictor
from cbp_prio.scene import Scene
from cbp_prio.sources.synthetic import synthetic_scene

FLOAT_COLUMNS = [k for k, t in COLUMNS.items() if t == "float" and "speed_change" not in k]


def test_score_scene_shapes_and_finite(report_predictor: Predictor) -> None:
    scene = synthetic_scene(14, seed=3)
    cfg = PairConfig(max_queries=3, max_targets=5)
    table = score_scene(report_predictor, scene, SceneRef("synthetic", 0), cfg)
    enc = report_predictor.encode(scene)
    agents = scene_agents(enc.features, cfg)
    want = sum(agents.targets_of(q, 5).size for q in agents.queries.tolist())
    assert len(table) == want > 0 and agents.queries.size == 3
    assert set(table.columns) == set(COLUMNS)
    for k in FLOAT_COLUMNS:
        assert np.all(np.isfinite(table[k])), k
    assert np.all(table["query_id"] != table["target_id"])
    np.testing.assert_allclose(table["delta_wade"], table["wade_marginal"] - table["wade_conditional"])
    assert np.all(table["wade_marginal"] >= table["minade_marginal"] - 1e-9)
    assert table["query_is_ego"][0] and table["query_id"][0] == scene.ego_id  # the ego is the nearest query
    assert set(table["scene"]) == {"synthetic:0"}
    again = score_scene(report_predictor, scene, SceneRef("synthetic", 0), cfg)
    np.testing.assert_array_equal(again["mi"], table["mi"])  # seeded per scene: deterministic


def test_pair_prediction_matches_scoring(report_predictor: Predictor) -> None:
    scene = synthetic_scene(12, seed=5)
    table = score_scene(report_predictor, scene, SceneRef("synthetic", 1))
    row = table.row(int(np.argmax(table["mi"])))
    pred = pair_prediction(report_predictor, scene, row["query_id"], row["target_id"])
    from cbp_prio.metrics import weighted_ade

    t = scene.index_of(row["target_id"])
    assert scene.future_xy is not None and scene.future_valid is not None
    truth, valid = scene.future_xy[t, :40], scene.future_valid[t, :40]
    assert float(weighted_ade(pred.marginal, truth, valid)) == pytest.approx(row["wade_marginal"], abs=1e-3)
    assert float(weighted_ade(pred.conditional, truth, valid)) == pytest.approx(row["wade_conditional"], abs=1e-3)
    q = scene.index_of(row["query_id"])
    np.testing.assert_allclose(pred.query_future, scene.future_xy[q, :40], atol=1e-3)
    with pytest.raises(ValueError, match="not predicted"):
        pair_prediction(report_predictor, scene, row["query_id"], row["query_id"])


def test_score_scene_av2(report_predictor: Predictor, av2_scene: Scene) -> None:
    # AV2 futures are 6 s (30 of the model's 40 steps): queries are the vehicles known over those 6 s
    assert av2_scene.future_xy is not None and av2_scene.future_valid is not None
    assert av2_scene.future_xy.shape[1] == 30
    table = score_scene(report_predictor, av2_scene, SceneRef("av2", 0))
    assert len(table) > 0
    for qid in np.unique(table["query_id"]).tolist():
        assert av2_scene.future_valid[av2_scene.index_of(qid)].all()


def test_table_csv_round_trip(report_predictor: Predictor, tmp_path: Path) -> None:
    table = score_scene(report_predictor, synthetic_scene(10, seed=2), SceneRef("shard-00000.npz", 7))
    for name in ("pairs.csv", "pairs.csv.gz"):
        table.write_csv(tmp_path / name, {"rank": np.arange(len(table))})
        back = PairTable.read_csv(tmp_path / name)
        assert len(back) == len(table)
        for k in COLUMNS:
            if COLUMNS[k] == "float":
                np.testing.assert_allclose(back[k], table[k], rtol=1e-5, equal_nan=True)
            else:
                assert back[k].tolist() == table[k].tolist(), k
    ranked = table.sorted_by("mi")
    assert np.all(np.diff(ranked["mi"]) <= 0)


def _signal_scene() -> Scene:
    """Two cars side by side on two parallel signalised lanes, one car behind on an unsignalised lane."""
    H = 6
    t = (np.arange(H) - (H - 1)) * 0.2
    xy = np.zeros((3, H, 2))
    xy[0, :, 0] = 10.0 * t
    xy[1, :, 0], xy[1, :, 1] = 10.0 * t, 3.5
    xy[2, :, 0], xy[2, :, 1] = -30.0 + 10.0 * t, -20.0
    vel = np.zeros((3, H, 2))
    vel[..., 0] = 10.0
    x = np.linspace(-50.0, 50.0, 11)
    lanes = np.stack([np.stack([x, np.full_like(x, y)], -1) for y in (0.0, 3.5, -20.0)])
    return Scene(
        ids=np.array([1, 2, 3]),
        types=np.array([1, 1, 1]),
        history_xy=xy,
        history_heading=np.zeros((3, H)),
        history_velocity=vel,
        history_valid=np.ones((3, H), bool),
        size_lw=np.tile([4.5, 2.0], (3, 1)),
        ego_index=0,
        lane_xy=lanes,
        lane_valid=np.ones((3, 11), bool),
        dt_s=0.2,
        lane_tl_state=np.array([int(TrafficLightState.RED), int(TrafficLightState.RED), 0]),
    )


def test_lane_signals_and_correlated_rule(report_predictor: Predictor) -> None:
    scene = _signal_scene()
    f = report_predictor.features(scene)
    lane, signal, junction = lane_signals(scene, f, PairConfig())
    assert lane.tolist() == [0, 1, 2]
    assert signal.tolist() == [int(TrafficLightState.RED)] * 2 + [0]
    assert not junction.any()
    n = 7
    cols = {
        "query_signal": np.array([3, 3, 3, 0, 3, 3, 3]),
        "target_signal": np.full(n, 3),
        "query_in_junction": np.array([False] * 4 + [True] + [False] * 2),
        "target_in_junction": np.zeros(n, bool),
        "lateral_m": np.array([3.5, 3.5, 0.0, 3.5, 3.5, 3.5, 3.5]),
        "longitudinal_m": np.array([5.0] * 6 + [60.0]),
        "heading_diff_deg": np.full(n, 2.0),
        "final_heading_diff_deg": np.array([1.0, 1.0, 1.0, 1.0, 1.0, 80.0, 1.0]),
        "query_speed_change_mps": np.full(n, -5.0),
        "target_speed_change_mps": np.array([-4.0, 3.0, -4.0, -4.0, -4.0, -4.0, -4.0]),
    }
    # matches / speeds change in opposite directions / same lane (leader-follower) / query not at a light /
    # query inside the junction / paths diverge (one turns) / too far ahead
    assert correlated_rule(cols, PairConfig()).tolist() == [True] + [False] * 6


def test_iter_scene_refs_spreads_and_respects_shards(report_data: Path) -> None:
    total, it = iter_scene_refs(report_data, max_scenes=4)
    refs = [r.key for r, _ in it]
    assert total == 4 and refs == ["shard-00000.npz:0", "shard-00000.npz:2", "shard-00001.npz:0", "shard-00001.npz:2"]
    total, it = iter_scene_refs(report_data, shards=[1])
    assert total == 3 and {r.shard for r, _ in it} == {"shard-00001.npz"}
    with pytest.raises(IndexError):
        iter_scene_refs(report_data, shards=[5])


def test_subset_scene_keeps_ego_and_order() -> None:
    scene = synthetic_scene(8, seed=1)
    others = [int(i) for i in scene.ids if int(i) != scene.ego_id][:3]
    sub = subset_scene(scene, others[::-1])
    assert sub.ego_index == 0 and sub.ego_id == scene.ego_id
    assert sub.ids.tolist() == [scene.ego_id] + others[::-1]
    assert sub.future_xy is not None and scene.future_xy is not None
    np.testing.assert_array_equal(sub.future_xy[1], scene.future_xy[scene.index_of(others[2])])


def test_prune_scene(report_predictor: Predictor) -> None:
    with pytest.raises(ValueError, match="fast scorer"):  # the default strategies include `fast`; tiny has none
        prune_scene(report_predictor, synthetic_scene(14, seed=4), PruningConfig(budgets=(1,)))
    cfg = PruningConfig(budgets=(1, 2, 3), strategies=("mi", "distance", "hybrid"))
    res = prune_scene(report_predictor, synthetic_scene(14, seed=4), cfg)
    assert res is not None and res.num_candidates == 13 and np.isfinite(res.baseline_wade)
    for mode in ("removed", "context"):
        for s in cfg.strategies:
            d = res.delta[(mode, s)]
            assert d.shape == (3,) and np.all(np.isfinite(d))
    assert prune_scene(report_predictor, synthetic_scene(5, seed=4), cfg) is None  # too few agents
    summary = PruningSummary(cfg)
    summary.add(res)
    summary.add(None)
    out = summary.to_dict()
    assert out["scenes"] == 1 and out["skipped"] == 1 and len(out["context"]["mi"]["mean"]) == 3


def test_report_modules_import_without_torch() -> None:
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import cbp_prio.report.cli, cbp_prio.report.mine_cli, cbp_prio.report.pairs, cbp_prio.report.pruning\n"
        "import cbp_prio.report.figures, cbp_prio.report.page, cbp_prio.report.mining, cbp_prio.report.stats\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
