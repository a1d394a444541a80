"""``python -m export.select_flops``: the arithmetic floor of the fused select graph on this CPU.

Counts the matrix-product FLOPs of one fused `select` call (`export.select_graph.SelectGraph`, the
computation of ``cbp_select.onnx``, budget 8) per module with torch's ``FlopCounterMode`` on a synthetic
scene of each size, and measures this machine's single-thread float32 matrix-product rate at square
products (256^3, 512^3) and at the query head's most common product (the decoders' output layer over the
conditional rows, (6 (A - 1), 2D) @ (2D, out)). FLOPs / the best of those rates is a lower bound of the
time of the graph's products alone, whatever the runtime; element-wise work comes on top.
Run it alone (it times products; ``taskset -c 1`` pins it); the load average before and after is printed.

Needs torch (the ``train`` extra).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

GROUPS: tuple[tuple[str, str], ...] = (
    ("encoder", "model.lane_encoder model.lane_pos model.history_in model.lstm model.agent_in model.agent_lane "
     "model.agent_agent"),
    ("query encoder + fusion", "model.query_encoder model.fuse"),
    ("decoders (first + refined)", "model.decoder1 model.decoder2"),
    ("GNN refinement", "model.traj_summary model.edge_bias model.edge_value model.gnn_attn model.gnn_ff"),
)
"""Module-name prefixes (inside `SelectGraph`) of the reported groups; the rest is "other": products outside
these modules' ``forward`` (the query encoder's first layer, applied as a functional linear; the polynomial
bases; the GNN's edge aggregation; the closed-form MI's per-candidate products)."""


def matmul_gflops(m: int, k: int, n: int, seconds: float = 1.0) -> float:
    """Single-thread float32 rate of an (m, k) @ (k, n) product [GFLOP/s], median over ~``seconds``.

    Args:
        m, k, n: the product's shape.
        seconds: measuring time (after a warm-up of 5 products).

    Returns:
        2 m k n / median time / 1e9.
    """
    import torch

    a, b = torch.randn(m, k), torch.randn(k, n)
    out = torch.empty(m, n)
    for _ in range(5):
        torch.matmul(a, b, out=out)
    times: list[float] = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(times) < 20:
        t0 = time.perf_counter()
        torch.matmul(a, b, out=out)
        times.append(time.perf_counter() - t0)
    times.sort()
    return 2.0 * m * k * n / times[len(times) // 2] / 1e9


def select_flops(models: str | Path, agents: Sequence[int] = (64, 128), budget: int = 8) -> dict[str, Any]:
    """Matrix-product FLOPs of one fused select call per module group, and the rate-bound floor.

    Args:
        models: a folder with ``model.pt`` (or the checkpoint itself).
        agents: scene sizes A (synthetic scenes, `cbp_prio.sources.synthetic.synthetic_scene`).
        budget: ``select`` budget S (the final marginal's rows).

    Returns:
        ``{"model", "hidden", "threads", "gflops": {"256^3", "512^3"}, "loadavg_before", "loadavg_after",
        "cases": {A: {"mflop": {group: MFLOP, ..., "total"}, "decoder_shape", "gflops_decoder_shape",
        "floor_ms"}}}``; ``floor_ms`` is the total at the best rate measured (square or decoder-shaped).
    """
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from cbp_prio.bench.select import load_average
    from cbp_prio.features import ENCODER_INPUTS, build_features, stack_features
    from cbp_prio.model.checkpoint import load_model
    from cbp_prio.sources.synthetic import synthetic_scene
    from export.select_graph import SelectGraph

    torch.set_num_threads(1)
    path = Path(models)
    model, config, _ = load_model(path / "model.pt" if path.is_dir() else path)
    graph = SelectGraph(model).eval()
    before = load_average()
    d = config.model.hidden
    out_dim = config.model.num_modes * (1 + model.n_mean + model.n_sigma + model.n_lags)
    cases: dict[str, Any] = {}
    rates = {"256^3": matmul_gflops(256, 256, 256), "512^3": matmul_gflops(512, 512, 512)}
    for a in agents:
        x = stack_features([build_features(synthetic_scene(int(a), seed=1000 + int(a)))])
        t = {k: torch.from_numpy(v) for k, v in x.items()}
        args = [t[k] for k in ENCODER_INPUTS] + [t["agent_speed"], torch.zeros(1, budget)]
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            graph(*args)
        per_module = {name: sum(c.values()) for name, c in counter.get_flop_counts().items()}
        total = per_module.get("SelectGraph", 0)
        groups: dict[str, float] = {}
        for label, prefixes in GROUPS:
            groups[label] = sum(per_module.get("SelectGraph." + p, 0) for p in prefixes.split()) / 1e6
        groups["other"] = total / 1e6 - sum(groups.values())
        groups["total"] = total / 1e6
        rows = graph.top_modes * (min(int(a), config.features.max_agents) - 1)
        rate_dec = matmul_gflops(rows, 2 * d, out_dim)
        cases[str(a)] = {
            "mflop": groups,
            "gflops_decoder_shape": rate_dec,
            "decoder_shape": [rows, 2 * d, out_dim],
            "floor_ms": total / (max(rate_dec, *rates.values()) * 1e9) * 1e3,
        }
    return {
        "model": str(models),
        "hidden": d,
        "threads": 1,
        "gflops": rates,
        "cases": cases,
        "loadavg_before": before,
        "loadavg_after": load_average(),
    }


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(prog="python -m export.select_flops", description=__doc__.splitlines()[0])
    p.add_argument("--models", default="cbp_prio/shipped_model", help="folder with model.pt, or a checkpoint")
    p.add_argument("--agents", type=int, nargs="+", default=[64, 128])
    p.add_argument("--budget", type=int, default=8)
    p.add_argument("--json", type=Path, default=None, help="also write the result here")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run `select_flops` and print a table (and the JSON with ``--json``).

    Args:
        argv: arguments without the program name.

    Returns:
        Exit code.
    """
    args = build_parser().parse_args(argv)
    res = select_flops(args.models, args.agents, args.budget)
    square = ", ".join(f"{k} {v:.1f}" for k, v in res["gflops"].items())
    print(f"fused select graph, hidden {res['hidden']}, one thread; float32 matmul GFLOP/s {square}; "
          f"load {res['loadavg_before']} -> {res['loadavg_after']}")
    for a, c in res["cases"].items():
        shape = "x".join(str(s) for s in c["decoder_shape"])
        print(f"A = {a}: " + ", ".join(f"{k} {v:.1f}" for k, v in c["mflop"].items()) + " MFLOP")
        print(f"  decoder-shaped product {shape}: {c['gflops_decoder_shape']:.1f} GFLOP/s; the products alone "
              f"need >= {c['floor_ms']:.2f} ms at the best rate")
    if args.json is not None:
        from cbp_prio.io_utils import write_json_atomic

        write_json_atomic(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
