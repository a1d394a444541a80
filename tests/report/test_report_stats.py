"""`cbp_prio.report.stats`: Spearman on hand cases, ranks with ties, percentile bins, scene spreading."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbp_prio.report.pairs import spread_indices
from cbp_prio.report.stats import BAND_PERCENTILES, binned_percentiles, log_histogram, rankdata, spearman


def test_rankdata_averages_ties() -> None:
    np.testing.assert_array_equal(rankdata(np.array([10.0, 30.0, 20.0, 20.0])), [1.0, 4.0, 2.5, 2.5])
    assert rankdata(np.zeros(0)).shape == (0,)


@pytest.mark.parametrize(
    ("x", "y", "want"),
    [
        ([1, 2, 3, 4, 5], [5, 6, 7, 8, 7], 8.0 / math.sqrt(95.0)),  # ranks of y: 1, 2, 3.5, 5, 3.5
        ([1, 2, 3, 4], [1, 4, 9, 16], 1.0),  # monotone, not linear
        ([1, 2, 3, 4], [4, 3, 2, 1], -1.0),
        ([1, 2, 3, np.nan, 4], [1, 2, 3, 100, 4], 1.0),  # non-finite pairs are dropped
    ],
    ids=["ties-by-hand", "monotone", "reversed", "nan-dropped"],
)
def test_spearman_hand_cases(x: list[float], y: list[float], want: float) -> None:
    assert spearman(np.array(x, float), np.array(y, float)) == pytest.approx(want, abs=1e-12)


def test_spearman_degenerate_is_nan() -> None:
    assert math.isnan(spearman(np.array([1.0, 1.0, 1.0]), np.array([1.0, 2.0, 3.0])))
    assert math.isnan(spearman(np.array([1.0]), np.array([2.0])))
    with pytest.raises(ValueError, match="differ in length"):
        spearman(np.zeros(3), np.zeros(4))


def test_spearman_matches_scipy() -> None:
    scipy_stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    x = rng.integers(0, 20, 500).astype(float)  # many ties
    y = x + rng.normal(0, 5, 500)
    assert spearman(x, y) == pytest.approx(float(scipy_stats.spearmanr(x, y).statistic), abs=1e-12)


def test_binned_percentiles_shapes_and_order() -> None:
    rng = np.random.default_rng(1)
    x = rng.random(1000)
    y = 2.0 * x + rng.normal(0, 0.1, 1000)
    out = binned_percentiles(x, y, num_bins=10)
    assert len(out["centers"]) == 10 and len(out["edges"]) == 11 and sum(out["count"]) == 1000
    assert all(c == 100 for c in out["count"])  # equal-count bins of the percentile
    assert np.all(np.diff(out["mean"]) > 0)  # y grows with x
    assert [(b["low"], b["high"]) for b in out["bands"]] == list(BAND_PERCENTILES)
    for b in out["bands"]:
        assert np.all(np.asarray(b["lower"]) <= np.asarray(out["median"]) + 1e-12)
        assert np.all(np.asarray(b["upper"]) >= np.asarray(out["median"]) - 1e-12)


def test_log_histogram_counts_everything() -> None:
    h = log_histogram(np.array([0.0, 0.1, 0.1, 5.0, np.nan]), num_bins=5)
    assert h["n"] == 4 and sum(h["counts"]) == 4 and len(h["edges"]) == 6
    assert log_histogram(np.zeros(0))["n"] == 0


@pytest.mark.parametrize(
    ("counts", "max_scenes", "want"),
    [
        ([10, 10], 4, [[2, 7], [2, 7]]),
        ([10, 1], 4, [[1, 5, 8], [0]]),  # a short shard gives the rest of its share to the others
        ([3, 3], None, [[0, 1, 2], [0, 1, 2]]),
        ([3, 3], 100, [[0, 1, 2], [0, 1, 2]]),
    ],
    ids=["even", "short-shard", "all", "more-than-available"],
)
def test_spread_indices(counts: list[int], max_scenes: int | None, want: list[list[int]]) -> None:
    assert [p.tolist() for p in spread_indices(counts, max_scenes)] == want
