"""Counterfactual branches: bit-exact factual re-run, each intervention's effect, storage, resume, Ray."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from cbp_prio.sources.shards import file_sha256, load_index, read_shard  # noqa: E402
from cbp_prio.sources.sumo.counterfactual import (  # noqa: E402
    EGO_PLANS,
    CounterfactualConfig,
    Intervention,
    InterventionConfig,
    cf_name,
    generate_counterfactuals,
    iter_branches,
    iter_counterfactuals,
)
from cbp_prio.sources.sumo.generate import GenerateConfig, run_rate  # noqa: E402
from cbp_prio.sources.sumo.scenes import CutConfig  # noqa: E402

# seed 2008: unit 0 is a roundabout (small, fast); one simulation fills both shards
CFG = CounterfactualConfig(
    base=GenerateConfig(scenes=6, seed=2008, shard_size=3, shards_per_unit=2, warmup_s=30.0,
                        cut=CutConfig(egos_per_cut=3)),
    interventions=InterventionConfig(max_removals=3),
)


@pytest.fixture(scope="module")
def cf_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cf") / "data"
    index = generate_counterfactuals(out, CFG, workers=1, progress=False)
    assert index["complete"]
    return out


def test_folder_is_an_ordinary_shard_folder_with_records(cf_dir: Path) -> None:
    index = load_index(cf_dir)
    assert index["generator_version"] == "sumo-cf-1" and index["summary"]["num_scenes"] == 6
    assert run_rate(index) > 0
    for rec in index["shards"]:
        assert file_sha256(cf_dir / rec["counterfactual_file"]) == rec["counterfactual_sha256"]
        assert len(read_shard(cf_dir / rec["file"])) == 3
    pairs = list(iter_counterfactuals(cf_dir))
    assert len(pairs) == 6


def test_no_intervention_branch_reproduces_the_factual_future_bit_for_bit(cf_dir: Path) -> None:
    for scene, rec in iter_counterfactuals(cf_dir):
        assert scene.future_xy is not None and scene.future_valid is not None
        assert rec.kind[0] == Intervention.NONE
        assert np.array_equal(rec.future_valid[0], scene.future_valid)
        assert np.array_equal(rec.future_xy[0], scene.future_xy)  # exact, not approximately
        # and the interventions do change something somewhere
        assert rec.num_branches >= 4


def test_branches_per_scene(cf_dir: Path) -> None:
    for scene, rec in iter_counterfactuals(cf_dir):
        kinds = [Intervention(int(k)) for k in rec.kind]
        assert kinds[1:3] == [Intervention.BRAKE, Intervention.ACCELERATE]
        removed = rec.agent[rec.kind == Intervention.REMOVE]
        assert removed.tolist() == list(range(1, min(scene.num_agents, 4)))
        for b in np.flatnonzero(rec.kind == Intervention.REMOVE):
            assert not rec.future_valid[b, rec.agent[b]].any()  # a removed agent is gone
        assert (rec.probe_distance_m > 150.0).all()


def test_iter_branches_gives_ego_plans_as_queries(cf_dir: Path) -> None:
    n = 0
    for scene, br in iter_branches(cf_dir):
        assert br.kind in EGO_PLANS and br.agent == 0
        assert br.future_xy.shape == (scene.num_agents, 40, 2)
        assert np.array_equal(br.query_future_xy, br.future_xy[0])
        n += 1
    assert n >= 12


def test_resume_restores_a_deleted_record_identically(cf_dir: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(cf_dir, copy)
    before = file_sha256(copy / cf_name(1))
    (copy / cf_name(1)).unlink()
    index = generate_counterfactuals(copy, CFG, workers=1, progress=False)
    assert index["complete"] and file_sha256(copy / cf_name(1)) == before
    assert len(index["runs"]) == 2  # the resumed run is recorded beside the first


def test_ray_executor_writes_the_same_shards(cf_dir: Path, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    from cbp_prio.sources.sumo.generate import generate

    out = tmp_path / "ray"
    index = generate_counterfactuals(out, CFG, workers=2, progress=False, executor="ray")
    assert index["complete"]
    for rec in load_index(cf_dir)["shards"]:
        for key in ("file", "counterfactual_file"):
            assert file_sha256(out / rec[key]) == file_sha256(cf_dir / rec[key])
    assert index["runs"][-1]["executor"] == "ray"
    # ordinary generation: the same bytes with both executors
    gcfg = GenerateConfig(scenes=4, seed=2008, shard_size=2, shards_per_unit=1, warmup_s=30.0)
    local = generate(tmp_path / "gen-local", gcfg, workers=1, progress=False)
    ray_ix = generate(tmp_path / "gen-ray", gcfg, workers=2, progress=False, executor="ray")
    assert [r["sha256"] for r in local["shards"]] == [r["sha256"] for r in ray_ix["shards"]]
