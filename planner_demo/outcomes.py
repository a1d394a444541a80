"""Near-miss, compute and stability figures of a set of episodes (beside `planner_demo.io.summarize`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from planner_demo.closed_loop import EpisodeResult
from planner_demo.io import wilson_interval


def outcome_summary(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """The near-miss, compute and stability figures of a cell (beside `planner_demo.io.summarize`).

    Args:
        results: the cell's episodes.

    Returns:
        ``near_miss_episodes`` (episodes with the figure), ``near_misses``, ``near_miss_rate``,
        ``near_miss_ci95`` (Wilson), ``at_fault_or_near_miss``, its ``_rate`` and ``_ci95``,
        ``rows_per_cycle_mean`` (conditional rows per planner cycle over all the cell's cycles),
        ``prediction_ms_p50`` (the provider's time per cycle), ``selection_changes_per_10s_mean``,
        ``selection_dwell_s_mean`` (means over the episodes that have them) and ``events_fired``
        (scripted events started, summed); None where undefined.
    """
    m = [r.metrics for r in results]
    measured = [x for x in m if x.near_miss is not None]
    n = len(measured)
    near = sum(bool(x.near_miss) for x in measured)
    either = sum(bool(x.at_fault or x.near_miss) for x in measured)
    rows = [float(v) for r in results for v in r.cycle_rows] or [
        x.conditional_rows_mean for x in m for _ in range(x.cycles)]
    pred_ms = [float(v) for r in results for v in r.cycle_prediction_ms if math.isfinite(v)]
    changes = [x.selection_changes_per_10s for x in m if x.selection_changes_per_10s is not None]
    dwell = [x.selection_dwell_s_mean for x in m if x.selection_dwell_s_mean is not None]
    fired: dict[str, int] = {}
    for x in m:
        for k, v in x.events_fired.items():
            fired[k] = fired.get(k, 0) + int(v)
    return {
        "near_miss_episodes": n,
        "near_misses": near,
        "near_miss_rate": near / n if n else None,
        "near_miss_ci95": list(wilson_interval(near, n)) if n else None,
        "at_fault_or_near_miss": either,
        "at_fault_or_near_miss_rate": either / n if n else None,
        "at_fault_or_near_miss_ci95": list(wilson_interval(either, n)) if n else None,
        "rows_per_cycle_mean": float(np.mean(rows)) if rows else None,
        "prediction_ms_p50": float(np.percentile(pred_ms, 50)) if pred_ms else None,
        "selection_changes_per_10s_mean": float(np.mean(changes)) if changes else None,
        "selection_dwell_s_mean": float(np.mean(dwell)) if dwell else None,
        "events_fired": fired,
    }
