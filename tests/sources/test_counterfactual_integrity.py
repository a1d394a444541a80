"""Readers check a counterfactual folder against its index: each corruption below was used silently before.

A counterfactual folder is a shard folder whose index records also list ``cf-XXXXX.npz`` with its
sha256 and the branches per scene. Every case is a valid file in the wrong place or an index that
promises something else; each is refused by every reader (scene + record pairs, the records of one
file, the causal labels, the interventional training shards), naming the folder, the file and what
differs. The records are built directly (no SUMO run), so these tests take milliseconds.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbp_prio.causal.labels import iter_labels
from cbp_prio.io_utils import sha256_bytes, write_bytes_atomic
from cbp_prio.model.interventional import materialise
from cbp_prio.scene import Scene
from cbp_prio.sources.shards import DataFolderError, read_shard, shard_name, write_index, write_shard
from cbp_prio.sources.sumo.counterfactual import (
    CounterfactualRecord,
    Intervention,
    cf_name,
    iter_counterfactuals,
    read_records,
    record_bytes,
)
from tests.sources.test_data_integrity import _edit_index
from tests.sources.test_shards import _scene

SCENES, AGENTS, FUTURE = 2, 3, 40


def make_record(scene: Scene, seed: int, branches: int = 3) -> CounterfactualRecord:
    """The branches of a scene: the factual future first, then ego plans that shift the others."""
    assert scene.future_xy is not None and scene.future_valid is not None
    rng = np.random.default_rng(seed)
    kinds = [Intervention.NONE, Intervention.BRAKE, Intervention.ACCELERATE, Intervention.REMOVE][:branches]
    xy = np.stack([np.where(scene.future_valid[..., None], scene.future_xy, 0.0)] * branches).astype(np.float32)
    xy[1:] += rng.normal(size=xy[1:].shape).astype(np.float32)
    probes = 1
    return CounterfactualRecord(
        kind=np.asarray(kinds, np.int64),
        agent=np.asarray([-1] + [0] * (branches - 1), np.int64),
        future_xy=xy,
        future_valid=np.stack([scene.future_valid] * branches),
        query_speed_mps=np.full((branches, FUTURE), 5.0, np.float32),
        query_lane_index=np.zeros((branches, FUTURE), np.int64),
        collision=np.zeros(branches, bool),
        follower_index=-1,
        follower_gap_m=float("nan"),
        probe_ids=np.arange(probes, dtype=np.int64) + 900,
        probe_distance_m=np.full(probes, 200.0, np.float32),
        probe_xy=np.zeros((branches, probes, FUTURE, 2), np.float32),
        probe_valid=np.ones((branches, probes, FUTURE), bool),
        network_kind="grid",
    )


def write_cf_folder(root: Path, shards: int = 2, seed: int = 0) -> Path:
    """A counterfactual folder as `cbp-prio counterfactuals` writes it (same agent counts in every shard)."""
    records = []
    for k in range(shards):
        scenes = [_scene(seed + 10 * k + i, num_agents=AGENTS) for i in range(SCENES)]
        cfs = [make_record(s, seed + 10 * k + i) for i, s in enumerate(scenes)]
        data = record_bytes(cfs)
        write_bytes_atomic(root / cf_name(k), data)
        digest = write_shard(root / shard_name(k), scenes)
        records.append({
            "file": shard_name(k), "shard": k, "num_scenes": SCENES, "sha256": digest,
            "agents_per_scene": [AGENTS] * SCENES, "network_kind": "grid", "counterfactual_file": cf_name(k),
            "counterfactual_sha256": sha256_bytes(data), "branches_per_scene": [r.num_branches for r in cfs],
        })
    write_index(root, {"shards": records, "summary": {"num_scenes": SCENES * shards}, "complete": True})
    return root


def _set(key: str, value: Any) -> Callable[[Path], None]:
    return lambda d: _edit_index(d, lambda index: index["shards"][0].update({key: value}))


def _rewrite_records(seed: int, branches: int = 3) -> Callable[[Path], None]:
    """Valid records of shard 0's scenes, from another seed or with fewer branches."""

    def corrupt(root: Path) -> None:
        scenes = read_shard(root / shard_name(0))
        records = [make_record(s, seed + i, branches) for i, s in enumerate(scenes)]
        write_bytes_atomic(root / cf_name(0), record_bytes(records))

    return corrupt


