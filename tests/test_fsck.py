"""`cbp-prio fsck DIR`, and the model-folder refusals it reports (the runtime's own checks).

Model-folder reproducers: a manifest whose ``feature_config`` differs from the runtime's features
(position and velocity scales, lane radius and segment length, lane cap, an agent cap above the
runtime's) was accepted and changed ``select``'s output; a ``cbp_select.onnx`` symlink to a graph
outside the folder was accepted (the encoder's was refused). Each is now refused by
`Predictor.load` naming the field or file, and listed by ``fsck`` with exit code 1.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbp_prio.cli import main
from cbp_prio.config import FeatureConfig
from cbp_prio.errors import ModelFileError
from cbp_prio.fast_select import SELECT_FILE, FusedSelect
from cbp_prio.io_utils import folder_lock
from cbp_prio.manifest import ENCODER_FILE, MANIFEST_FILE
from cbp_prio.runtime import Predictor, default_models_dir
from cbp_prio.sources.shards import shard_name, write_shard
from tests.sources.test_counterfactual_integrity import write_cf_folder
from tests.sources.test_data_integrity import _edit_index, write_folder
from tests.sources.test_shards import _scene


def fsck(folder: Path, capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, list[str]]:
    rc = main(["fsck", str(folder), *args])
    return rc, capsys.readouterr().out.splitlines()


# ------------------------------------------------------------------------------------------ data folders


def test_a_clean_data_folder_passes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = fsck(write_folder(tmp_path / "data"), capsys)
    assert rc == 0 and out == [f"fsck: {tmp_path / 'data'} (data folder): 0 error(s), 0 warning(s)"]


def test_every_problem_of_a_data_folder_is_listed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_folder(tmp_path / "data")
    shutil.copyfile(root / shard_name(1), root / shard_name(0))  # content
    _edit_index(root, lambda index: index["shards"][2].update(num_scenes=2, agents_per_scene=[2, 3]))  # a count
    index = json.loads((root / "index.json").read_text())
    index["summary"]["num_scenes"] = 8
    (root / "index.json").write_text(json.dumps(index))
    rc, out = fsck(root, capsys)
    assert rc == 1
    errors = [ln for ln in out if ln.startswith("error: ")]
    assert len(errors) == 2, out
    assert "shard-00000.npz: sha256" in errors[0] and "shard-00002.npz: holds 3 scenes" in errors[1]
    assert out[-1].endswith("2 error(s), 0 warning(s)")


def test_what_a_reader_does_not_refuse_is_a_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_folder(tmp_path / "data")
    _edit_index(root, lambda index: index.update(complete=False))
    _edit_index(root, lambda index: index["shards"][1].pop("sha256"))
    (root / ".tmp-abc.npz").write_bytes(b"x")
    (root / "_networks").mkdir()
    (root / "_networks" / ".build-xyz").mkdir()
    write_shard(root / shard_name(7), [_scene(1)])
    rc, out = fsck(root, capsys)
    assert rc == 0, out
    text = "\n".join(out)
    for expected in ("incomplete", "shard-00001.npz: no sha256", ".tmp-abc.npz: left by an interrupted run",
                     ".build-xyz: left by an interrupted run", "shard-00007.npz: not listed in index.json"):
        assert expected in text, (expected, text)
    assert out[-1].endswith("0 error(s), 5 warning(s)")


def test_a_folder_in_use_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_folder(tmp_path / "data")
    with folder_lock(root, "cbp-prio generate"):
        rc, out = fsck(root, capsys)
    assert rc == 0 and f"in use by pid {os.getpid()} (cbp-prio generate" in out[0]


def test_a_counterfactual_folder_is_checked_file_by_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_cf_folder(tmp_path / "cf")
    assert fsck(root, capsys)[0] == 0
    shutil.copyfile(root / "cf-00001.npz", root / "cf-00000.npz")
    rc, out = fsck(root, capsys)
    assert rc == 1 and "cf-00000.npz: sha256" in out[0]


def test_feature_caches_are_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cbp_prio.model.data import FeatureArrays

    root = write_folder(tmp_path / "data")
    FeatureArrays.load(root, FeatureConfig(), workers=1, progress=False)
    assert fsck(root, capsys)[0] == 0
    (merged,) = root.glob("features-*/all-*")
    arr = np.load(merged / "lane_points.npy", mmap_mode="r+")
    arr.reshape(-1)[:3] = np.inf
    arr.flush()
    del arr
    rc, out = fsck(root, capsys)
    assert rc == 1 and "lane_points.npy: sha256 differs" in out[0] and "3 of its values are not finite" in out[0]
    _edit_index(root, lambda index: index["shards"][0].update(sha256="0" * 64))
    rc, out = fsck(root, capsys)  # the cache is stale now (its key names other shards): a warning; the shard errs
    assert rc == 1 and any("the next train rebuilds it" in ln for ln in out)


def test_a_folder_of_neither_kind_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fsck", str(tmp_path)]) == 2
    assert "neither index.json" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ model folders


@pytest.fixture
def models(tmp_path: Path) -> Path:
    """A copy of the shipped model's graphs and manifest (it has the fused select graph)."""
    out = tmp_path / "models"
    out.mkdir()
    for path in default_models_dir().iterdir():  # every file the manifest lists (not the checkpoint)
        if path.is_file() and path.suffix in (".onnx", ".json"):
            shutil.copyfile(path, out / path.name)
    return out


