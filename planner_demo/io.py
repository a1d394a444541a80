"""Episode summaries shared by the CLI and the experiment (atomic JSON from `cbp_prio.io_utils`)."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from typing import Any, Final

import numpy as np

from cbp_prio.io_utils import write_json_atomic
from planner_demo.closed_loop import EpisodeResult

__all__ = ["format_table", "summarize", "write_json_atomic"]


TTC_CAP_S: Final = 100.0
"""Minimum TTCs above this (or infinite: never closing in) count as this in percentiles."""
WILSON_Z_95: Final = 1.959963984540054
"""Two-sided 95% normal quantile."""


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def wilson_interval(successes: int, trials: int, z: float = WILSON_Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    Args:
        successes: events counted (0 <= successes <= trials).
        trials: trials (> 0).
        z: normal quantile of the confidence level (default 95%).

    Returns:
        (low, high) in [0, 1].

    Raises:
        ValueError: counts out of range.
    """
    if trials <= 0 or not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval: need 0 <= successes <= trials and trials > 0, got {successes}/{trials}")
    p = successes / trials
    z2 = z * z
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / (1 + z2 / trials)
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def summarize(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Summary figures over episodes.

    Args:
        results: the episodes.

    Returns:
        Collision and at-fault collision counts and rates (with the Wilson 95% interval of the at-fault
        rate), collision kinds, min TTC p5/p50 over episodes (capped at `TTC_CAP_S`), means of the
        per-episode figures, pooled cycle-time percentiles, query-head rows per cycle, the largest
        ``unaccounted_agents``, fallback and IPOPT-failure totals (None where undefined).
    """
    if not results:
        return {"episodes": 0}
    m = [r.metrics for r in results]
    times = np.concatenate([np.asarray(r.cycle_times_ms, dtype=np.float64) for r in results]) if any(
        r.cycle_times_ms for r in results) else np.zeros(0)
    ttc = np.minimum(np.array([x.min_ttc_s for x in m]), TTC_CAP_S)
    cycles = sum(x.cycles for x in m)
    fallbacks = sum(x.fallbacks for x in m)
    at_fault = sum(x.at_fault for x in m)
    lo, hi = wilson_interval(at_fault, len(m))

    def per_cycle(values: list[float]) -> float | None:
        return float(sum(v * x.cycles for v, x in zip(values, m, strict=True)) / cycles) if cycles else None

    return {
        "episodes": len(m),
        "collisions": int(sum(x.collided for x in m)),
        "collision_rate": float(np.mean([x.collided for x in m])),
        "at_fault_collisions": int(at_fault),
        "at_fault_rate": float(at_fault / len(m)),
        "at_fault_ci95": [lo, hi],
        "collision_kinds": dict(Counter(x.collision_kind for x in m if x.collision_kind is not None)),
        "min_distance_m_mean": _finite(float(np.mean([min(x.min_distance_m, 100.0) for x in m]))),
        "min_ttc_s_p5": float(np.percentile(ttc, 5)),
        "min_ttc_s_p50": float(np.percentile(ttc, 50)),
        "progress_m_mean": float(np.mean([x.progress_m for x in m])),
        "route_completion_mean": float(np.mean([x.route_completion for x in m])),
        "mean_abs_jerk_mps3": float(np.mean([x.mean_abs_jerk_mps3 for x in m])),
        "cycle_ms_p50": _finite(float(np.percentile(times, 50))) if times.size else None,
        "cycle_ms_p99": _finite(float(np.percentile(times, 99))) if times.size else None,
        "conditional_rows_per_cycle": per_cycle([x.conditional_rows_mean for x in m]),
        "marginal_rows_per_cycle": per_cycle([x.marginal_rows_mean for x in m]),
        "select_rows_per_cycle": per_cycle([x.select_rows_mean for x in m]),
        "unaccounted_agents_max": int(max(x.unaccounted_agents for x in m)),
        "cycles": cycles,
        "fallbacks": fallbacks,
        "fallback_rate": float(fallbacks / cycles) if cycles else None,
        "ipopt_failures": sum(x.ipopt_failures for x in m),
        "predicted_mean": float(np.mean([x.predicted_mean for x in m])),
        "agents_mean": float(np.mean([x.agents_mean for x in m])),
        "in_range_mean": float(np.mean([x.in_range_mean for x in m])),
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

    head = ("| run | episodes | at-fault rate [95% CI] | collisions | min TTC p5 / p50 [s] | progress [m] "
            "| route compl. | jerk [m/s^3] | cycle p50 / p99 [ms] | cond. rows / cycle | unaccounted |")
    lines = [head, "|" + "---|" * 11]
    for label, s in rows:
        if not s.get("episodes"):
            lines.append(f"| {label} | 0 |" + " - |" * 9)
            continue
        lo, hi = s["at_fault_ci95"]
        lines.append(
            f"| {label} | {s['episodes']} | {s['at_fault_rate']:.3f} [{lo:.3f}, {hi:.3f}] | {s['collisions']} "
            f"| {f(s['min_ttc_s_p5'], '.2f')} / {f(s['min_ttc_s_p50'], '.2f')} | {f(s['progress_m_mean'], '.1f')} "
            f"| {f(s['route_completion_mean'], '.2f')} | {f(s['mean_abs_jerk_mps3'], '.2f')} "
            f"| {f(s['cycle_ms_p50'], '.1f')} / {f(s['cycle_ms_p99'], '.1f')} "
            f"| {f(s['conditional_rows_per_cycle'], '.0f')} | {s['unaccounted_agents_max']} |"
        )
    return "\n".join(lines)
