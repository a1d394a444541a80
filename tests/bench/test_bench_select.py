"""``cbp-prio bench-select``: the onnxruntime vs torch-eager benchmark and its torch fence."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import cbp_prio
from cbp_prio.bench.select import bench_memory, bench_plans, bench_select
from cbp_prio.runtime import Predictor
from cbp_prio.sources.synthetic import synthetic_scene

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def tiny_models() -> Path:
    """A tiny untrained model with its checkpoint (the shared read-only export)."""
    from export.testing import cached_tiny_models

    return cached_tiny_models("early")


def test_bench_select_onnxruntime_vs_torch_eager(tiny_models: Path) -> None:
    pytest.importorskip("torch")
    from export.torch_eager import TORCH_VERSION_TAG, torch_predictor

    pred = Predictor.load(tiny_models)
    torch_pred = torch_predictor(tiny_models / "model.pt", pred)
    assert torch_pred.model_version == pred.model_version + TORCH_VERSION_TAG
    rows = bench_select({"onnxruntime": pred, "torch": torch_pred}, [6], [2], repeats=2, warmup=1)
    assert rows[0]["onnxruntime_p50_ms"] > 0 and rows[0]["torch_p50_ms"] > 0
    assert set(rows[0]["onnxruntime_stages_ms"]) >= {"encode", "ego_marginal", "conditionals", "mi", "final"}
    assert rows[0]["torch_model_p50_ms"] > 0
    plans = bench_plans(pred, 4, repeats=2, num_agents=6, budget=2)
    assert plans["cached_ratio"] > 0 and plans["fresh_ratio"] > 0
    # same weights: torch eager and onnxruntime pick the same agents
    scene = synthetic_scene(16, seed=9)
    a = cbp_prio.select(scene, 5, predictor=pred)
    b = cbp_prio.select(scene, 5, predictor=torch_pred)
    assert a.selected_ids.tolist() == b.selected_ids.tolist()
    np.testing.assert_allclose(a.marginals.means, b.marginals.means, atol=1e-4)


def test_bench_memory_counts_calls(tiny_models: Path) -> None:
    m = bench_memory(Predictor.load(tiny_models), 100, num_agents=6, budget=2)
    assert m["calls"] == 100 and m["rss_100_mb"] > 0 and m["rss_end_mb"] > 0


def test_bench_select_no_torch_never_imports_torch(tiny_models: Path, tmp_path: Path) -> None:
    doc_path = tmp_path / "bench.json"
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["torch"] = None
        from cbp_prio.cli import main
        rc = main(["bench-select", "--models", {str(tiny_models)!r}, "--no-torch", "--agents", "6",
                   "--budgets", "2", "--repeats", "2", "--plans", "2", "--json", {str(doc_path)!r}])
        assert rc == 0
        assert not any(m.startswith(("cbp_prio.model", "export")) for m in sys.modules), "torch side imported"
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "| A | budget | onnxruntime p50 ms" in out.stdout
    assert "load average" in out.stdout
    # every timing carries the machine and its load before and after
    machine = json.loads(doc_path.read_text())["machine"]
    assert machine["logical_cpus"] >= 1 and machine["cpu"]
    assert len(machine["loadavg_before"]) == 3 and len(machine["loadavg_after"]) == 3


def _run_bench(models: Path, cwd: Path, *extra: str, hide_torch: bool = False) -> subprocess.CompletedProcess[str]:
    """``cbp-prio bench-select`` on ``models`` in a fresh interpreter started in ``cwd`` (on its ``sys.path``,
    as for ``python -m`` from a checkout's root; elsewhere ``export`` is not importable, as from an install)."""
    code = textwrap.dedent(
        f"""
        import sys
        {'sys.modules["torch"] = None' if hide_torch else ''}
        from cbp_prio.cli import main
        raise SystemExit(main(["bench-select", "--models", {str(models)!r}, "--agents", "6", "--budgets", "2",
                               "--repeats", "1", "--plans", "2", *{list(extra)!r}]))
        """
    )
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_bench_select_from_an_install_runs_onnxruntime_only_and_says_so(tiny_models: Path, tmp_path: Path) -> None:
    """Outside the checkout (no ``export`` to import) the default adapter is skipped with a note."""
    out = _run_bench(tiny_models, tmp_path)
    assert out.returncode == 0, out.stderr
    assert "torch-eager columns skipped" in out.stderr and "export.torch_eager" in out.stderr
    assert "| A | budget | onnxruntime p50 ms | onnxruntime p99 ms |" in out.stdout and "torch p50" not in out.stdout


def test_bench_select_from_a_checkout_runs_both(tiny_models: Path) -> None:
    pytest.importorskip("torch")
    out = _run_bench(tiny_models, REPO_ROOT)
    assert out.returncode == 0, out.stderr
    assert "skipped" not in out.stderr and "| torch p50 ms |" in out.stdout


def test_a_named_torch_adapter_that_cannot_run_is_an_error(tiny_models: Path) -> None:
    out = _run_bench(tiny_models, REPO_ROOT, "--torch-adapter", "export.torch_eager", hide_torch=True)
    assert out.returncode != 0 and "--torch-adapter export.torch_eager" in out.stderr
    default = _run_bench(tiny_models, REPO_ROOT, hide_torch=True)  # the default adapter: skipped, not an error
    assert default.returncode == 0 and "torch-eager columns skipped" in default.stderr
