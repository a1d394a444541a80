"""The training feature cache knows what it was built from; train survives the states a kill leaves.

Reproducers: a stale cache reused after its shards changed, finite garbage / inf / truncation in a
cached array, a torn last line of ``metrics.jsonl``, ``--resume`` before the first checkpoint, two
runs on one folder, and ``train`` killed at a seeded random point (the rerun must equal the run that
was never interrupted).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from model_helpers import following_scene, tiny_config

from cbp_prio.cli import main
from cbp_prio.io_utils import LOCK_NAME, FolderLockedError, folder_lock
from cbp_prio.model.data import CACHE_MANIFEST, FeatureArrays, FeatureCacheError
from cbp_prio.model.train import CHECKPOINT_NAME, METRICS_NAME, train
from cbp_prio.sources.shards import DataFolderError, shard_name, write_index, write_shard
from tests.sources.processes import held_lock, kill_at_random_point

SCENES = 8
FEATURES = tiny_config().features


def write_data(root: Path, seed: int = 0, shards: int = 2) -> Path:
    """A data folder as `cbp-prio generate` indexes it (sha256, counts)."""
    rng = np.random.default_rng(seed)
    records = []
    for k in range(shards):
        scenes = [following_scene(rng, int(rng.integers(3, 7))) for _ in range(SCENES)]
        digest = write_shard(root / shard_name(k), scenes)
        records.append({"file": shard_name(k), "num_scenes": SCENES, "sha256": digest,
                        "agents_per_scene": [s.num_agents for s in scenes]})
    write_index(root, {"shards": records, "summary": {"num_scenes": SCENES * shards}})
    return root


def _reindex(root: Path, k: int, scenes: list[Any]) -> None:
    """Replace shard k and record it in the index, as a regenerated folder would be."""
    index = json.loads((root / "index.json").read_text())
    index["shards"][k].update(sha256=write_shard(root / shard_name(k), scenes), num_scenes=len(scenes),
                              agents_per_scene=[s.num_agents for s in scenes])
    index["summary"]["num_scenes"] = sum(r["num_scenes"] for r in index["shards"])
    write_index(root, index)


def _load(root: Path, **kw: Any) -> FeatureArrays:
    return FeatureArrays.load(root, FEATURES, workers=1, progress=False, **kw)


def _merged(root: Path) -> Path:
    (folder,) = root.glob("features-*/all-*")
    return folder


@pytest.fixture
def data(tmp_path: Path) -> Path:
    return write_data(tmp_path / "data")


@pytest.mark.parametrize("change", ["swapped", "emptied"])
def test_a_cache_of_changed_shards_is_rebuilt_with_a_message(
    data: Path, change: str, capsys: pytest.CaptureFixture[str]
) -> None:
    before = _load(data)
    old = _merged(data)
    scenes = [following_scene(np.random.default_rng(9), 5) for _ in range(3)] if change == "swapped" else []
    _reindex(data, 0, scenes)
    after = _load(data)
    assert "was built from other source shards" in capsys.readouterr().err
    assert not old.exists() and _merged(data) != old
    assert after.num_scenes == SCENES + len(scenes) != before.num_scenes
    fresh = write_data(data.parent / "fresh")
    _reindex(fresh, 0, scenes)
    want = _load(fresh)
    for key, value in want.arrays.items():
        np.testing.assert_array_equal(after.arrays[key], value, err_msg=key)


def test_a_shard_replaced_behind_its_cache_is_refused(data: Path) -> None:
    _load(data)
    shutil.copyfile(data / shard_name(1), data / shard_name(0))  # the index still promises the old bytes
    with pytest.raises(DataFolderError, match=r"data: shard-00000.npz: sha256 differs"):
        _load(data)


def _poke(path: Path, value: float) -> None:
    arr = np.load(path, mmap_mode="r+")
    arr.reshape(-1)[:5] = value
    arr.flush()
    del arr


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("garbage", r"agent_history.npy: sha256 differs from cache.json \(changed after"),
        ("inf", r"agent_history.npy: sha256 differs from cache.json, and 5 of its values are not finite"),
        ("truncated", r"agent_history.npy: truncated or extended: \d+ bytes, \d+ when written"),
        ("missing", r"agent_history.npy: missing from the feature cache"),
    ],
)
def test_a_damaged_cache_array_is_refused_by_name(data: Path, damage: str, message: str) -> None:
    _load(data)
    path = _merged(data) / "agent_history.npy"
    if damage == "garbage":
        _poke(path, 0.5)
    elif damage == "inf":
        _poke(path, np.inf)
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:-100])
    else:
        path.unlink()
    with pytest.raises(FeatureCacheError, match=message) as err:
        _load(data)
    assert str(_merged(data)) in str(err.value)  # and says which folder to delete


def test_fast_checks_trust_size_and_mtime_and_full_checks_hash(data: Path) -> None:
    """The documented fast path: a change that keeps size and mtime is found by ``verify="full"`` only."""
    _load(data)
    path = _merged(data) / "agent_history.npy"
    st = path.stat()
    _poke(path, 0.25)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert _load(data).num_scenes == 2 * SCENES
    with pytest.raises(FeatureCacheError, match="sha256 differs"):
        _load(data, verify="full")


def test_a_cache_of_the_older_layout_is_replaced(data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    want = _load(data).arrays
    merged = _merged(data)
    old = merged.parent / "all-2"
    shutil.copytree(merged, old)
    (old / CACHE_MANIFEST).unlink()
    (old / "complete").write_text("ok\n")
    shutil.rmtree(merged)
    got = _load(data).arrays
    assert "older cache format" in capsys.readouterr().err and not old.exists()
    for key, value in want.items():
        np.testing.assert_array_equal(got[key], value, err_msg=key)


def test_features_that_are_not_finite_are_never_cached(tmp_path: Path) -> None:
    root = tmp_path / "far"
    far = following_scene(np.random.default_rng(1), 4)
    xy = far.history_xy.copy()
    xy[1] += 5e6  # 100,000 position scales away: beyond float16
    fut = far.future_xy.copy()
    fut[1] += 5e6
    scene = replace(far, history_xy=xy, future_xy=fut)
    write_shard(root / shard_name(0), [scene, following_scene(np.random.default_rng(2), 4)])
    write_index(root, {"shards": [{"file": shard_name(0), "num_scenes": 2}]})
    with pytest.raises(FeatureCacheError, match=r"shard-00000.npz: feature agent_history is not finite"):
        _load(root)
    assert not list(root.glob("features-*/all-*"))


# ------------------------------------------------------------------------------------------ train


def _cfg(**train_kw: Any) -> Any:
    return tiny_config(**({"steps": 4, "checkpoint_every": 2, "log_every": 1} | train_kw))


def _rows(run: Path) -> list[dict[str, Any]]:
    return [{k: v for k, v in json.loads(ln).items() if k != "time_s"}
            for ln in (run / METRICS_NAME).read_text().splitlines()]


def _same_weights(a: Path, b: Path) -> None:
    """The same checkpoint and the same exported model.pt (weights exactly, and the step)."""
    blobs = {name: [torch.load(run / name, weights_only=False) for run in (a, b)]
             for name in (CHECKPOINT_NAME, "model.pt")}
    assert blobs[CHECKPOINT_NAME][0]["step"] == blobs[CHECKPOINT_NAME][1]["step"]
    assert blobs["model.pt"][0]["meta"]["steps"] == blobs["model.pt"][1]["meta"]["steps"]
    for wa, wb in blobs.values():
        for k in wa["model"]:
            torch.testing.assert_close(wa["model"][k], wb["model"][k], rtol=0, atol=0)


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path, float]:
    """(data folder, a copy of it without feature cache, an uninterrupted run of `_cfg`, its duration [s])."""
    root = write_data(tmp_path_factory.mktemp("data") / "data")
    pristine = tmp_path_factory.mktemp("pristine") / "data"
    shutil.copytree(root, pristine)
    run = tmp_path_factory.mktemp("straight")
    t0 = time.perf_counter()
    train(root, run, _cfg(), progress=False)
    return root, pristine, run, time.perf_counter() - t0


def test_a_torn_last_metrics_line_is_dropped_on_resume(
    straight: tuple[Path, Path, Path, float], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, _, reference, _ = straight
    run = tmp_path / "run"
    train(data, run, _cfg(), progress=False, stop_at_step=2)
    with (run / METRICS_NAME).open("a") as fh:
        fh.write('{"step": 3, "samples": 24, "lo')  # killed inside the append
    train(data, run, _cfg(), resume=True, progress=False)
    assert "metrics.jsonl: line 3 is torn" in capsys.readouterr().err
    assert _rows(run) == _rows(reference)
    _same_weights(run, reference)


def test_evaluate_refuses_a_replaced_shard_in_one_line(
    straight: tuple[Path, Path, Path, float], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, pristine, run, _ = straight
    data = tmp_path / "data"
    shutil.copytree(pristine, data)
    shutil.copyfile(data / shard_name(1), data / shard_name(0))  # evaluate scored it with rc 0 before
    rc = main(["evaluate", "--data", str(data), "--model", str(run / "model.pt"), "--max-scenes", "6"])
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]  # after the progress bar's line
    assert rc == 2 and "Traceback" not in err and last.startswith("cbp-prio evaluate: error: "), err
    assert f"{data}: shard-00000.npz: sha256" in last


def test_resume_without_a_checkpoint_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["train", "--data", str(tmp_path / "never-read"), "--out", str(tmp_path / "run"), "--resume",
               "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err, err
    assert err.startswith("cbp-prio train: error: ") and "checkpoint.pt: no checkpoint to resume from" in err


def test_a_second_run_on_the_same_folder_refuses_naming_the_first(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    with held_lock(run, "cbp-prio train") as pid:
        with pytest.raises(FolderLockedError, match=rf"run: in use by pid {pid} \(cbp-prio train"):
            train(data, run, _cfg(steps=1), progress=False)
        assert not (run / CHECKPOINT_NAME).exists()
    train(data, run, _cfg(steps=1, checkpoint_every=1), progress=False)  # free again
    assert not (run / LOCK_NAME).exists()


_KILLED_RUN = """
import json, sys
from pathlib import Path
from cbp_prio.model.config import ExperimentConfig
from cbp_prio.model.train import train
data, run, cfg = sys.argv[1], Path(sys.argv[2]), ExperimentConfig.from_dict(json.loads(sys.argv[3]))
train(data, run, cfg, resume=(run / "checkpoint.pt").exists(), progress=False)
"""


def test_train_killed_at_a_random_point_resumes_identically(
    straight: tuple[Path, Path, Path, float], tmp_path: Path
) -> None:
    _, pristine, reference, seconds = straight
    data = tmp_path / "data"
    shutil.copytree(pristine, data)  # no feature cache yet: the kill may land in its build
    run = tmp_path / "killed"
    cfg = _cfg()
    kill_at_random_point(_KILLED_RUN, [str(data), str(run), json.dumps(cfg.to_dict())], run, seconds, seed=33,
                         log=tmp_path / "killed-run.log")  # in the feature build or the steps
    with folder_lock(run, "test"):  # the dead run's lock is free
        pass
    train(data, run, cfg, resume=(run / CHECKPOINT_NAME).exists(), progress=False)
    _same_weights(run, reference)
    assert _rows(run) == _rows(reference)
    assert not [p.name for p in run.iterdir() if p.name.startswith(".")]