def _other_folder(root: Path) -> None:
    other = write_cf_folder(root.parent / "other", shards=1, seed=70)
    shutil.copyfile(other / cf_name(0), root / cf_name(0))


def _listed_twice(root: Path) -> None:
    _edit_index(root, lambda index: index["shards"][1].update(counterfactual_file=cf_name(0)))


CASES: dict[str, tuple[Callable[[Path], None], str]] = {
    "cf_replaced_by_another": (lambda d: shutil.copyfile(d / cf_name(1), d / cf_name(0)), "cf-00000.npz: sha256"),
    "counterfactual_sha256_edited": (_set("counterfactual_sha256", "f" * 64), "cf-00000.npz: sha256"),
    "branches_per_scene_edited": (_set("branches_per_scene", [3, 4]), "branches_per_scene"),
    "branch_removed": (_rewrite_records(0, branches=2), "cf-00000.npz: sha256"),
    "record_values_changed": (_rewrite_records(1000), "cf-00000.npz: sha256"),
    "cf_from_another_folder": (_other_folder, "cf-00000.npz: sha256"),
    "scene_shard_replaced": (lambda d: shutil.copyfile(d / shard_name(1), d / shard_name(0)),
                             "shard-00000.npz: sha256"),
    "cf_listed_twice": (_listed_twice, "both list 'cf-00000.npz'"),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_every_reader_refuses_a_counterfactual_folder_that_differs_from_its_index(case: str, tmp_path: Path) -> None:
    root = write_cf_folder(tmp_path / "cf")
    assert len(list(iter_counterfactuals(root))) == 2 * SCENES
    corrupt, what = CASES[case]
    corrupt(root)
    readers: dict[str, Callable[[], object]] = {
        "iter_counterfactuals": lambda: list(iter_counterfactuals(root)),
        "iter_labels": lambda: list(iter_labels(root)),
        "materialise": lambda: materialise(root, tmp_path / "branches", progress=False),
    }
    if "shard" not in case and "twice" not in case:
        readers["read_records"] = lambda: read_records(root / cf_name(0))
    for name, read in readers.items():
        with pytest.raises(DataFolderError) as err:
            read()
        message = str(err.value)
        assert what in message and str(root) in message, (name, message)


def test_an_intact_counterfactual_folder_reads_everywhere(tmp_path: Path) -> None:
    root = write_cf_folder(tmp_path / "cf")
    assert [r.num_branches for r in read_records(root / cf_name(1))] == [3, 3]
    assert len(list(iter_labels(root))) == 2 * SCENES
    materialise(root, tmp_path / "branches", progress=False)
    assert json.loads((tmp_path / "branches" / "index.json").read_text())["shards"][0]["num_scenes"] == 2 * SCENES


def test_causal_bench_refuses_a_replaced_record_file_in_one_line(
    tmp_path: Path, tiny_model_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cbp_prio.cli import main

    root = write_cf_folder(tmp_path / "cf")
    args = ["causal-bench", "--data", str(root), "--model", str(tiny_model_dir), "--json", str(tmp_path / "b.json"),
            "--no-figures", "--no-progress"]
    assert main(args) == 0
    capsys.readouterr()
    shutil.copyfile(root / cf_name(1), root / cf_name(0))  # the bench scored it with rc 0 before
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("cbp-prio causal-bench: error: ") and "cf-00000.npz: sha256" in err


def test_a_materialised_branch_folder_is_verified_like_any_shard_folder(tmp_path: Path) -> None:
    """materialise records each branch shard's sha256, so a shard replaced afterwards is refused by name."""
    root = write_cf_folder(tmp_path / "cf")
    out = tmp_path / "branches"
    materialise(root, out, progress=False)
    shards = json.loads((out / "index.json").read_text())["shards"]
    assert all(len(rec["sha256"]) == 64 for rec in shards)
    assert len(read_shard(out / shards[0]["file"])) == shards[0]["num_scenes"]
    scenes = read_shard(out / shards[0]["file"])
    write_shard(out / shards[0]["file"], scenes[:1])  # a valid shard, but not the one the index lists
    with pytest.raises(DataFolderError, match="sha256"):
        read_shard(out / shards[0]["file"])
    again = tmp_path / "again"
    materialise(root, again, progress=False)
    (again / "index.json").unlink()
    materialise(root, again, progress=False)  # a rerun over the shards already written records them too
    assert json.loads((again / "index.json").read_text())["shards"][0]["sha256"] == shards[0]["sha256"]
