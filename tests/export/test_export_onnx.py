"""The ONNX export (torch side): manifest contract, parity, loud failure, checkpoint copy and safe loading."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnx")

from cbp_prio.features import ENCODER_INPUTS  # noqa: E402
from cbp_prio.runtime import (  # noqa: E402
    CHECKPOINT_FILE,
    ENCODER_FILE,
    MANIFEST_FILE,
    MODEL_FORMAT_VERSION,
    QUERY_HEAD_FILE,
    QUERY_HEAD_INPUTS,
    QUERY_HEAD_OUTPUTS,
)


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny untrained model (exported once per code version; read-only, shared with the other torch tests)."""
    from export.testing import cached_tiny_models

    return cached_tiny_models("early")


@pytest.fixture(scope="session")
def torch_model(tiny_models: Path):  # type: ignore[no-untyped-def]
    """The torch model the tiny graphs were exported from."""
    from cbp_prio.model.checkpoint import load_model

    model, _, _ = load_model(tiny_models / CHECKPOINT_FILE)
    return model


def test_manifest_contract(tiny_models: Path) -> None:
    from cbp_prio.manifest import read_manifest
    from export.testing import TINY_EVAL, TINY_MAX_AGENTS

    m = json.loads((tiny_models / MANIFEST_FILE).read_text())
    assert m["format_version"] == MODEL_FORMAT_VERSION == 2 and m["opset"] == 18
    assert m["model_version"] == "tiny-early"
    assert m["feature_config"]["max_agents"] == TINY_MAX_AGENTS
    assert {"dt_s", "history_steps", "future_steps", "position_scale_m", "velocity_scale_mps"} <= set(
        m["feature_config"]
    )
    assert not {"dt_s", "history_steps", "future_steps", "batch_size"} & set(m)  # format 2: stated once
    assert m["num_modes"] == 6 and m["hidden"] == 16
    assert m["evaluation"] == TINY_EVAL and m["training"]["note"].startswith("untrained test model")
    enc, qh = m["graphs"]["encoder"], m["graphs"]["query_head"]
    assert [i["name"] for i in enc["inputs"]] == list(ENCODER_INPUTS)
    assert [o["name"] for o in enc["outputs"]] == ["agent_emb"]
    assert [i["name"] for i in qh["inputs"]] == list(QUERY_HEAD_INPUTS)
    assert [o["name"] for o in qh["outputs"]] == list(QUERY_HEAD_OUTPUTS)
    shapes = {i["name"]: i["shape"] for i in enc["inputs"] + qh["inputs"] + qh["outputs"]}
    assert shapes["agent_history"] == [1, "A", 6, 13]
    assert shapes["lane_points"] == [1, "L", 16, 9]
    assert shapes["query_xy"] == [1, "Q", 40, 2] and shapes["predict_index"] == [1, "N"]
    assert shapes["means"] == [1, "Q", "N", 6, 40, 2]
    for g in (enc, qh):
        assert hashlib.sha256((tiny_models / g["file"]).read_bytes()).hexdigest() == g["sha256"]
    ckpt = (tiny_models / CHECKPOINT_FILE).read_bytes()
    assert hashlib.sha256(ckpt).hexdigest() == m["checkpoint"]["sha256"]
    assert {g["file"] for g in (enc, qh)} == {ENCODER_FILE, QUERY_HEAD_FILE}
    assert read_manifest(tiny_models).to_dict() == m  # typed round trip


def test_committed_tiny_model_is_reproducible(tiny_models: Path, tiny_model_dir: Path) -> None:
    """`python -m export.tiny_model` rebuilds the committed test model: same seed, same checkpoint bytes, and
    the export of the current code gives the committed graphs byte for byte (else regenerate them)."""
    import onnx

    fresh = json.loads((tiny_models / MANIFEST_FILE).read_text())
    committed = json.loads((tiny_model_dir / MANIFEST_FILE).read_text())
    assert fresh["checkpoint"]["sha256"] == committed["checkpoint"]["sha256"]
    for graph in ("encoder", "query_head"):
        assert fresh["graphs"][graph]["sha256"] == committed["graphs"][graph]["sha256"], graph
    assert fresh["graphs"]["encoder"]["inputs"] == committed["graphs"]["encoder"]["inputs"]
    assert not (tiny_model_dir / CHECKPOINT_FILE).exists()  # the committed copy has no checkpoint
    graph = onnx.load(str(tiny_models / QUERY_HEAD_FILE))
    assert not any(n.metadata_props for n in graph.graph.node)  # exporter debug metadata stripped


def test_query_blind_model_scores_zero(tmp_path_factory: pytest.TempPathFactory) -> None:
    """A model that ignores the query (fusion "none") has MI ~ 0 for every agent: the conditionals and
    the marginal they are compared with come from the same predicted set, so only the query differs."""
    import cbp_prio
    from cbp_prio.runtime import Predictor
    from cbp_prio.sources.synthetic import synthetic_scene
    from export.testing import cached_tiny_models

    blind = Predictor.load(cached_tiny_models("none"))
    scene = synthetic_scene(12, seed=15)
    sel = cbp_prio.select(scene, 3, predictor=blind)
    assert max(abs(v) for v in sel.scores.values()) < 1e-2
    kl, _ = cbp_prio.influence(scene, np.repeat(sel.marginals.means[:1, 0], 2, axis=0), predictor=blind)
    assert np.abs(kl).max() < 1e-2


