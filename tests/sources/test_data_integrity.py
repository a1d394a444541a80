"""Readers check a data folder against its index: each corruption below was used silently before.

Every case is a valid file in the wrong place or an index that promises something else, so only a
comparison with ``index.json`` (sha256, scene and agent counts, unique entries, summary) finds it.
Each must be refused by every reader, naming the folder, the file and what differs.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cbp_prio.sources.loading import load_scene_from_path
from cbp_prio.sources.shards import (
    DataFolderError,
    ShardError,
    iter_scenes,
    load_index,
    read_shard,
    shard_name,
    write_index,
    write_shard,
)
from tests.sources.test_shards import _scene

pytestmark = pytest.mark.runtime  # numpy only: also runs in `make test-runtime`

SCENES_PER_SHARD = 3


def write_folder(root: Path, shards: int = 3, seed: int = 0) -> Path:
    """A data folder as `cbp-prio generate` writes it: sha256, agents per scene, summary."""
    records = []
    for k in range(shards):
        scenes = [_scene(seed + 10 * k + i, num_agents=2 + (k + i) % 3) for i in range(SCENES_PER_SHARD)]
        digest = write_shard(root / shard_name(k), scenes)
        records.append({"file": shard_name(k), "shard": k, "num_scenes": len(scenes), "sha256": digest,
                        "agents_per_scene": [s.num_agents for s in scenes]})
    write_index(root, {"shards": records, "summary": {"num_scenes": SCENES_PER_SHARD * shards}, "complete": True})
    return root


def _edit_index(root: Path, change: Callable[[dict[str, Any]], None]) -> None:
    index = json.loads((root / "index.json").read_text())
    change(index)
    write_index(root, index)


def _set(k: int, key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def change(index: dict[str, Any]) -> None:
        index["shards"][k][key] = value

    return change


def _count(delta: int) -> Callable[[dict[str, Any]], None]:
    def change(index: dict[str, Any]) -> None:  # the summary follows, so only the shard's count is wrong
        index["shards"][0]["num_scenes"] += delta
        index["summary"]["num_scenes"] += delta

    return change


def _twice(index: dict[str, Any]) -> None:
    index["shards"][2] = dict(index["shards"][0])


def _rewrite(root: Path, scenes: list[Any]) -> None:
    write_shard(root / shard_name(0), scenes)


def _changed_scene(root: Path) -> None:  # valid scenes with other values, same counts
    _rewrite(root, [_scene(100 + i, num_agents=s.num_agents) for i, s in enumerate(read_shard(root / shard_name(0)))])


def _other_folder(root: Path) -> None:
    other = write_folder(root.parent / "other", shards=1, seed=50)
    shutil.copyfile(other / shard_name(0), root / shard_name(0))


CASES: dict[str, tuple[Callable[[Path], None], str]] = {
    # the reproducer: `cp D/shard-00001.npz D/shard-00000.npz`
    "shard_replaced_by_another": (lambda d: shutil.copyfile(d / shard_name(1), d / shard_name(0)), "sha256"),
    "index_sha256_edited": (lambda d: _edit_index(d, _set(0, "sha256", "0" * 64)), "sha256"),
    "num_scenes_raised": (lambda d: _edit_index(d, _count(+1)), "num_scenes = 4"),
    "num_scenes_lowered": (lambda d: _edit_index(d, _count(-1)), "num_scenes = 2"),
    "shard_emptied": (lambda d: _rewrite(d, []), "sha256"),
    "scene_removed": (lambda d: _rewrite(d, read_shard(d / shard_name(0))[:2]), "sha256"),
    "scene_values_changed": (_changed_scene, "sha256"),
    "shard_from_another_folder": (_other_folder, "sha256"),
    "agents_per_scene_edited": (lambda d: _edit_index(d, _set(0, "agents_per_scene", [9, 9, 9])), "agents_per_scene"),
    "entry_listed_twice": (lambda d: _edit_index(d, _twice), "both list 'shard-00000.npz'"),
    "summary_num_scenes_edited": (lambda d: _edit_index(d, lambda i: i["summary"].update(num_scenes=8)),
                                  "summary.num_scenes = 8"),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_every_reader_refuses_a_folder_that_differs_from_its_index(case: str, tmp_path: Path) -> None:
    root = write_folder(tmp_path / "data")
    corrupt, what = CASES[case]
    corrupt(root)
    readers: dict[str, Callable[[], object]] = {
        "iter_scenes": lambda: list(iter_scenes(root)),
        "read_shard": lambda: read_shard(root / shard_name(0)),
        "load_scene": lambda: load_scene_from_path(root, index=1),
    }
    for name, read in readers.items():
        with pytest.raises(DataFolderError) as err:
            read()
        message = str(err.value)
        assert what in message, (name, message)
        assert str(root) in message and ("shard-00000.npz" in message or "index.json" in message), (name, message)
    assert issubclass(DataFolderError, ShardError) and issubclass(DataFolderError, ValueError)


def test_an_intact_folder_reads_and_an_index_without_hashes_is_checked_on_counts(tmp_path: Path) -> None:
    root = write_folder(tmp_path / "data")
    assert len(list(iter_scenes(root))) == 9
    # an index as written by hand or by an older tool: no sha256, no agents_per_scene, no summary
    write_index(root, {"shards": [{"file": shard_name(k), "num_scenes": SCENES_PER_SHARD} for k in range(3)]})
    assert len(list(iter_scenes(root))) == 9
    _edit_index(root, _set(1, "num_scenes", 2))
    with pytest.raises(DataFolderError, match="shard-00001.npz: holds 3 scenes, index.json says num_scenes = 2"):
        list(iter_scenes(root))


def test_a_shard_outside_an_indexed_folder_is_read_unchecked(tmp_path: Path) -> None:
    root = write_folder(tmp_path / "data")
    loose = tmp_path / "loose.npz"
    shutil.copyfile(root / shard_name(1), loose)
    assert len(read_shard(loose)) == SCENES_PER_SHARD
    shutil.copyfile(root / shard_name(1), root / "unlisted.npz")  # in the folder, yet not one of its shards
    assert len(read_shard(root / "unlisted.npz")) == SCENES_PER_SHARD
    assert load_index(root)["summary"]["num_scenes"] == 9
