"""`cbp-prio convert`: WOMD records and the AV2 fixture -> shard folders readable by every data consumer."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("google.protobuf")
pytest.importorskip("google_crc32c")
pytest.importorskip("tqdm")

from cbp_prio.cli import main  # noqa: E402
from cbp_prio.scene import Scene, SceneError  # noqa: E402
from cbp_prio.sources.convert import ConvertConfig, ConvertError, convert, find_units  # noqa: E402
from cbp_prio.sources.shards import iter_scenes, load_index  # noqa: E402
from cbp_prio.sources.womd import load_scenarios  # noqa: E402
from tests.conftest import AV2_SCENARIO_DIR  # noqa: E402
from tests.sources.womd_records import CURRENT, make_scenario, write_womd  # noqa: E402


def same_scene(a: Scene, b: Scene) -> bool:
    """Field-by-field equality of two scenes."""
    da, db = a.to_arrays(), b.to_arrays()
    return da.keys() == db.keys() and all(np.array_equal(np.asarray(da[k]), np.asarray(db[k])) for k in da)


@pytest.fixture()
def womd_dir(tmp_path: Path) -> Path:
    src = tmp_path / "womd" / "validation"
    src.mkdir(parents=True)
    write_womd(src / "validation.tfrecord-00000-of-00002", [make_scenario("a"), make_scenario("b", CURRENT + 61)])
    write_womd(src / "validation.tfrecord-00001-of-00002", [make_scenario("c")])
    return tmp_path / "womd"


def test_womd_convert_round_trip(womd_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "data"
    index = convert(womd_dir, out, ConvertConfig("womd"), progress=False)
    assert index["complete"] and [s["num_scenes"] for s in index["shards"]] == [2, 1]
    assert [m["scenario_id"] for s in index["shards"] for m in s["scenarios"]] == ["a", "b", "c"]
    assert index["shards"][0]["scenarios"][0]["tracks_to_predict"] == [5, 9]
    converted = list(iter_scenes(out))
    direct = [s for f in sorted((womd_dir / "validation").iterdir()) for s in load_scenarios(f)]
    assert len(converted) == 3 and all(same_scene(a, b) for a, b in zip(converted, direct, strict=True))
    assert converted[1].future_valid is not None and not converted[1].future_valid[:, 30:].any()


def test_resume_redoes_only_missing_shards(womd_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "data"
    first = convert(womd_dir, out, ConvertConfig("womd"), progress=False)
    shard1 = out / first["shards"][1]["file"]
    shard0 = out / first["shards"][0]["file"]
    mtime0 = shard0.stat().st_mtime_ns
    shard1.unlink()
    again = convert(womd_dir, out, ConvertConfig("womd"), progress=False)
    assert shard1.is_file() and shard0.stat().st_mtime_ns == mtime0  # shard 0 not rewritten
    assert [s["sha256"] for s in again["shards"]] == [s["sha256"] for s in first["shards"]]
    with pytest.raises(ConvertError, match="another run"):
        convert(womd_dir, out, ConvertConfig("womd", errors="skip"), progress=False)


def test_skip_bad_record_is_listed(womd_dir: Path, tmp_path: Path) -> None:
    f = womd_dir / "validation" / "validation.tfrecord-00000-of-00002"
    buf = bytearray(f.read_bytes())
    buf[20] ^= 0xFF  # inside record 0's payload
    f.write_bytes(bytes(buf))
    with pytest.raises(SceneError, match=r"record 0 \(byte 0\): data CRC mismatch"):
        convert(womd_dir, tmp_path / "strict", ConvertConfig("womd"), progress=False)
    index = convert(womd_dir, tmp_path / "lenient", ConvertConfig("womd", errors="skip"), progress=False)
    assert [m["scenario_id"] for s in index["shards"] for m in s["scenarios"]] == ["b", "c"]
    assert len(index["skipped"]) == 1 and "record 0" in index["skipped"][0]
    assert index["summary"]["records_skipped"] == 1


def test_bad_sources(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        find_units("womd", tmp_path / "absent", 10)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConvertError, match="no WOMD"):
        find_units("womd", tmp_path / "empty", 10)
    with pytest.raises(ConvertError, match="no AV2"):
        find_units("av2", tmp_path / "empty", 10)
    with pytest.raises(ConvertError, match="kind"):
        ConvertConfig("nuscenes")  # type: ignore[arg-type]


@pytest.mark.skipif(not AV2_SCENARIO_DIR.is_dir(), reason="AV2 fixture ../shared/fixtures/av2 absent")
def test_av2_fixture_through_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("pyarrow")
    from cbp_prio.sources.av2 import load_scenario

    out = tmp_path / "av2data"
    assert main(["convert", "--from", "av2", str(AV2_SCENARIO_DIR.parent), "--out", str(out), "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["num_scenes"] == 1 and summary["shards"] == 1
    index = load_index(out)
    assert index["shards"][0]["scenario_ids"] == [AV2_SCENARIO_DIR.name]
    (scene,) = list(iter_scenes(out))
    meta = index["shards"][0]["scenarios"][0]
    assert scene.id_names is not None
    names = dict(zip(scene.ids.tolist(), scene.id_names.tolist(), strict=True))
    assert names[meta["focal_id"]] == "138951"  # the fixture's focal_track_id (object_category 3)
    assert sorted(names[i] for i in meta["scored_ids"]) == ["138951", "139344"]  # + category 2
    assert same_scene(scene, load_scenario(AV2_SCENARIO_DIR))
    assert main(["convert", "--from", "womd", str(AV2_SCENARIO_DIR), "--out", str(tmp_path / "x")]) == 2


def test_workers_give_the_same_shards(womd_dir: Path, tmp_path: Path) -> None:
    one = convert(womd_dir, tmp_path / "w1", ConvertConfig("womd"), workers=1, progress=False)
    two = convert(womd_dir, tmp_path / "w2", ConvertConfig("womd"), workers=2, progress=False)
    assert [s["sha256"] for s in one["shards"]] == [s["sha256"] for s in two["shards"]]
    assert one["shards"] == two["shards"]


@pytest.mark.skipif(not AV2_SCENARIO_DIR.is_dir(), reason="AV2 fixture ../shared/fixtures/av2 absent")
def test_av2_corrupt_folder_skipped_without_torch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("pyarrow")
    monkeypatch.setitem(sys.modules, "torch", None)  # convert is deployment-side: no torch
    src = tmp_path / "av2"
    shutil.copytree(AV2_SCENARIO_DIR, src / "good")
    shutil.copytree(AV2_SCENARIO_DIR, src / "bad")
    next((src / "bad").glob("scenario_*.parquet")).write_bytes(b"not a parquet file")
    with pytest.raises(SceneError, match="bad"):
        convert(src, tmp_path / "strict", ConvertConfig("av2"), progress=False)
    index = convert(src, tmp_path / "lenient", ConvertConfig("av2", errors="skip"), progress=False)
    assert index["summary"]["num_scenes"] == 1 and index["shards"][0]["sources"] == ["bad", "good"]
    assert len(index["skipped"]) == 1 and "bad" in index["skipped"][0]