# ---------------------------------------------------------------------- safe checkpoint loading
class _Exploit:
    """Unpickling this runs ``os.system`` (what a crafted ``model.pt`` does under weights_only=False)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        import os

        return os.system, (f"touch {self.marker}",)


def test_load_model_refuses_code_in_a_checkpoint(tmp_path: Path) -> None:
    import torch

    from cbp_prio.errors import ModelFileError
    from cbp_prio.model.checkpoint import load_model

    marker = tmp_path / "pwned"
    crafted = tmp_path / CHECKPOINT_FILE
    torch.save({"config": {}, "model": {}, "meta": _Exploit(marker)}, crafted)
    with pytest.raises(ModelFileError, match=r"model\.pt: not a weights-only checkpoint"):
        load_model(crafted)
    assert not marker.exists()


def test_load_model_checks_the_manifest_sha256(tiny_models: Path, tmp_path: Path) -> None:
    import shutil

    from cbp_prio.errors import ModelFileError
    from cbp_prio.model.checkpoint import load_model

    models = tmp_path / "models"
    shutil.copytree(tiny_models, models)
    model, config, _ = load_model(models)  # matches its manifest
    assert config.model.hidden == 16
    data = bytearray((models / CHECKPOINT_FILE).read_bytes())
    data[-100] ^= 0xFF
    (models / CHECKPOINT_FILE).write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match=r"checkpoint\.sha256 of .*manifest\.json"):
        load_model(models / CHECKPOINT_FILE)
    with pytest.raises(ModelFileError, match="the expected sha256"):
        load_model(tiny_models / CHECKPOINT_FILE, expected_sha256="0" * 64)


def test_shipped_checkpoint_matches_its_manifest() -> None:
    from cbp_prio.model.checkpoint import load_model
    from cbp_prio.runtime import default_models_dir

    shipped = default_models_dir()
    if not (shipped / CHECKPOINT_FILE).is_file():
        pytest.skip("the shipped checkpoint is only in the source tree")
    _, config, _ = load_model(shipped / CHECKPOINT_FILE)  # sha256 checked against the shipped manifest
    assert config.features.future_steps == 40


def test_onnx_matches_torch_on_all_cases(tiny_models: Path, torch_model, av2_scenario_dir: Path) -> None:  # type: ignore[no-untyped-def]
    from export.onnx_export import E2E_ERROR_FACTOR, MEANS_TOLERANCE_M, default_cases, verify_export

    cases = default_cases(torch_model.features, av2_scenario_dir, None)
    names = {c.name for c in cases}
    assert {
        "ego_only_no_lanes",
        "generated_no_lanes",
        "generated_200_agents",
        "generated_16_agents_64_queries",
        "av2_ego_modes",
    } <= names
    results = verify_export(torch_model, tiny_models, cases)
    by_name = {r.name: r for r in results}
    assert by_name["ego_only_no_lanes"].sizes == {"A": 1, "L": 0, "Q": 1, "N": 1}
    assert by_name["generated_200_agents"].sizes["A"] == 200
    assert by_name["generated_16_agents_64_queries"].sizes["Q"] == 64
    for r in results:
        assert r.diffs["means"] <= MEANS_TOLERANCE_M, r
        # end to end against float64: onnxruntime's float32 error, and torch's beside it
        assert 0.0 <= r.diffs["means_end_to_end"] < 1e-2 and r.diffs["means_float32_error_torch"] < 1e-2, r
        bar = max(MEANS_TOLERANCE_M, E2E_ERROR_FACTOR * r.diffs["means_float32_error_torch"])
        assert r.diffs["means_float32_error_onnxruntime"] <= bar, r


def test_verification_fails_loudly_on_mismatch(tiny_models: Path, torch_model) -> None:  # type: ignore[no-untyped-def]
    import copy

    import torch

    from export.onnx_export import ExportVerificationError, default_cases, verify_export

    other = copy.deepcopy(torch_model)
    with torch.no_grad():
        for p in other.decoder2.parameters():
            p.add_(0.05)
    cases = default_cases(other.features, None, None)[:2]
    with pytest.raises(ExportVerificationError, match=r"case ego_only_no_lanes .*means"):
        verify_export(other, tiny_models, cases)


def _reuse_exported_graphs(monkeypatch: pytest.MonkeyPatch, tiny_models: Path) -> None:
    """Make ``python -m export`` reuse the shared tiny model's graphs instead of tracing them again.

    The graph tracing itself runs once per test run in `export.testing.cached_tiny_models`; the command's
    tests check what it does around it (staging, checkpoint copy, verification, manifest).
    """
    import onnx

    import export.onnx_export as ox
    import export.select_graph as sg
    from cbp_prio.fast_select import METADATA_MODEL_VERSION, SELECT_FILE
    from export.testing import SelectGraphOptions, cached_tiny_models

    def reuse(module: object, inputs: dict[str, object], dynamic: object, output_names: object) -> onnx.ModelProto:
        return onnx.load(str(tiny_models / (ENCODER_FILE if "agent_history" in inputs else QUERY_HEAD_FILE)))

    def reuse_select(model: object, model_version: str, *args: object, **kwargs: object) -> onnx.ModelProto:
        proto = onnx.load(str(cached_tiny_models("early", SelectGraphOptions()) / SELECT_FILE))
        for entry in proto.metadata_props:
            if entry.key == METADATA_MODEL_VERSION:
                entry.value = model_version
        return proto

    monkeypatch.setattr(ox, "_export_one", reuse)
    monkeypatch.setattr(sg, "build_select_proto", reuse_select)


def test_export_command_copies_checkpoint_and_fails_with_nonzero_exit(
    tmp_path: Path, tiny_models: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import export.onnx_export as ox
    from export.__main__ import main

    _reuse_exported_graphs(monkeypatch, tiny_models)
    ckpt = tiny_models / CHECKPOINT_FILE
    out = tmp_path / "models"
    monkeypatch.chdir(tmp_path)  # without --out the export writes models/ of the working folder
    assert main(["--checkpoint", str(ckpt), "--no-verify", "--av2", str(tmp_path / "none")]) == 0
    assert (out / CHECKPOINT_FILE).read_bytes() == ckpt.read_bytes()
    assert json.loads((out / MANIFEST_FILE).read_text())["verification"]["cases"] == []

    def broken(*args: object, **kwargs: object) -> list[object]:
        raise ox.ExportVerificationError("case x: max |means onnxruntime - torch| = 1 m")

    monkeypatch.setattr(ox, "verify_export", broken)
    (out / MANIFEST_FILE).unlink()
    assert main(["--checkpoint", str(ckpt), "--out", str(out), "--av2", str(tmp_path / "none")]) == 1
    assert not (out / MANIFEST_FILE).exists()  # a failed verification never writes a manifest


def test_failed_export_leaves_the_models_folder_as_it_was(
    tmp_path: Path, tiny_models: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Everything is staged beside the folder and moved in only after the verification passed."""
    import export.onnx_export as ox
    from export.__main__ import main

    def broken(*args: object, **kwargs: object) -> list[object]:
        raise ox.ExportVerificationError("case x: max |means onnxruntime - torch| = 1 m")

    _reuse_exported_graphs(monkeypatch, tiny_models)
    out = tmp_path / "models"
    assert main(["--checkpoint", str(tiny_models / CHECKPOINT_FILE), "--out", str(out), "--no-verify",
                 "--av2", str(tmp_path / "none")]) == 0
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    assert MANIFEST_FILE in before and ENCODER_FILE in before
    other = tmp_path / "other.pt"
    other.write_bytes(before[CHECKPOINT_FILE])  # same weights in another file, exported under another version
    monkeypatch.setattr(ox, "verify_export", broken)
    assert main(["--checkpoint", str(other), "--out", str(out), "--av2", str(tmp_path / "none"),
                 "--model-version", "cbp-other"]) == 1
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["models", "other.pt"]  # no staging folder left


