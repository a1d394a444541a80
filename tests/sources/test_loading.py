"""`load_scene_from_path`: one scene from a scene file, shard, data folder, AV2 folder/parquet or WOMD file."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbp_prio.scene import Scene, SceneError, save_scene
from cbp_prio.sources import load_scene_from_path
from cbp_prio.sources.shards import shard_name, write_index, write_shard

pytestmark = pytest.mark.runtime  # numpy + onnxruntime + hypothesis only: also runs in `make test-runtime`


def _scenes(small_scene: Scene, count: int) -> list[Scene]:
    """``count`` distinct scenes: the small scene shifted by i metres."""
    out = []
    for i in range(count):
        kw = small_scene.to_arrays()
        kw["history_xy"] = kw["history_xy"] + float(i)
        out.append(Scene(**kw))
    return out


def _same(a: Scene, b: Scene) -> bool:
    return all(
        np.array_equal(getattr(a, f.name), getattr(b, f.name), equal_nan=getattr(a, f.name).dtype.kind == "f")
        if isinstance(getattr(a, f.name), np.ndarray)
        else getattr(a, f.name) == getattr(b, f.name)
        for f in dataclasses.fields(Scene)
    )


def _data_folder(root: Path, scenes: list[Scene], per_shard: int) -> Path:
    records = []
    for k in range(0, len(scenes), per_shard):
        name = shard_name(k // per_shard)
        write_shard(root / name, scenes[k : k + per_shard])
        records.append({"file": name, "num_scenes": len(scenes[k : k + per_shard])})
    write_index(root, {"shards": records})
    return root


def _shard(count: int) -> Callable[[Path, list[Scene]], Path]:
    def build(d: Path, scenes: list[Scene]) -> Path:
        write_shard(d / "s.npz", scenes[:count])
        return d / "s.npz"

    return build


# (id, build(tmp_path, scenes) -> path, index, position of the expected scene in `scenes`)
GOOD_CASES: list[tuple[str, Callable[[Path, list[Scene]], Path], int | None, int]] = [
    ("scene-file", lambda d, s: save_scene(s[0], d / "one.npz"), None, 0),
    ("scene-file-index-0", lambda d, s: save_scene(s[0], d / "one.npz"), 0, 0),
    ("shard-of-one", _shard(1), None, 0),
    ("shard-index-2", _shard(3), 2, 2),
    ("data-folder-first-shard", lambda d, s: _data_folder(d / "data", s, 2), 1, 1),
    ("data-folder-across-shards", lambda d, s: _data_folder(d / "data", s, 2), 4, 4),
]


@pytest.mark.parametrize(("build", "index", "expected"), [c[1:] for c in GOOD_CASES], ids=[c[0] for c in GOOD_CASES])
def test_reads_the_named_scene(
    tmp_path: Path, small_scene: Scene, build: Callable[[Path, list[Scene]], Path], index: int | None, expected: int
) -> None:
    scenes = _scenes(small_scene, 5)
    assert _same(load_scene_from_path(build(tmp_path, scenes), index), scenes[expected])


def _write(name: str, data: bytes) -> Callable[[Path, list[Scene]], Path]:
    def build(d: Path, s: list[Scene]) -> Path:
        (d / name).write_bytes(data)
        return d / name

    return build


# (id, build, index, error type, message pattern)
BAD_CASES: list[tuple[str, Callable[[Path, list[Scene]], Path], Any, type[Exception], str]] = [
    (
        "scene-file-index-1",
        lambda d, s: save_scene(s[0], d / "one.npz"),
        1,
        SceneError,
        r"one\.npz: holds a single scene, index 1",
    ),
    (
        "shard-needs-index",
        _shard(3),
        None,
        SceneError,
        r"s\.npz: shard holds 3 scenes; pick one",
    ),
    (
        "shard-index-out-of-range",
        _shard(3),
        3,
        SceneError,
        r"s\.npz: index 3 out of range \(shard holds 3",
    ),
    (
        "shard-negative-index",
        _shard(3),
        -1,
        SceneError,
        r"index -1 out of range",
    ),
    (
        "data-folder-needs-index",
        lambda d, s: _data_folder(d / "data", s, 2),
        None,
        SceneError,
        r"data: data folder holds 5 scenes",
    ),
    (
        "data-folder-out-of-range",
        lambda d, s: _data_folder(d / "data", s, 2),
        5,
        SceneError,
        r"data: index 5 out of range",
    ),
    (
        "index-not-an-int",
        lambda d, s: save_scene(s[0], d / "one.npz"),
        "0",
        SceneError,
        r"index must be an int, got str",
    ),
    ("missing", lambda d, s: d / "nope.npz", None, FileNotFoundError, r"nope\.npz: no such scene file or folder"),
    ("unknown-kind", _write("scene.csv", b"x,y\n"), None, SceneError, r"scene\.csv: unknown scene file kind"),
    ("empty-npz", _write("empty.npz", b""), None, SceneError, r"empty\.npz: not a scene or shard file \(BadZipFile"),
    (
        "garbage-npz",
        _write("junk.npz", b"PK\x03\x04" + b"\x00" * 50),
        None,
        SceneError,
        r"junk\.npz: not a scene or shard file",
    ),
    ("empty-av2-folder", lambda d, s: d, None, FileNotFoundError, r"has no scenario_<id>\.parquet"),
]


@pytest.mark.parametrize(
    ("build", "index", "error", "pattern"), [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES]
)
def test_bad_path_or_index_raises_a_named_error(
    tmp_path: Path,
    small_scene: Scene,
    build: Callable[[Path, list[Scene]], Path],
    index: Any,
    error: type[Exception],
    pattern: str,
) -> None:
    path = build(tmp_path, _scenes(small_scene, 5))
    with pytest.raises(error, match=pattern):
        load_scene_from_path(path, index)


def test_av2_folder_and_its_parquet_give_the_same_scene(av2_scenario_dir: Path, av2_scene: Scene) -> None:
    parquet = next(av2_scenario_dir.glob("scenario_*.parquet"))
    assert _same(load_scene_from_path(av2_scenario_dir), av2_scene)
    assert _same(load_scene_from_path(parquet), av2_scene)
    with pytest.raises(SceneError, match="holds a single scene"):
        load_scene_from_path(av2_scenario_dir, 1)


def test_womd_tfrecord_by_index(tmp_path: Path) -> None:
    pytest.importorskip("google.protobuf")
    pytest.importorskip("google_crc32c")
    from cbp_prio.sources.womd import load_scenarios
    from tests.sources.womd_records import make_scenario, write_womd

    path = write_womd(tmp_path / "validation.tfrecord-00000-of-00001", [make_scenario("a"), make_scenario("b")])
    expected = list(load_scenarios(path))
    assert _same(load_scene_from_path(path, 1), expected[1])
    with pytest.raises(SceneError, match="holds several scenes; pick one"):
        load_scene_from_path(path)
    with pytest.raises(SceneError, match="index 2 out of range"):
        load_scene_from_path(path, 2)
    single = write_womd(tmp_path / "one.tfrecord", [make_scenario("c")])
    assert _same(load_scene_from_path(single), next(iter(load_scenarios(single))))
