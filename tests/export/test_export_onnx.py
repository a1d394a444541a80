"""The ONNX export: manifest contract, onnxruntime-vs-torch parity, loud failure, checkpoint copy."""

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
    """A tiny untrained model exported once per session (shared with the runtime tests)."""
    from export.testing import tiny_models_dir

    return tiny_models_dir(tmp_path_factory.getbasetemp() / "cbp_tiny_model")


@pytest.fixture(scope="session")
def torch_model(tiny_models: Path):  # type: ignore[no-untyped-def]
    """The torch model the tiny graphs were exported from."""
    from cbp_prio.model.train import load_model

    model, _, _ = load_model(tiny_models / CHECKPOINT_FILE)
    return model


def test_manifest_contract(tiny_models: Path) -> None:
    from export.testing import TINY_EVAL, TINY_MAX_AGENTS

    m = json.loads((tiny_models / MANIFEST_FILE).read_text())
    assert m["format_version"] == MODEL_FORMAT_VERSION and m["opset"] == 18
    assert m["model_version"].startswith("cbp-")
    assert m["feature_config"]["max_agents"] == TINY_MAX_AGENTS
    assert {"dt_s", "history_steps", "future_steps", "position_scale_m", "velocity_scale_mps"} <= set(
        m["feature_config"]
    )
    assert m["num_modes"] == 6 and m["hidden"] == 32
    assert m["evaluation"] == TINY_EVAL and m["training"]["note"] == "untrained test model"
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


def test_onnx_matches_torch_on_all_cases(tiny_models: Path, torch_model, av2_scenario_dir: Path) -> None:  # type: ignore[no-untyped-def]
    from export.onnx_export import MEANS_TOLERANCE_M, default_cases, verify_export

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


def test_export_command_copies_checkpoint_and_fails_with_nonzero_exit(
    tmp_path: Path, tiny_models: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import onnx

    import export.onnx_export as ox
    from export.__main__ import main

    def reuse(module: object, inputs: dict[str, object], dynamic: object, output_names: object) -> onnx.ModelProto:
        return onnx.load(str(tiny_models / (ENCODER_FILE if "agent_history" in inputs else QUERY_HEAD_FILE)))

    monkeypatch.setattr(ox, "_export_one", reuse)  # the real export runs in the session fixture
    ckpt = tiny_models.parent / "ckpt" / CHECKPOINT_FILE
    out = tmp_path / "models"
    assert main(["--checkpoint", str(ckpt), "--out", str(out), "--no-verify", "--av2", str(tmp_path / "none")]) == 0
    assert (out / CHECKPOINT_FILE).read_bytes() == ckpt.read_bytes()
    assert json.loads((out / MANIFEST_FILE).read_text())["verification"]["cases"] == []

    def broken(*args: object, **kwargs: object) -> list[object]:
        raise ox.ExportVerificationError("case x: max |means onnxruntime - torch| = 1 m")

    monkeypatch.setattr(ox, "verify_export", broken)
    (out / MANIFEST_FILE).unlink()
    assert main(["--checkpoint", str(ckpt), "--out", str(out), "--av2", str(tmp_path / "none")]) == 1
    assert not (out / MANIFEST_FILE).exists()  # a failed verification never writes a manifest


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
