"""``python -m planner_demo.bench``: planner cycle time of two strategy/budget cells side by side.

The cells run the same episodes (scenario, seeds) alternately in one process (A, B, A, B, ...), so
both see the same machine load; printed: cycle p50/p99 of each, their ratio, the query-head rows
per cycle and the rows saved by A against B, and the load average at the start and the end (timings
on a shared machine are only comparable within one run).

Example (budget 8 against ``all`` with the candidates of ``merge``)::

    python -m planner_demo.bench --scenario merge --episodes 3 --a mi:8 --b all:all --json out/bench.json
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from cbp_prio.io_utils import write_json_atomic
from planner_demo.cli import DEFAULT_WORKDIR, parse_budget, parse_count, parse_duration_s, parse_seed
from planner_demo.config import LoopConfig
from planner_demo.predictions import CHEAP_TIERS, DEFAULT_CHEAP_TIER


def parse_cell(text: str) -> tuple[str, int | None]:
    """``"strategy:budget"``.

    Args:
        text: e.g. ``"mi:8"`` or ``"all:all"``.

    Returns:
        (strategy, budget or None for all).

    Raises:
        argparse.ArgumentTypeError: not of that form.
    """
    strategy, sep, budget = text.partition(":")
    if not sep or not strategy:
        raise argparse.ArgumentTypeError(f"expected STRATEGY:BUDGET, got {text!r}")
    return strategy, parse_budget(budget)


def _cell_summary(times_ms: list[float], rows: list[float]) -> dict[str, Any]:
    t = np.asarray(times_ms, dtype=np.float64)
    return {
        "cycles": int(t.size),
        "cycle_ms_p50": float(np.percentile(t, 50)) if t.size else None,
        "cycle_ms_p99": float(np.percentile(t, 99)) if t.size else None,
        "conditional_rows_per_cycle": float(np.mean(rows)) if rows else None,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Run the side-by-side benchmark.

    Args:
        argv: arguments without the program name.

    Returns:
        Exit code.
    """
    p = argparse.ArgumentParser(prog="python -m planner_demo.bench", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="merge")
    p.add_argument("--episodes", type=parse_count, default=3, help="episodes per cell (alternating)")
    p.add_argument("--seed", type=parse_seed, default=2000)
    p.add_argument("--duration-s", type=parse_duration_s, default=20.0)
    p.add_argument("--a", type=parse_cell, default=("mi", 8), help="first cell, STRATEGY:BUDGET")
    p.add_argument("--b", type=parse_cell, default=("all", None), help="second cell, STRATEGY:BUDGET")
    p.add_argument("--cheap-tier", choices=CHEAP_TIERS, default=DEFAULT_CHEAP_TIER)
    p.add_argument("--workdir", type=Path, default=DEFAULT_WORKDIR)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    from tqdm import tqdm

    from planner_demo.closed_loop import run_episode
    from planner_demo.predictions import make_provider

    cells = {"a": args.a, "b": args.b}
    providers = {k: make_provider(s, args.cheap_tier) for k, (s, _) in cells.items()}
    times: dict[str, list[float]] = {"a": [], "b": []}
    rows: dict[str, list[float]] = {"a": [], "b": []}
    loop_cfg = replace(LoopConfig(), duration_s=args.duration_s)
    load0 = os.getloadavg()
    jobs = [(i, k) for i in range(args.episodes) for k in ("a", "b")]
    for i, k in tqdm(jobs, desc="episodes", unit="ep"):
        strategy, budget = cells[k]
        res = run_episode(args.scenario, args.seed + i, strategy, budget, args.workdir, loop_cfg,
                          provider=providers[k])
        times[k] += list(res.cycle_times_ms)
        rows[k] += [res.metrics.conditional_rows_mean] * res.metrics.cycles
    load1 = os.getloadavg()
    out: dict[str, Any] = {
        "scenario": args.scenario, "episodes": args.episodes, "seed": args.seed, "duration_s": args.duration_s,
        "load_average_start": list(load0), "load_average_end": list(load1), "cpu_count": os.cpu_count(),
    }
    for k, (strategy, budget) in cells.items():
        out[k] = {"strategy": strategy, "budget": "all" if budget is None else budget,
                  **_cell_summary(times[k], rows[k])}
    a, b = out["a"], out["b"]
    both = a["cycle_ms_p50"] and b["cycle_ms_p50"]
    out["p50_ratio_a_over_b"] = a["cycle_ms_p50"] / b["cycle_ms_p50"] if both else None
    if a["conditional_rows_per_cycle"] is not None and b["conditional_rows_per_cycle"] is not None:
        out["conditional_rows_saved_per_cycle"] = b["conditional_rows_per_cycle"] - a["conditional_rows_per_cycle"]
    for k in ("a", "b"):
        c = out[k]
        print(f"{k}: {c['strategy']}-{c['budget']}: cycle p50 {c['cycle_ms_p50']:.1f} ms, "
              f"p99 {c['cycle_ms_p99']:.1f} ms over {c['cycles']} cycles, "
              f"conditional rows/cycle {c['conditional_rows_per_cycle']:.1f}")
    print(f"p50 ratio a/b {out['p50_ratio_a_over_b']:.2f}; "
          f"rows saved/cycle {out.get('conditional_rows_saved_per_cycle')}; "
          f"load average {load0[0]:.2f} -> {load1[0]:.2f} on {os.cpu_count()} cores")
    if args.json is not None:
        write_json_atomic(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
