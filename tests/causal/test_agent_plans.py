"""Agent plans (an agent other than the ego follows an exogenous plan): branches, labels, training scenes, resume."""

from __future__ import annotations

import json
import shutil
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")

from cbp_prio.causal.labels import SceneLabels, format_label_stats, label_stats, max_displacement_m, scene_labels  # noqa: E402
from cbp_prio.scene import Scene  # noqa: E402
from cbp_prio.sources.shards import ShardError, read_shard  # noqa: E402
from cbp_prio.sources.sumo.counterfactual import (  # noqa: E402
    AGENT_PLANS,
    CounterfactualConfig,
    CounterfactualRecord,
    Intervention,
    InterventionConfig,
    base_index,
    generate_counterfactuals,
    iter_counterfactuals,
)

from .conftest import CF_AGENT_PLANS_CONFIG, CF_FOLDER_CONFIG  # noqa: E402

NEW_LABELS = {"agent_plan_displacement_m", "affects_by_plan"}


def _branch(rec: CounterfactualRecord, kind: Intervention, agent: int) -> int:
    hits = np.flatnonzero((rec.kind == kind) & (rec.agent == agent))
    assert hits.size == 1, f"{kind.name} of agent {agent} missing from {rec.kind}, {rec.agent}"
    return int(hits[0])


