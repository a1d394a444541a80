"""Batches with several query rows per scene, query sampling, batch joining, interventional mixing."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from model_helpers import following_scene, tiny_config

from cbp_prio.model.data import FeatureArrays, concat_batches, sample_batch
from cbp_prio.model.interventional import branch_scenes
from cbp_prio.model.train import METRICS_NAME, _batch, train
from cbp_prio.sources.shards import write_index, write_shard
from cbp_prio.sources.sumo.counterfactual import Branch, Intervention


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("data")
    rng = np.random.default_rng(1)
    write_shard(root / "shard-00000.npz", [following_scene(rng, int(rng.integers(3, 9))) for _ in range(30)])
    write_index(root, {"shards": [{"file": "shard-00000.npz", "num_scenes": 30, "network_kind": "grid"}]})
    return root


@pytest.fixture(scope="module")
def arrays(folder: Path) -> FeatureArrays:
    return FeatureArrays.load(folder, tiny_config().features, workers=1, progress=False)


def test_rows_marginal_then_conditional_and_query_masked(arrays: FeatureArrays) -> None:
    rng = np.random.default_rng(0)
    b = sample_batch(arrays, np.arange(8), rng, 20, 0.95, queries_per_scene=4, ego_query_fraction=1.0)
    assert b["query_agent"].shape == (8, 4)
    assert (b["query_agent"][:, 0] == -1).all()
    assert (b["query_agent"][:, 1:] == 0).all()  # ego always (its future is known in these scenes)
    assert b["target_valid"].shape == (8, 4, 20, 40)
    ego_col = b["predict_index"] == 0
    assert ego_col[:, 0].all()
    assert b["target_valid"][:, 1:, 0].sum() == 0  # the ego is the query: not a target of those rows
    assert b["target_valid"][:, 0, 0].sum() > 0  # but it is in the marginal row
    np.testing.assert_array_equal(b["query_xy"][:, 0], 0.0)


def test_remembered_interacting_agents_give_the_same_batches(folder: Path) -> None:
    """`FeatureArrays.interacting` only saves time: batches equal those of a fresh load (no memory)."""
    warm = FeatureArrays.load(folder, tiny_config().features, workers=1, progress=False)
    for step in range(6):  # overlapping scene sets, so remembered entries are reused across batch paddings
        scenes = np.random.default_rng(step).choice(30, 6, replace=False)
        fresh = FeatureArrays(warm.arrays)  # nothing remembered
        a = sample_batch(fresh, scenes, np.random.default_rng(step), 20, 0.95, 4, 0.0, 1.0)
        b = sample_batch(warm, scenes, np.random.default_rng(step), 20, 0.95, 4, 0.0, 1.0)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert len(warm.interacting) > 6  # it did remember, across steps


def test_uniform_queries_are_not_only_the_ego(arrays: FeatureArrays) -> None:
    rng = np.random.default_rng(0)
    b = sample_batch(arrays, np.arange(16), rng, 20, 0.95, queries_per_scene=4)
    assert (b["query_agent"][:, 1:] > 0).any()


def test_concat_batches_pads_agents_and_lanes(arrays: FeatureArrays) -> None:
    rng = np.random.default_rng(0)
    small = sample_batch(arrays, np.array([0]), rng, 20, 0.95, queries_per_scene=2)
    big = sample_batch(arrays, np.arange(1, 6), rng, 20, 0.95, queries_per_scene=2)
    both = concat_batches([small, big])
    A = max(small["agent_valid"].shape[1], big["agent_valid"].shape[1])
    assert both["agent_history"].shape[:2] == (6, A)
    assert both["agent_valid"][0].sum() == small["agent_valid"][0].sum()
    np.testing.assert_array_equal(both["query_agent"], np.concatenate([small["query_agent"], big["query_agent"]]))


def test_interventional_batches_train_only_rows_that_query_the_ego(arrays: FeatureArrays) -> None:
    """On branch scenes the ego's future is an exogenous plan: only p(others | do(ego plan)) rows train."""
    cfg = tiny_config()
    cfg = replace(cfg, train=replace(cfg.train, queries_per_scene=4, ego_query_fraction=0.0))
    plain = _batch(arrays, np.arange(12), np.random.default_rng(0), cfg)
    assert plain["target_valid"][:, 0].sum() > 0  # the marginal row trains on ordinary scenes
    assert (plain["query_agent"][:, 1:] > 0).any()
    b = _batch(arrays, np.arange(12), np.random.default_rng(0), cfg, interventional=True)
    assert (b["query_agent"][:, 1:] == 0).all()  # every conditional row queries the ego
    assert b["target_valid"][:, 0].sum() == 0  # no marginal row is trained
    assert b["target_valid"][:, 1:].sum() > 0


