"""Shard storage: round trips, deterministic bytes, resume-safe index, errors that name the file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.scene import Scene
from cbp_prio.sources.shards import (
    ShardError,
    file_sha256,
    iter_scenes,
    list_shards,
    load_index,
    read_shard,
    shard_bytes,
    shard_name,
    write_index,
    write_shard,
)

pytestmark = pytest.mark.runtime  # numpy + onnxruntime + hypothesis only: also runs in `make test-runtime`


def _scene(seed: int, num_agents: int = 3, num_lanes: int = 2) -> Scene:
    rng = np.random.default_rng(seed)
    return Scene(
        ids=np.arange(num_agents, dtype=np.int64) + 100 * seed,
        types=np.ones(num_agents, dtype=np.int64),
        history_xy=rng.normal(size=(num_agents, 6, 2)).astype(np.float32),
        history_heading=rng.normal(size=(num_agents, 6)).astype(np.float32),
        history_velocity=rng.normal(size=(num_agents, 6, 2)).astype(np.float32),
        history_valid=np.ones((num_agents, 6), dtype=bool),
        size_lw=np.full((num_agents, 2), 2.0, dtype=np.float32),
        ego_index=0,
        lane_xy=rng.normal(size=(num_lanes, 16, 2)).astype(np.float32),
        lane_valid=np.ones((num_lanes, 16), dtype=bool),
        dt_s=0.2,
        future_xy=rng.normal(size=(num_agents, 40, 2)).astype(np.float32),
        future_valid=rng.random((num_agents, 40)) > 0.2,
        lane_tl_state=np.zeros(num_lanes, dtype=np.int64),
        lane_is_intersection=np.array([True, False][:num_lanes]),
    )


def _assert_same(a: Scene, b: Scene) -> None:
    da, db = a.to_arrays(), b.to_arrays()
    assert sorted(da) == sorted(db)
    for key, value in da.items():
        np.testing.assert_array_equal(np.asarray(value), np.asarray(db[key]), err_msg=key)
        assert np.asarray(value).dtype == np.asarray(db[key]).dtype, key


def test_round_trip(tmp_path: Path) -> None:
    scenes = [_scene(i, num_agents=2 + i, num_lanes=1 + i % 2) for i in range(5)]
    digest = write_shard(tmp_path / "s.npz", scenes)
    assert digest == file_sha256(tmp_path / "s.npz")
    back = read_shard(tmp_path / "s.npz")
    assert len(back) == 5
    for a, b in zip(scenes, back, strict=True):
        _assert_same(a, b)
    # also readable with plain numpy
    with np.load(tmp_path / "s.npz") as data:
        assert data["s0003/ids"].shape == (5,)
    assert not list(tmp_path.glob(".tmp-*"))


def test_bytes_are_deterministic() -> None:
    scenes = [_scene(i) for i in range(3)]
    assert shard_bytes(scenes) == shard_bytes([_scene(i) for i in range(3)])
    assert shard_bytes(scenes) != shard_bytes(scenes[:2])


def test_empty_shard(tmp_path: Path) -> None:
    write_shard(tmp_path / "e.npz", [])
    assert read_shard(tmp_path / "e.npz") == []


@pytest.mark.parametrize(
    "content",
    [b"not a zip at all", None],
    ids=["garbage", "truncated"],
)
def test_corrupt_shard_names_file(tmp_path: Path, content: bytes | None) -> None:
    path = tmp_path / shard_name(3)
    if content is None:
        content = shard_bytes([_scene(0), _scene(1)])[:-200]
    path.write_bytes(content)
    with pytest.raises(ShardError, match=str(path)):
        read_shard(path)


def test_missing_shard_names_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.npz"
    with pytest.raises(ShardError, match="nope.npz.*missing"):
        read_shard(path)


def test_index_and_iteration(tmp_path: Path) -> None:
    shards = []
    for k in range(2):
        write_shard(tmp_path / shard_name(k), [_scene(10 * k + i) for i in range(3)])
        shards.append({"file": shard_name(k), "num_scenes": 3})
    write_index(tmp_path, {"shards": shards, "note": "x"})
    assert load_index(tmp_path)["note"] == "x"
    assert list_shards(tmp_path) == [tmp_path / shard_name(0), tmp_path / shard_name(1)]
    all_ids = [int(s.ids[0]) for s in iter_scenes(tmp_path)]
    assert all_ids == [0, 100, 200, 1000, 1100, 1200]
    assert [int(s.ids[0]) for s in iter_scenes(tmp_path, shards=[1])] == [1000, 1100, 1200]
    assert not list(tmp_path.glob(".tmp-*"))


def test_index_errors_name_file(tmp_path: Path) -> None:
    with pytest.raises(ShardError, match="index.json.*missing"):
        load_index(tmp_path)
    (tmp_path / "index.json").write_text("{not json")
    with pytest.raises(ShardError, match="index.json.*corrupt"):
        list_shards(tmp_path)
    (tmp_path / "index.json").write_text('{"shards": [{"file": "a.npz"}]}')
    with pytest.raises(ShardError, match="index.json.*entry 0"):
        load_index(tmp_path)


def test_iter_scenes_missing_shard(tmp_path: Path) -> None:
    write_index(tmp_path, {"shards": [{"file": shard_name(0), "num_scenes": 1}]})
    with pytest.raises(ShardError, match=shard_name(0)):
        list(iter_scenes(tmp_path))


@pytest.mark.parametrize(
    ("entry", "pattern"),
    [
        pytest.param(
            {"file": "../outside.npz", "num_scenes": 1}, r"file '\.\./outside\.npz' is not a file name", id="parent-dir"
        ),
        pytest.param({"file": "/etc/passwd", "num_scenes": 1}, r"file '/etc/passwd' is not a file name", id="absolute"),
        pytest.param(
            {"file": "sub/shard.npz", "num_scenes": 1},
            r"file 'sub/shard\.npz' is not a file name in the folder",
            id="subfolder",
        ),
        pytest.param({"file": 7, "num_scenes": 1}, r"file 7 is not a file name", id="file-not-str"),
        pytest.param({"file": "a.npz", "num_scenes": "3"}, r"num_scenes '3' is not a count", id="count-str"),
        pytest.param({"file": "a.npz", "num_scenes": -1}, r"num_scenes -1 is not a count", id="count-negative"),
        pytest.param({"file": "a.npz", "num_scenes": True}, r"num_scenes True is not a count", id="count-bool"),
    ],
)
def test_index_entries_are_checked(tmp_path: Path, entry: dict[str, object], pattern: str) -> None:
    (tmp_path / "index.json").write_text(json.dumps({"shards": [entry]}))
    with pytest.raises(ShardError, match=r"index\.json: corrupt index \(shard entry 0: " + pattern):
        load_index(tmp_path)