def _path_length(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


def test_the_leaders_plans_move_the_follower_ego(
    scenario_agent_plans: dict[int, tuple[Scene, CounterfactualRecord]],
) -> None:
    scene, rec = scenario_agent_plans[2]  # ego = the follower; its nearest vehicle is its leader
    j = 1
    assert int(scene.ids[j]) == 1
    assert rec.agent[np.isin(rec.kind, [int(k) for k in AGENT_PLANS])].tolist() == [j, j, j]  # only the nearest
    b = _branch(rec, Intervention.AGENT_BRAKE, j)
    assert rec.query_speed_mps[b, -1] == 0.0  # the speed of agent j, who stops
    assert _path_length(rec.future_xy[b, j]) < 0.5 * _path_length(rec.future_xy[0, j])
    a = _branch(rec, Intervention.AGENT_ACCELERATE, j)
    assert rec.query_speed_mps[a, -1] > rec.query_speed_mps[0, -1] + 1.5
    c = _branch(rec, Intervention.AGENT_LANE_CHANGE, j)
    assert (rec.query_lane_index[c, 10:15] == 1).all()  # the left lane of the 2-lane road
    lab = scene_labels(scene, rec)
    assert lab.affects_by_plan[j] and lab.agent_plan_displacement_m[j] > 10.0  # the ego brakes behind it
    disp = max_displacement_m(rec.future_xy[0], rec.future_valid[0], rec.future_xy, rec.future_valid)[:, 0]
    assert lab.agent_plan_displacement_m[j] == pytest.approx(max(disp[b], disp[a], disp[c]))
    assert np.isnan(np.delete(lab.agent_plan_displacement_m, j)).all()
    assert not np.delete(lab.affects_by_plan, j).any()


def test_a_braking_follower_does_not_move_the_leader_ego(
    scenario_agent_plans: dict[int, tuple[Scene, CounterfactualRecord]],
) -> None:
    scene, rec = scenario_agent_plans[1]
    j = 1
    assert int(scene.ids[j]) == 2  # the follower is the nearest vehicle
    b = _branch(rec, Intervention.AGENT_BRAKE, j)
    assert rec.query_speed_mps[b, -1] == 0.0
    np.testing.assert_array_equal(rec.future_xy[b, 0], rec.future_xy[0, 0])  # the leader ignores its follower


def test_other_branches_and_labels_are_those_of_a_run_without_agent_plans(
    scenario: dict[int, tuple[Scene, CounterfactualRecord]],
    scenario_agent_plans: dict[int, tuple[Scene, CounterfactualRecord]],
) -> None:
    assert scenario.keys() == scenario_agent_plans.keys()
    for ego, (scene, rec0) in scenario.items():
        rec1 = scenario_agent_plans[ego][1]
        keep = ~np.isin(rec1.kind, [int(k) for k in AGENT_PLANS])
        assert not np.isin(rec0.kind, [int(k) for k in AGENT_PLANS]).any()
        for name in ("kind", "agent", "future_xy", "future_valid", "query_speed_mps", "query_lane_index", "collision",
                     "probe_xy", "probe_valid"):
            np.testing.assert_array_equal(getattr(rec1, name)[keep], getattr(rec0, name), err_msg=name)
        lab0, lab1 = scene_labels(scene, rec0), scene_labels(scene, rec1)
        for f in fields(SceneLabels):
            if f.name not in NEW_LABELS:
                np.testing.assert_array_equal(getattr(lab1, f.name), getattr(lab0, f.name), err_msg=f.name)
        assert np.isnan(lab0.agent_plan_displacement_m).all() and not lab0.affects_by_plan.any()


def test_arguments_and_index_without_agent_plans_are_unchanged() -> None:
    """A folder made without agent plans stores the arguments and intervention listing it always did."""
    plain = CF_FOLDER_CONFIG.to_json()["interventions"]
    assert set(plain) == {"max_removals", "ego_plans", "brake_decel_mps2", "accelerate_delta_mps",
                          "stop_max_decel_mps2", "follower_max_gap_m", "probe_min_distance_m", "max_probes",
                          "lane_change_hold_s", "placebo"}
    assert list(base_index(CF_FOLDER_CONFIG)["counterfactual"]["interventions"].values()) == list(range(8))
    assert CF_AGENT_PLANS_CONFIG.to_json()["interventions"]["agent_plans"] == 2
    listed = base_index(CF_AGENT_PLANS_CONFIG)["counterfactual"]["interventions"]
    assert {k: listed[k] for k in ("AGENT_BRAKE", "AGENT_ACCELERATE", "AGENT_LANE_CHANGE")} == {
        "AGENT_BRAKE": 9, "AGENT_ACCELERATE": 10, "AGENT_LANE_CHANGE": 11}
    with pytest.raises(ValueError, match="agent_plans"):
        InterventionConfig(agent_plans=-1)


def test_a_folder_made_without_agent_plans_resumes(cf_folder: Path, tmp_path: Path) -> None:
    """Resuming it with its own arguments redoes nothing; with agent plans it is refused (other arguments)."""
    copy = tmp_path / "cf"
    shutil.copytree(cf_folder, copy)
    before = json.loads((copy / "index.json").read_text())
    index = generate_counterfactuals(copy, CF_FOLDER_CONFIG, workers=1, progress=False)
    assert index["complete"] and index["runs"] == before["runs"] and index["shards"] == before["shards"]
    assert json.loads((copy / "index.json").read_text()) == before
    more = CounterfactualConfig(base=CF_FOLDER_CONFIG.base,
                                interventions=replace(CF_FOLDER_CONFIG.interventions, agent_plans=1))
    with pytest.raises(ShardError, match="arguments"):
        generate_counterfactuals(copy, more, workers=1, progress=False)
    stats = label_stats(cf_folder)
    assert stats["agent_plan_agents"] == 0 and np.isnan(stats["affects_by_plan_fraction"])
    assert "agent plans" not in format_label_stats(stats)


def test_agent_plan_scenes_are_materialised_with_the_planned_agent_as_the_query(
    cf_folder_agent_plans: Path, tmp_path: Path
) -> None:
    from cbp_prio.features import build_features
    from cbp_prio.model.data import FeatureArrays
    from cbp_prio.model.interventional import AGENT_PLAN_PREFIX, materialise

    stats = label_stats(cf_folder_agent_plans)
    assert stats["agent_plan_agents"] > 0 and "agent plans" in format_label_stats(stats)
    out = tmp_path / "scenes"
    index = json.loads(materialise(cf_folder_agent_plans, out, progress=False, agent_plans=True).read_text())
    ego_rec, agent_rec = index["shards"]
    assert agent_rec["file"] == AGENT_PLAN_PREFIX + ego_rec["file"] and "query_index" not in ego_rec
    plain = json.loads(materialise(cf_folder_agent_plans, tmp_path / "plain", progress=False).read_text())
    assert plain["shards"] == [ego_rec]  # the ego-plan shard is the one written without the option
    want_query, want_future = [], []
    for _, rec in iter_counterfactuals(cf_folder_agent_plans):
        for b in np.flatnonzero(np.isin(rec.kind, [int(k) for k in AGENT_PLANS])):
            want_query.append(int(rec.agent[b]))
            want_future.append(rec.future_xy[b])
    assert agent_rec["query_index"] == want_query and set(want_query) <= {1, 2}
    scenes = read_shard(out / agent_rec["file"])
    assert len(scenes) == len(want_query) == agent_rec["num_scenes"]
    for scene, fut in zip(scenes, want_future, strict=True):
        assert scene.future_xy is not None and scene.future_valid is not None
        np.testing.assert_array_equal(np.where(scene.future_valid[..., None], scene.future_xy, 0.0), fut)
    again = json.loads(materialise(cf_folder_agent_plans, out, progress=False, agent_plans=True).read_text())
    assert again["shards"][1] == agent_rec  # a re-run keeps the shard and lists the same record

    from cbp_prio.model.config import ExperimentConfig

    features = ExperimentConfig().features
    data = FeatureArrays.load(out, features, workers=1, progress=False)
    designated = data.designated_query(np.arange(data.num_scenes))
    n = ego_rec["num_scenes"]
    assert (designated[:n] == 0).all()
    for k, (scene, j) in enumerate(zip(scenes, want_query, strict=True)):
        assert designated[n + k] == int(np.flatnonzero(build_features(scene, features).agent_index == j)[0]) > 0