def _feature(models: Path, field: str, value: Any) -> None:
    manifest = json.loads((models / MANIFEST_FILE).read_text())
    manifest["feature_config"][field] = value
    (models / MANIFEST_FILE).write_text(json.dumps(manifest))


FEATURE_CASES = {
    "position_scale_m": 25.0,
    "velocity_scale_mps": 30.0,
    "lane_radius_m": 40.0,
    "lane_segment_m": 10.0,
    "max_lanes": 16,
    "max_agents": FeatureConfig().max_agents + 1,
}


@pytest.mark.parametrize("field", list(FEATURE_CASES), ids=list(FEATURE_CASES))
def test_a_feature_config_other_than_the_runtimes_is_refused(
    models: Path, field: str, capsys: pytest.CaptureFixture[str]
) -> None:
    _feature(models, field, FEATURE_CASES[field])
    with pytest.raises(ModelFileError, match=rf"manifest.json: feature_config\.{field} = "):
        Predictor.load(models, warm_up=False)
    rc, out = fsck(models, capsys)
    assert rc == 1 and f"feature_config.{field}" in out[0]


def test_a_lower_agent_cap_is_the_deployments_choice(models: Path) -> None:
    _feature(models, "max_agents", 24)
    assert Predictor.load(models, warm_up=False).feature_config.max_agents == 24


@pytest.mark.parametrize("graph", [SELECT_FILE, ENCODER_FILE])
def test_a_graph_symlinked_from_outside_the_folder_is_refused(
    models: Path, graph: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    outside = tmp_path / "elsewhere" / graph
    outside.parent.mkdir()
    shutil.move(models / graph, outside)  # the same bytes: its sha256 still matches the manifest
    (models / graph).symlink_to(outside)
    with pytest.raises(ModelFileError, match="inside the models folder"):
        Predictor.load(models, warm_up=False)
    if graph == SELECT_FILE:
        with pytest.raises(ModelFileError, match="inside the models folder"):
            FusedSelect.load(models)
    rc, out = fsck(models, capsys)
    assert rc == 1 and "not a file inside the folder" in out[0]


def test_a_symlink_inside_the_folder_is_a_file_of_the_folder(models: Path, capsys: pytest.CaptureFixture[str]) -> None:
    shutil.move(models / SELECT_FILE, models / "select-v1.onnx")
    (models / SELECT_FILE).symlink_to("select-v1.onnx")
    assert Predictor.load(models, warm_up=False).fused is not None
    assert fsck(models, capsys)[0] == 0


def test_a_clean_model_folder_passes_and_a_damaged_graph_is_named(
    models: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, out = fsck(models, capsys)
    assert rc == 0 and out[-1].endswith("(model folder): 0 error(s), 1 warning(s)")  # model.pt is not copied
    assert "model.pt: missing (checkpoint.file)" in out[0]
    data = bytearray((models / SELECT_FILE).read_bytes())
    data[-1] ^= 1
    (models / SELECT_FILE).write_bytes(bytes(data))
    rc, out = fsck(models, capsys)
    assert rc == 1 and any(f"{SELECT_FILE}: sha256 differs from graphs.select.sha256" in ln for ln in out)