def test_training_mixes_interventional_data(folder: Path, tmp_path: Path) -> None:
    cfg = tiny_config(steps=6, log_every=3, checkpoint_every=6)
    cfg = replace(cfg, train=replace(cfg.train, interventional_fraction=0.25))
    train(folder, tmp_path, cfg, progress=False, interventional_data=folder)
    rows = [json.loads(x) for x in (tmp_path / METRICS_NAME).read_text().splitlines()]
    assert rows[-1]["step"] == 6 and np.isfinite(rows[-1]["loss"])
    with pytest.raises(ValueError, match="interventional_data"):
        train(folder, tmp_path / "x", cfg, progress=False)


def test_branch_scenes_take_the_branch_future() -> None:
    scene = following_scene(np.random.default_rng(2), 4)
    assert scene.future_xy is not None
    plan = np.zeros((40, 2), np.float32)
    others = scene.future_xy.astype(np.float32) + 1.0
    br = Branch(Intervention.BRAKE, 0, plan, np.ones(40, bool), others, np.ones((4, 40), bool))
    (out,) = branch_scenes(scene, [br])
    assert out.future_xy is not None
    np.testing.assert_array_equal(out.future_xy[0], 0.0)
    np.testing.assert_allclose(out.future_xy[1:], others[1:])
    np.testing.assert_array_equal(out.history_xy, scene.history_xy)


def test_a_designated_query_agent_is_queried_where_the_ego_would_be(tmp_path: Path) -> None:
    """A shard whose record lists ``query_index`` (agent-plan scenes) makes that agent the query of the
    ego-query draws and of the trained interventional rows; the other shards keep the ego, and a folder
    without ``query_index`` caches no such array (its cache is the one it always was)."""
    from cbp_prio.features import build_features
    from cbp_prio.model.data import QUERY_KEY, _sources

    rng = np.random.default_rng(3)
    plain = [following_scene(rng, 5) for _ in range(4)]
    planned = [following_scene(rng, 5) for _ in range(4)]
    query = [1, 2, 3, 4]
    write_shard(tmp_path / "shard-00000.npz", plain)
    write_shard(tmp_path / "agent-plans-shard-00000.npz", planned)
    write_index(tmp_path, {"shards": [
        {"file": "shard-00000.npz", "num_scenes": 4},
        {"file": "agent-plans-shard-00000.npz", "num_scenes": 4, "query_index": query},
    ]})
    cfg = tiny_config()
    data = FeatureArrays.load(tmp_path, cfg.features, workers=1, progress=False)
    kept = [build_features(s, cfg.features).agent_index for s in planned]
    want = [int(np.flatnonzero(k == j)[0]) for k, j in zip(kept, query, strict=True)]
    designated = data.designated_query(np.arange(8))
    assert designated.tolist() == [0] * 4 + want and min(want) > 0
    b = sample_batch(data, np.arange(8), np.random.default_rng(0), 20, 0.95, 3, ego_query_fraction=1.0)
    np.testing.assert_array_equal(b["query_agent"][:, 1:], np.repeat(designated[:, None], 2, axis=1))
    cfg = replace(cfg, train=replace(cfg.train, queries_per_scene=4, ego_query_fraction=0.0))
    tb = _batch(data, np.arange(8), np.random.default_rng(1), cfg, interventional=True)
    trained = tb["target_valid"].sum(axis=(2, 3)) > 0  # (B, Q)
    assert trained[:, 1:].all() and not trained[:, 0].any()
    assert (tb["query_agent"][trained] == np.repeat(designated[:, None], 4, axis=1)[trained]).all()
    # the planned agent is not its own target, the ego is
    assert tb["target_valid"][4:, 1:, 0].sum() > 0

    old = tmp_path / "old"
    old.mkdir()
    write_shard(old / "shard-00000.npz", plain)
    write_index(old, {"shards": [{"file": "shard-00000.npz", "num_scenes": 4}]})
    assert QUERY_KEY not in FeatureArrays.load(old, cfg.features, workers=1, progress=False).arrays
    assert "query_index" not in _sources(old, [{"file": "shard-00000.npz", "num_scenes": 4, "sha256": "x"}])[0]
