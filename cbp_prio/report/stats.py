"""Rank statistics for the report (numpy only): Spearman correlation and percentile-binned summaries.

Shapes: M samples (e.g. agent pairs), B bins.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayFloat64

BAND_PERCENTILES: Final = ((10.0, 90.0), (20.0, 80.0), (30.0, 70.0), (40.0, 60.0))
"""Inner-percentile bands shaded in the paper's Fig. 3, widest first."""


def rankdata(values: NDArrayFloat) -> NDArrayFloat64:
    """Ranks starting at 1, ties sharing their average rank (as ``scipy.stats.rankdata``'s default).

    Args:
        values: (M,) finite values.

    Returns:
        (M,) float64 ranks.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        return np.zeros(0)
    _, inverse, counts = np.unique(v, return_inverse=True, return_counts=True)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])  # 0-based first position of each distinct value
    average = first + 0.5 * (counts - 1) + 1.0
    return np.asarray(average[inverse.ravel()], dtype=np.float64)


def spearman(x: NDArrayFloat, y: NDArrayFloat) -> float:
    """Spearman rank correlation (Pearson correlation of average ranks); non-finite pairs dropped.

    Args:
        x: (M,) values.
        y: (M,) values.

    Returns:
        The coefficient in [-1, 1]; NaN with fewer than 2 finite pairs or a constant input.
    """
    a = np.asarray(x, dtype=np.float64).ravel()
    b = np.asarray(y, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"spearman: x and y differ in length ({a.size} and {b.size})")
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 2:
        return float("nan")
    ra, rb = rankdata(a[ok]), rankdata(b[ok])
    ra -= ra.mean()
    rb -= rb.mean()
    denom = float(np.sqrt((ra * ra).sum() * (rb * rb).sum()))
    if denom == 0.0:
        return float("nan")
    return float(np.clip((ra * rb).sum() / denom, -1.0, 1.0))


def percentile_of(values: NDArrayFloat) -> NDArrayFloat64:
    """Percentile (0-100) of every value within its own sample (mid-rank convention).

    Args:
        values: (M,) finite values.

    Returns:
        (M,) ``100 (rank - 0.5) / M``.
    """
    r = rankdata(values)
    return 100.0 * (r - 0.5) / max(r.size, 1)


def binned_percentiles(
    x: NDArrayFloat,
    y: NDArrayFloat,
    num_bins: int = 20,
    bands: Sequence[tuple[float, float]] = BAND_PERCENTILES,
) -> dict[str, Any]:
    """Distribution of ``y`` within equal-count bins of ``x``'s percentile (the paper's Fig. 3).

    Args:
        x: (M,) the binned score (e.g. MI); non-finite pairs are dropped.
        y: (M,) the summarised value (e.g. Delta wADE).
        num_bins: B, bins of equal width in x-percentile (hence about equal counts).
        bands: (low, high) percentiles of y per bin.

    Returns:
        JSON-ready dict: ``edges`` (B + 1,) percentile edges, ``centers`` (B,), ``count`` (B,),
        ``x_min``/``x_max`` (B,) score range per bin, ``mean``/``median``/``se`` (B,) of y, and
        ``bands`` a list of ``{"low", "high", "lower" (B,), "upper" (B,)}``; empty bins give NaN.
    """
    a = np.asarray(x, dtype=np.float64).ravel()
    b = np.asarray(y, dtype=np.float64).ravel()
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    edges = np.linspace(0.0, 100.0, num_bins + 1)
    pct = percentile_of(a) if a.size else np.zeros(0)
    which = np.clip(np.searchsorted(edges, pct, side="right") - 1, 0, num_bins - 1)
    nan = np.full(num_bins, np.nan)
    out: dict[str, Any] = {
        "edges": edges.tolist(),
        "centers": (0.5 * (edges[1:] + edges[:-1])).tolist(),
        "count": [0] * num_bins,
    }
    stats = {k: nan.copy() for k in ("x_min", "x_max", "mean", "median", "se")}
    lower = [nan.copy() for _ in bands]
    upper = [nan.copy() for _ in bands]
    for i in range(num_bins):
        sel = which == i
        n = int(sel.sum())
        out["count"][i] = n
        if n == 0:
            continue
        yb = b[sel]
        stats["x_min"][i] = float(a[sel].min())
        stats["x_max"][i] = float(a[sel].max())
        stats["mean"][i] = float(yb.mean())
        stats["median"][i] = float(np.median(yb))
        stats["se"][i] = float(yb.std(ddof=1) / np.sqrt(n)) if n > 1 else np.nan
        for j, (lo, hi) in enumerate(bands):
            lower[j][i], upper[j][i] = np.percentile(yb, [lo, hi])
    out.update({k: v.tolist() for k, v in stats.items()})
    out["bands"] = [
        {"low": float(lo), "high": float(hi), "lower": lower[j].tolist(), "upper": upper[j].tolist()}
        for j, (lo, hi) in enumerate(bands)
    ]
    return out


def log_histogram(values: NDArrayFloat, num_bins: int = 60) -> dict[str, Any]:
    """Histogram of scores on linear bins from min to max (for a log-scale count axis).

    Args:
        values: (M,) scores; non-finite entries are dropped.
        num_bins: bins.

    Returns:
        JSON-ready ``{"edges": (num_bins + 1,), "counts": (num_bins,), "n": M_finite}``.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"edges": [], "counts": [], "n": 0}
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        hi = lo + 1.0
    counts, edges = np.histogram(v, bins=num_bins, range=(lo, hi))
    return {"edges": edges.tolist(), "counts": counts.astype(int).tolist(), "n": int(v.size)}
