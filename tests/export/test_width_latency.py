"""`export.width_latency`: random-weight exports at other widths, timed beside the trained folder."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("onnx")


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny untrained model with its checkpoint, exported once for this module."""
    from export.testing import tiny_models_dir

    return tiny_models_dir(tmp_path_factory.mktemp("width_latency") / "tiny")


def test_widths_are_built_exported_and_timed(tiny_models: Path) -> None:
    from cbp_prio.model.checkpoint import load_model
    from export.width_latency import width_latency

    _, config, _ = load_model(tiny_models)
    own, narrow = config.model.hidden, config.model.hidden // 2
    res = width_latency(tiny_models, [own, narrow], agents=[6], budget=2, repeats=3, warmup=1)
    assert set(res["parameters"]) == {"trained", f"random_h{own}", f"random_h{narrow}"}
    # the control has the trained architecture exactly; the narrower one is smaller
    assert res["parameters"][f"random_h{own}"] == res["parameters"]["trained"]
    assert res["parameters"][f"random_h{narrow}"] < res["parameters"]["trained"]
    for name, t in res["cases"]["6"].items():
        assert 0.0 < t["p50_ms"] <= t["p99_ms"], name
    assert res["hidden"] == own and res["repeats"] == 3


def test_bad_widths_are_refused(tiny_models: Path) -> None:
    from cbp_prio.model.checkpoint import load_model
    from export.width_latency import width_latency

    _, config, _ = load_model(tiny_models)
    with pytest.raises(ValueError, match="attention heads"):
        width_latency(tiny_models, [config.model.heads + 1], agents=[6], repeats=1)
    with pytest.raises(ValueError, match="widths"):
        width_latency(tiny_models, [], agents=[6], repeats=1)
    with pytest.raises(ValueError, match="repeats"):
        width_latency(tiny_models, [config.model.hidden], agents=[6], repeats=0)
