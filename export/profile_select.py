"""Where the fused select graph's time goes: onnxruntime's own profiler, summed by operator type.

    python -m export.profile_select [--models DIR] [--agents 64 128] [--runs 50] [--json OUT]

For each A, the models folder's fused select graph (`cbp_select.onnx`) runs ``runs`` times
(`FusedSelect.run`) on one onnxruntime thread, with the deployment's session options
(`cbp_prio.fast_select.session_options`) plus ``enable_profiling``, on the synthetic scene that
`bench-select` times (`cbp_prio.bench.select.bench_scene`, budget 8); the kernel times of the
profile's node events are summed by operator type (MatMul, Add, ...). The printed table gives each
type's share of the kernel time and its milliseconds per run, and how much of the run's wall time the
kernels account for (the rest is the session's per-node scheduling). Shapes: A agents.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cbp_prio.bench.select import bench_scene
from cbp_prio.fast_select import FusedSelect, session_options
from cbp_prio.features import build_features, stack_features
from cbp_prio.manifest import read_manifest

BUDGET = 8
"""Candidates whose final marginal the profiled call predicts (the benchmark's budget)."""


def _session(graph: Path, profile_prefix: str | None) -> Any:
    """A one-thread session of the graph with the deployment's options, the profiler on when a prefix is given."""
    import onnxruntime as ort

    options = session_options(1)
    if profile_prefix is not None:
        options.enable_profiling = True
        options.profile_file_prefix = profile_prefix
    return ort.InferenceSession(str(graph), sess_options=options, providers=["CPUExecutionProvider"])


def profile_graph(graph: Path, inputs: Mapping[str, np.ndarray], slots: int, runs: int) -> dict[str, Any]:
    """Profile ``runs`` fused select calls of one graph (after 5 unprofiled warm-up calls on a second session).

    Args:
        graph: the fused select graph's ONNX file.
        inputs: the batched (B = 1) arrays of `cbp_prio.features.stack_features`.
        slots: candidates whose final marginal each call predicts (`FusedSelect.run`).
        runs: profiled calls.

    Returns:
        ``{"runs", "wall_ms_per_run", "kernel_ms_per_run", "nodes", "by_op_type": {type: {"ms_per_run",
        "share", "nodes"}}}``, types sorted by time (``share`` of the kernel time).

    Raises:
        ValueError: ``runs`` < 1.
    """
    if runs < 1:
        raise ValueError(f"runs: expected >= 1, got {runs}")
    warm = FusedSelect.from_session(_session(graph, None), where=str(graph))
    for _ in range(5):
        warm.run(inputs, slots)
    with tempfile.TemporaryDirectory() as tmp:
        session = _session(graph, os.path.join(tmp, "profile"))
        fused = FusedSelect.from_session(session, where=str(graph))
        fused.run(inputs, slots)  # the profiled session's own first call, not counted
        t0 = time.perf_counter()
        for _ in range(runs):
            fused.run(inputs, slots)
        wall_ms = (time.perf_counter() - t0) * 1e3 / runs
        events = json.loads(Path(session.end_profiling()).read_text())
    calls = [e for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"]
    counted_from = calls[1]["ts"] if len(calls) > 1 else 0  # skip the first (warm-up) run's events
    by_type: dict[str, list[float]] = {}
    per_run_nodes: set[str] = set()
    for e in events:
        if e.get("cat") != "Node" or not str(e.get("name", "")).endswith("_kernel_time") or e["ts"] < counted_from:
            continue
        op = str(e.get("args", {}).get("op_name", "?"))
        by_type.setdefault(op, []).append(float(e["dur"]) / 1e3)
        per_run_nodes.add(str(e["name"]))
    kernel_ms = sum(sum(v) for v in by_type.values()) / runs
    table = {
        op: {
            "ms_per_run": sum(v) / runs,
            "share": sum(v) / runs / kernel_ms if kernel_ms > 0 else float("nan"),
            "nodes": len(v) // runs,
        }
        for op, v in sorted(by_type.items(), key=lambda kv: -sum(kv[1]))
    }
    return {
        "runs": runs,
        "wall_ms_per_run": wall_ms,
        "kernel_ms_per_run": kernel_ms,
        "nodes": len(per_run_nodes),
        "by_op_type": table,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Profile the fused select graph at each A and print the op-type table (module docstring).

    Args:
        argv: arguments without the program name.

    Returns:
        0.
    """
    p = argparse.ArgumentParser(prog="python -m export.profile_select", description=__doc__.splitlines()[0])
    p.add_argument("--models", default="cbp_prio/shipped_model", help="models folder with the fused select graph")
    p.add_argument("--agents", type=int, nargs="+", default=[64, 128])
    p.add_argument("--runs", type=int, default=50, help="profiled calls per A")
    p.add_argument("--top", type=int, default=12, help="operator types printed per A")
    p.add_argument("--json", default=None, help="write the profiles here")
    args = p.parse_args(argv)
    root = Path(args.models)
    manifest = read_manifest(root)
    entry = manifest.extra_graphs.get("select")
    if entry is None:
        raise SystemExit(
            f"{root}: no fused select graph in the manifest (python -m export.select_graph --models {root})"
        )
    graph = root / str(entry["file"])
    load_before = os.getloadavg()
    out: dict[str, Any] = {"model_version": manifest.model_version, "cases": []}
    for num_agents in args.agents:
        inputs = stack_features([build_features(bench_scene(num_agents), manifest.feature_config)])
        slots = min(BUDGET, int(inputs["agent_xy"].shape[1]) - 1)
        prof = profile_graph(graph, inputs, slots, args.runs)
        prof["agents"] = num_agents
        out["cases"].append(prof)
        print(
            f"A = {num_agents}: {prof['wall_ms_per_run']:.2f} ms per run, kernels {prof['kernel_ms_per_run']:.2f} ms "
            f"({prof['nodes']} nodes)"
        )
        print("| op type | nodes | ms per run | share of kernel time |")
        print("|---|---|---|---|")
        for op, row in list(prof["by_op_type"].items())[: args.top]:
            print(f"| {op} | {row['nodes']} | {row['ms_per_run']:.3f} | {100 * row['share']:.1f} % |")
    out["machine"] = {"loadavg_before": list(load_before), "loadavg_after": list(os.getloadavg())}
    print(f"load average {out['machine']['loadavg_before']} -> {out['machine']['loadavg_after']}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
