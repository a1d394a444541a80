"""The typed manifest: parsing, format-1 upgrade, checks against graphs and runtime constants, path confinement.

Every refusal is a `ModelFileError` naming the manifest field. Torch-free.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cbp_prio.errors import ModelFileError
from cbp_prio.manifest import (
    ENCODER_FILE,
    MANIFEST_FILE,
    MODEL_FORMAT_VERSION,
    QUERY_HEAD_FILE,
    Manifest,
    read_manifest,
    upgrade_v1,
)
from cbp_prio.runtime import Predictor, default_models_dir

pytestmark = pytest.mark.runtime


@pytest.fixture
def models(tiny_model_dir: Path, tmp_path: Path) -> Path:
    """A writable copy of the tiny model."""
    return Path(shutil.copytree(tiny_model_dir, tmp_path / "models"))


def _edit(models: Path, change: Callable[[dict[str, Any]], None]) -> None:
    path = models / MANIFEST_FILE
    obj = json.loads(path.read_text())
    change(obj)
    path.write_text(json.dumps(obj))


def _set(*keys: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def change(obj: dict[str, Any]) -> None:
        for k in keys[:-1]:
            obj = obj[k]
        obj[keys[-1]] = value

    return change


def _shape(graph: str, kind: str, name: str, axis: int, value: Any) -> Callable[[dict[str, Any]], None]:
    def change(obj: dict[str, Any]) -> None:
        spec = next(t for t in obj["graphs"][graph][kind] if t["name"] == name)
        spec["shape"][axis] = value

    return change


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (_set("feature_config", "dt_s", value=0.1), r"feature_config\.dt_s = 0\.1 s, the runtime works at 0\.2 s"),
        (_set("num_modes", value=3), r"num_modes = 3"),
        (_set("feature_config", "history_steps", value=5), r"feature_config\.history_steps = 5"),
        (_set("feature_config", "future_steps", value=30), r"feature_config\.future_steps = 30"),
        (_set("feature_config", "lane_points", value=8), r"lane_points .*set by feature_config\.lane_points"),
        (_set("hidden", value=32), r"agent_emb .*set by hidden"),
        (_set("num_modes", value=8), r"logits .*set by num_modes"),
        (_shape("query_head", "outputs", "means", 4, 30), r"graphs\.query_head\.outputs means"),
        (_shape("encoder", "inputs", "agent_xy", 1, 5), r"graphs\.encoder\.inputs agent_xy"),
        (_set("feature_config", "dt_s", value="0.2"), r"feature_config\.dt_s must be a finite number"),
        (_set("feature_config", "warp", value=1), r"feature_config\.warp is not a FeatureConfig field"),
        (_set("graphs", "encoder", "sha256", value="xyz"), r"graphs\.encoder\.sha256 must be 64"),
        (_set("num_modes", value=True), r"num_modes must be an integer"),
        (_set("model_version", value=""), r"model_version must be a non-empty string"),
        (_set("format_version", value=99), r"format_version 99"),
        (lambda obj: obj.pop("hidden"), r"hidden is missing"),
        (lambda obj: obj["graphs"]["query_head"]["inputs"].pop(), r"graphs\.query_head\.inputs names"),
    ],
    ids=[
        "dt_0.1",
        "3_modes",
        "history_5",
        "future_30",
        "lane_points_vs_graph",
        "hidden_vs_graph",
        "modes_vs_graph",
        "output_shape",
        "fixed_dynamic_axis",
        "dt_string",
        "unknown_feature",
        "bad_sha",
        "bool_int",
        "empty_version",
        "unknown_format",
        "missing_field",
        "missing_input",
    ],
)
def test_bad_manifest_is_refused_naming_the_field(
    models: Path, change: Callable[[dict[str, Any]], None], message: str
) -> None:
    _edit(models, change)
    with pytest.raises(ModelFileError, match=message) as err:
        Predictor.load(models, warm_up=False)
    assert MANIFEST_FILE in str(err.value)


@pytest.mark.parametrize("name", ["../outside_encoder.onnx", "/tmp/outside_encoder.onnx", "sub/cbp_encoder.onnx", ".."])
def test_graph_paths_stay_inside_the_models_folder(models: Path, name: str) -> None:
    outside = models.parent / "outside_encoder.onnx"
    shutil.copy(models / ENCODER_FILE, outside)  # a real, hash-matching graph outside the folder
    _edit(models, _set("graphs", "encoder", "file", value=name))
    with pytest.raises(ModelFileError, match=r"graphs\.encoder\.file = .* must be a file name inside"):
        Predictor.load(models, warm_up=False)


def test_graph_whose_metadata_differs_from_the_manifest_is_refused(models: Path) -> None:
    """Swap the graphs but keep hashes matching: the sessions' own input names give it away."""
    (models / "swapped.onnx").write_bytes((models / QUERY_HEAD_FILE).read_bytes())

    def swap(obj: dict[str, Any]) -> None:
        obj["graphs"]["encoder"]["file"] = "swapped.onnx"
        obj["graphs"]["encoder"]["sha256"] = obj["graphs"]["query_head"]["sha256"]

    _edit(models, swap)
    with pytest.raises(ModelFileError, match=r"swapped\.onnx: graph inputs .* differ from .*graphs\.encoder\.inputs"):
        Predictor.load(models, warm_up=False)


def test_round_trip_and_format_1_upgrade(tiny_model_dir: Path) -> None:
    m = read_manifest(tiny_model_dir)
    assert m.format_version == MODEL_FORMAT_VERSION == 2
    assert Manifest.from_dict(m.to_dict()) == m
    v1 = m.to_dict()
    fc = v1["feature_config"]
    v1.update(format_version=1, batch_size=1, dt_s=fc["dt_s"], history_steps=fc["history_steps"])
    v1["future_steps"] = fc["future_steps"]
    assert Manifest.from_dict(v1) == m
    with pytest.raises(ModelFileError, match=r"dt_s = 0\.1 disagrees with feature_config\.dt_s = 0\.2"):
        upgrade_v1(dict(v1, dt_s=0.1))
    with pytest.raises(ModelFileError, match="batch_size"):
        upgrade_v1(dict(v1, batch_size=4))


def test_extra_graph_entries_are_kept(tiny_model_dir: Path) -> None:
    obj = read_manifest(tiny_model_dir).to_dict()
    obj["graphs"]["select"] = {"file": "cbp_select.onnx", "sha256": "0" * 64, "top_modes": 6}
    m = Manifest.from_dict(obj)
    assert m.extra_graphs["select"]["top_modes"] == 6
    assert m.to_dict()["graphs"]["select"] == obj["graphs"]["select"]


def test_unreadable_manifest_names_the_file(models: Path) -> None:
    (models / MANIFEST_FILE).write_text('{"format_version": 2, ')
    with pytest.raises(ModelFileError, match=r"manifest\.json: not a readable JSON file"):
        read_manifest(models)
    (models / MANIFEST_FILE).write_text("[1, 2]")
    with pytest.raises(ModelFileError, match="must be a JSON object"):
        read_manifest(models)


def test_shipped_manifest_is_format_2_and_consistent() -> None:
    m = read_manifest(default_models_dir())
    assert m.format_version == 2 and m.num_modes == 6 and m.feature_config.dt_s == 0.2
    assert m.checkpoint is not None and m.evaluation is not None
    Predictor.load(default_models_dir(), warm_up=False)  # graphs hash-match and agree with the manifest
