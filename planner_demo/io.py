"""Episode summaries shared by the CLI and the experiment (atomic JSON from `cbp_prio.io_utils`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cbp_prio.io_utils import write_json_atomic
from planner_demo.closed_loop import EpisodeResult

__all__ = ["format_table", "summarize", "write_json_atomic"]


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def summarize(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Summary figures over episodes.

    Args:
        results: the episodes.

    Returns:
        Collision rate, means of the per-episode figures, pooled cycle-time percentiles, fallback and
        IPOPT-failure totals (None where undefined).
    """
    if not results:
        return {"episodes": 0}
    m = [r.metrics for r in results]
    times = np.concatenate([np.asarray(r.cycle_times_ms, dtype=np.float64) for r in results]) if any(
        r.cycle_times_ms for r in results) else np.zeros(0)
    ttc = np.array([x.min_ttc_s for x in m])
    cycles = sum(x.cycles for x in m)
    fallbacks = sum(x.fallbacks for x in m)
    return {
        "episodes": len(m),
        "collision_rate": float(np.mean([x.collided for x in m])),
        "min_distance_m_mean": _finite(float(np.mean([min(x.min_distance_m, 100.0) for x in m]))),
        "min_ttc_s_median": _finite(float(np.median(np.minimum(ttc, 100.0)))),
        "progress_m_mean": float(np.mean([x.progress_m for x in m])),
        "route_completion_mean": float(np.mean([x.route_completion for x in m])),
        "mean_abs_jerk_mps3": float(np.mean([x.mean_abs_jerk_mps3 for x in m])),
        "cycle_ms_p50": _finite(float(np.percentile(times, 50))) if times.size else None,
        "cycle_ms_p99": _finite(float(np.percentile(times, 99))) if times.size else None,
        "cycles": cycles,
        "fallbacks": fallbacks,
        "fallback_rate": float(fallbacks / cycles) if cycles else None,
        "ipopt_failures": sum(x.ipopt_failures for x in m),
        "predicted_mean": float(np.mean([x.predicted_mean for x in m])),
        "agents_mean": float(np.mean([x.agents_mean for x in m])),
    }


def format_table(rows: Sequence[tuple[str, dict[str, Any]]]) -> str:
    """A Markdown table of summaries.

    Args:
        rows: (label, summary) pairs.

    Returns:
        The table.
    """

    def f(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    head = ("| run | episodes | collision rate | min gap [m] | min TTC p50 [s] | progress [m] | route compl. "
            "| jerk [m/s^3] | cycle p50 [ms] | cycle p99 [ms] | fallback rate |")
    lines = [head, "|" + "---|" * 11]
    for label, s in rows:
        if not s.get("episodes"):
            lines.append(f"| {label} | 0 |" + " - |" * 9)
            continue
        lines.append(
            f"| {label} | {s['episodes']} | {f(s['collision_rate'], '.2f')} | {f(s['min_distance_m_mean'], '.2f')} "
            f"| {f(s['min_ttc_s_median'], '.2f')} | {f(s['progress_m_mean'], '.1f')} "
            f"| {f(s['route_completion_mean'], '.2f')} | {f(s['mean_abs_jerk_mps3'], '.2f')} "
            f"| {f(s['cycle_ms_p50'], '.1f')} | {f(s['cycle_ms_p99'], '.1f')} | {f(s['fallback_rate'], '.3f')} |"
        )
    return "\n".join(lines)