def test_padded_rows_stay_finite(tiny_models: Path) -> None:
    """Fully masked agent, lane and predicted rows give finite outputs (the null attention token)."""
    import onnxruntime as ort

    enc = ort.InferenceSession(str(tiny_models / ENCODER_FILE))
    qh = ort.InferenceSession(str(tiny_models / QUERY_HEAD_FILE))
    A, L = 3, 2
    feeds = {
        "agent_history": np.zeros((1, A, 6, 13), np.float32),
        "agent_history_valid": np.zeros((1, A, 6), np.float32),
        "agent_valid": np.array([[1.0, 0.0, 0.0]], np.float32),
        "agent_xy": np.zeros((1, A, 2), np.float32),
        "agent_heading": np.zeros((1, A), np.float32),
        "lane_points": np.zeros((1, L, 16, 9), np.float32),
        "lane_valid": np.zeros((1, L, 16), np.float32),
    }
    (emb,) = enc.run(None, feeds)
    assert np.isfinite(emb).all()
    out = qh.run(
        None,
        {
            "agent_emb": emb,
            "agent_xy": feeds["agent_xy"],
            "agent_heading": feeds["agent_heading"],
            "agent_speed": np.zeros((1, A), np.float32),
            "query_xy": np.zeros((1, 2, 40, 2), np.float32),
            "query_agent": np.array([[-1, 0]], np.int64),
            "predict_index": np.array([[0, 1, 2]], np.int64),
            "predict_valid": np.array([[0.0, 0.0, 0.0]], np.float32),
        },
    )
    assert all(np.isfinite(o).all() for o in out)
