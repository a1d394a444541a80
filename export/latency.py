"""Query-head latency of two checkpoints side by side (onnxruntime, one thread): ``python -m export.latency``.

Each checkpoint is exported with `export.onnx_export.export_model` (no verification) into a
temporary folder; the two query-head graphs then run on the same random inputs of the deployment
size (Q = 7 queries: the marginal and the top-6 ego modes; N = 63 predicted agents; A = 64),
interleaved call by call so that machine load affects both alike. A models folder that already
holds ``cbp_query_head.onnx`` (e.g. the shipped model) is timed as it is, not re-exported. The ratio new / old is the
figure to read; absolute times depend on the load (printed with them).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def _feeds(hidden: int, agents: int, queries: int, predicted: int, future_steps: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    q_agent = np.full((1, queries), 0, np.int64)
    q_agent[0, 0] = -1
    return {
        "agent_emb": rng.normal(size=(1, agents, hidden)).astype(np.float32),
        "agent_xy": rng.uniform(-60, 60, (1, agents, 2)).astype(np.float32),
        "agent_heading": rng.uniform(-np.pi, np.pi, (1, agents)).astype(np.float32),
        "agent_speed": rng.uniform(0, 15, (1, agents)).astype(np.float32),
        "query_xy": rng.normal(0, 20, (1, queries, future_steps, 2)).astype(np.float32),
        "query_agent": q_agent,
        "predict_index": np.arange(1, predicted + 1, dtype=np.int64)[None],
        "predict_valid": np.ones((1, predicted), np.float32),
    }


def compare(
    old: str | Path, new: str | Path, queries: int = 7, predicted: int = 63, repeats: int = 200
) -> dict[str, Any]:
    """Median query-head latency of two checkpoints, measured interleaved.

    Args:
        old: the reference ``model.pt``, or a models folder (its own graph is used when present).
        new: the candidate.
        queries: Q.
        predicted: N (A = N + 1 agents).
        repeats: timed calls per graph (after 10 warm-up calls).

    Returns:
        ``{"old_ms", "new_ms", "ratio", "loadavg", "Q", "N"}`` (medians in milliseconds).
    """
    import onnxruntime as ort

    from cbp_prio.model.checkpoint import load_model
    from export.onnx_export import export_model

    sessions = []
    feeds = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, ckpt in enumerate((old, new)):
            _, config, _ = load_model(ckpt)
            out = Path(ckpt) if Path(ckpt).is_dir() else Path(ckpt).parent
            if not (Path(ckpt).is_dir() and (out / "cbp_query_head.onnx").exists()):
                out = Path(tmp) / str(i)
                export_model(ckpt, out, verify=False)
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1
            opts.inter_op_num_threads = 1
            sessions.append(ort.InferenceSession(str(out / "cbp_query_head.onnx"), opts))
            feeds.append(_feeds(config.model.hidden, predicted + 1, queries, predicted, config.features.future_steps))
    times: list[list[float]] = [[], []]
    for r in range(repeats + 10):
        for i in (0, 1):
            t0 = time.perf_counter()
            sessions[i].run(None, feeds[i])
            if r >= 10:
                times[i].append(time.perf_counter() - t0)
    old_ms, new_ms = (1e3 * float(np.median(t)) for t in times)
    return {
        "old_ms": old_ms,
        "new_ms": new_ms,
        "ratio": new_ms / old_ms,
        "loadavg": Path("/proc/loadavg").read_text().split()[:3],
        "Q": queries,
        "N": predicted,
    }


def main() -> None:
    """Command line: ``--old MODEL --new MODEL [--repeats R]``; prints the JSON of `compare`."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--old", required=True)
    p.add_argument("--new", required=True)
    p.add_argument("--repeats", type=int, default=200)
    args = p.parse_args()
    print(json.dumps(compare(args.old, args.new, repeats=args.repeats), indent=2))


if __name__ == "__main__":
    main()
