"""`export.profile_select`: the fused select graph's kernel time by operator type (onnxruntime profiler)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("onnx")


def test_profile_sums_the_kernels_of_the_counted_runs_by_op_type(tmp_path: Path) -> None:
    """On a tiny model's fused graph: every op type appears with a whole number of nodes per run, the shares
    sum to 1, the kernels take part of the wall time, MatMul is among the types, and the CLI writes the JSON;
    zero runs are refused."""
    from export.profile_select import main, profile_graph
    from export.testing import SelectGraphOptions, cached_tiny_models

    models = cached_tiny_models("early", SelectGraphOptions())
    out = tmp_path / "profile.json"
    assert main(["--models", str(models), "--agents", "6", "12", "--runs", "3", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert [c["agents"] for c in res["cases"]] == [6, 12]
    for case in res["cases"]:
        table = case["by_op_type"]
        assert "MatMul" in table and all(row["nodes"] >= 1 for row in table.values())
        assert sum(row["share"] for row in table.values()) == pytest.approx(1.0, rel=1e-9)
        kernels = sum(row["ms_per_run"] for row in table.values())
        assert kernels == pytest.approx(case["kernel_ms_per_run"], rel=1e-9)
        assert 0.0 < case["kernel_ms_per_run"] < case["wall_ms_per_run"]
    assert res["machine"]["loadavg_before"]
    with pytest.raises(ValueError, match="runs"):
        profile_graph(models / "cbp_select.onnx", {}, 1, 0)
