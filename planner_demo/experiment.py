"""``python -m planner_demo.experiment``: the budget study, prediction strategies x budgets in closed loop.

Two suites of scenarios (``--suite``, `planner_demo.scenarios.SUITES`): ``easy`` (the first study's
five scenarios, the default, reported in ``reports/planner``) and ``hard`` (`planner_demo.hard_suite`,
reported in ``reports/planner/hard``); ``--list`` prints a suite's scenario names.

Every cell (strategy, budget) of the grid runs on the same fixed episodes (episode i: scenario
``scenarios[i % len(scenarios)]``, seed ``seed + i``), so the cells differ only in which agents get
the plan-conditional prediction. Every agent outside the budget keeps the cheap tier
(`planner_demo.predictions`), so budget 0 (``cheap``) is the cheap-tier-only baseline and ``all``
predicts everyone conditionally. The grid has no duplicates: at budget 0 every selection strategy is
``cheap-0``, at budget "all" every one is ``all-all``.

Written into ``--out``:

- ``runs/<strategy>-<budget>.jsonl``: one line per finished episode, tagged with the model version
  and the cheap tier, the scenario, seed and episode length; a run resumes from these (lines of
  another model version, cheap tier, scenario, seed or length are not reused, a truncated last line
  is ignored), so an interrupted study loses at most the episodes in
  flight;
- ``planner_experiment.json``: per cell the summary of `planner_demo.io.summarize` (``episodes``,
  ``at_fault_rate``, ``at_fault_ci95`` = Wilson 95% interval, collisions, min TTC p5/p50, progress,
  route completion, jerk, cycle p50/p99, conditional rows per cycle, ``unaccounted_agents_max``), and
  the comparisons the issue's targets ask for;
- ``planner_experiment.md``: the table; ``planner_experiment.png``: at-fault rate (with its
  interval) and cycle time p50 against the budget, one line per strategy.

Every cell also gets the near-miss figures (`outcome_summary`: ``near_miss_rate`` and
``near_miss_ci95``, ``at_fault_or_near_miss_rate`` and its interval, ``rows_per_cycle_mean`` =
conditional query-head rows per planner cycle pooled over the cells' cycles, ``prediction_ms_p50``,
selected-set changes per 10 s and dwell, and the same per scenario in ``by_scenario``). The JSON's
``calibration`` is the paired exact McNemar test of ``cheap-0`` against ``all-all`` on "at-fault
collision or near-miss" (`calibration`: ``cheap_vs_all_p``, and ``holds`` when ``cheap-0`` is worse at
p < 0.05), overall and per scenario; ``comparisons["paired_near_miss"]`` the same test for the key
pairs and ``comparisons["stability"]`` each ``<strategy>_stateful`` cell against its stateless cell
(``--selector stateful`` runs the stateful variants of the selection strategies, ``both`` both).
``planner_experiment_frontier.png`` plots each cell's at-fault-or-near-miss rate against its
conditional rows per cycle.

Episodes run through ``cbp_prio.sources.sumo.executors.map_units`` (``--executor local`` with
``--workers`` processes, or ``--executor ray``: one Ray task per episode).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import io
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.io_utils import write_bytes_atomic, write_json_atomic, write_text_atomic
from planner_demo.cli import DEFAULT_WORKDIR, parse_budget, parse_count, parse_duration_s, parse_seed
from planner_demo.closed_loop import METRICS_VERSION, EpisodeMetrics, EpisodeResult
from planner_demo.config import LoopConfig
from planner_demo.hard_suite import (
    HARD_FAMILIES,
    active_knobs,
    knobs_digest,
    knobs_from_dict,
    read_knobs_file,
    use_knobs,
)
from planner_demo.outcomes import outcome_summary
from planner_demo.predictions import CHEAP_TIERS, DEFAULT_CHEAP_TIER, PredictionProvider
from planner_demo.scenarios import SUITES
from planner_demo.stateful import SELECTORS, STATEFUL_SUFFIX, base_strategy, provider_name

DEFAULT_STRATEGIES: Final = ("mi", "distance", "hybrid", "all", "cheap")
DEFAULT_BUDGETS: Final = ("0", "1", "2", "4", "8", "all")
SELECTION_STRATEGIES: Final = frozenset({"mi", "distance", "hybrid", "combined", "combined-plans", "fast"})
"""Strategies that choose the top tier by a score (budget 0 = ``cheap``, budget all = ``all``); their
``_stateful`` variants alike."""
DEFAULT_OUT: Final = {"easy": Path("reports/planner"), "hard": Path("reports/planner/hard")}
"""Where each suite's report goes by default."""
CALIBRATION_P: Final = 0.05
"""``cheap-0`` must be worse than ``all-all`` at this level for the suite to be hard enough."""


def grid(strategies: Sequence[str], budgets: Sequence[int | None]) -> list[tuple[str, int | None]]:
    """The (strategy, budget) cells without duplicates.

    ``all`` runs only at budget all, ``cheap`` only at budget 0; a selection strategy skips budget 0
    when ``cheap`` runs and budget all when ``all`` runs (the same predictions); other strategies
    (``cv``) run at every budget.

    Args:
        strategies: strategy names.
        budgets: budgets (None = all).

    Returns:
        The cells, in order.
    """
    out: list[tuple[str, int | None]] = []
    for s in strategies:
        for b in budgets:
            if s == "all" and b is not None:
                continue
            if s == "cheap" and b != 0:
                continue
            same_as_cheap = b == 0 and "cheap" in strategies
            same_as_all = b is None and "all" in strategies
            if base_strategy(s) in SELECTION_STRATEGIES and (same_as_cheap or same_as_all):
                continue
            out.append((s, b))
    return out


def cell_label(strategy: str, budget: int | None) -> str:
    """The name of a cell (file names, JSON keys).

    Args:
        strategy: strategy name.
        budget: budget (None = all).

    Returns:
        ``"<strategy>-<budget>"``.
    """
    return f"{strategy}-{'all' if budget is None else budget}"


def split_cell_label(label: str) -> tuple[str, str]:
    """The inverse of `cell_label`, the budget kept as text.

    Args:
        label: ``"<strategy>-<budget>"`` (a strategy name may itself hold a ``-``).

    Returns:
        (strategy, budget: digits or ``"all"``).
    """
    strategy, _, budget = label.rpartition("-")
    return strategy, budget


@dataclass(frozen=True)
class StudyJob:
    """One episode of one cell (picklable: it travels to worker processes and Ray tasks).

    Attributes:
        label: the cell.
        episode: episode index (the same in every cell).
        scenario: scenario name.
        seed: episode seed.
        strategy: prediction strategy.
        budget: top-tier agents at most (None: all).
        cheap: the cheap tier.
        version: model version tag stored with the result.
        workdir: scenario files folder.
        duration_s: simulated seconds.
        knobs: the hard suite's knob overrides as JSON (`planner_demo.hard_suite.knobs_from_dict`; empty:
            the shipped `HARD_KNOBS`).
    """

    label: str
    episode: int
    scenario: str
    seed: int
    strategy: str
    budget: int | None
    cheap: str
    version: str
    workdir: str
    duration_s: float
    knobs: str = ""


@functools.lru_cache(maxsize=8)
def _provider(strategy: str, cheap: str) -> PredictionProvider:
    """One provider per strategy and process (loading the model once per worker)."""
    from planner_demo.predictions import make_provider

    return make_provider(strategy, cheap)


def provider_version(strategy: str, cheap: str) -> str:
    """The tag that decides whether a stored episode may be reused.

    Args:
        strategy: strategy name.
        cheap: cheap tier.

    Returns:
        ``"<model version>/cheap=<tier>"`` (``cv`` needs no model: ``"cv/cheap=cv"``).

    Raises:
        ProviderUnavailableError: the strategy's model is missing.
    """
    prov = _provider(strategy, cheap)
    return f"{getattr(prov, 'version', prov.name)}/cheap={cheap if strategy != 'cv' else 'cv'}"


def expand_selector(strategies: Sequence[str], selector: str) -> list[str]:
    """The strategies a ``--selector`` choice runs.

    Args:
        strategies: strategy names.
        selector: ``stateless``, ``stateful`` (each selection strategy as its ``_stateful`` variant) or
            ``both`` (each selection strategy followed by its variant).

    Returns:
        The strategies, in order, without repeats.
    """
    out: list[str] = []
    for s in strategies:
        names = [s, provider_name(s, "stateful")] if selector == "both" else [
            provider_name(s, selector) if selector in SELECTORS else s]
        out += [n for n in names if n not in out]
    return out


def scenario_tag(scenarios: Sequence[str]) -> str:
    """The part of a record's version that says which scenario settings made it.

    Args:
        scenarios: the study's scenarios.

    Returns:
        ``"/hard=<knobs digest>"`` when a hard family is among them (its files depend on the knobs),
        else ``""``.
    """
    return f"/hard={knobs_digest()}" if set(scenarios) & set(HARD_FAMILIES) else ""


def scenario_knobs(scenarios: Sequence[str]) -> dict[str, Any]:
    """The knobs of the hard families among the scenarios (stored with the study's report).

    Args:
        scenarios: the study's scenarios.

    Returns:
        Family -> its active `planner_demo.hard_suite.FamilyKnobs` as a dict, and ``digest`` (empty without
        one): a file ``--knobs`` reads back.
    """
    active = active_knobs()
    knobs = {sc: dataclasses.asdict(active[sc]) for sc in scenarios if sc in active}
    return {**knobs, "digest": knobs_digest()} if knobs else {}


def run_job(job: StudyJob) -> dict[str, Any]:
    """Run one episode (module level, so worker processes and Ray tasks can call it).

    Args:
        job: the episode.

    Returns:
        The record stored in the cell's JSONL: ``episode``, ``provider_version``, ``scenario``, ``seed``,
        ``duration_s``, ``metrics``, and per planner cycle ``cycle_times_ms``, ``cycle_rows`` (conditional
        query-head rows) and ``cycle_prediction_ms``; or ``error`` when the episode failed.
    """
    from planner_demo.closed_loop import run_episode

    base = {"label": job.label, "episode": job.episode, "provider_version": job.version, "scenario": job.scenario,
            "seed": job.seed, "duration_s": job.duration_s}
    cpu0 = time.process_time()
    try:
        with use_knobs(knobs_from_dict(json.loads(job.knobs)) if job.knobs else None):
            res = run_episode(job.scenario, job.seed, job.strategy, job.budget, Path(job.workdir),
                              replace(LoopConfig(), duration_s=job.duration_s),
                              provider=_provider(job.strategy, job.cheap))
    except Exception as exc:  # noqa: BLE001 - one broken episode must not end the study
        return {**base, "error": f"{job.scenario}/{job.seed}: {type(exc).__name__}: {exc}"}
    return {**base, "metrics": res.metrics.to_json(), "cycle_times_ms": list(res.cycle_times_ms),
            "cycle_rows": list(res.cycle_rows), "cycle_prediction_ms": list(res.cycle_prediction_ms),
            "cpu_s": time.process_time() - cpu0}


def load_cell(
    path: Path, version: str | None, episodes: dict[int, tuple[str, int]] | None = None,
    duration_s: float | None = None, metrics_version: int | None = None,
) -> dict[int, dict[str, Any]]:
    """Stored episodes of a cell; other versions, other episodes and unreadable (truncated) lines are
    ignored.

    Args:
        path: the cell's JSONL.
        version: keep only records of this version (None: all).
        episodes: keep only records whose ``(scenario, seed)`` is this episode index's (None: any), so
            that a study rerun with other ``--scenarios`` or ``--seed`` does not reuse episodes that
            are not its own.
        duration_s: keep only records of this episode length (None: any).
        metrics_version: keep only records measured by this `EpisodeMetrics` version (None: any; a
            record without one is version 1), so that one cell never mixes two definitions of a figure.

    Returns:
        Record per episode index.
    """
    done: dict[int, dict[str, Any]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if "metrics" not in rec or (version is not None and rec.get("provider_version") != version):
                continue
            i = int(rec["episode"])
            if episodes is not None and (rec.get("scenario"), rec.get("seed")) != episodes.get(i):
                continue
            if duration_s is not None and rec.get("duration_s") != duration_s:
                continue
            if metrics_version is not None and rec["metrics"].get("metrics_version", 1) != metrics_version:
                continue
            done[i] = rec
    return done


def result_from(rec: dict[str, Any]) -> EpisodeResult:
    """An `EpisodeResult` from a stored record.

    Args:
        rec: a JSONL record with ``metrics``.

    Returns:
        The result (no frames).
    """
    return EpisodeResult(metrics=EpisodeMetrics.from_json(rec["metrics"]),
                         cycle_times_ms=tuple(rec.get("cycle_times_ms", ())),
                         cycle_rows=tuple(rec.get("cycle_rows", ())),
                         cycle_prediction_ms=tuple(rec.get("cycle_prediction_ms", ())))


def _sign_test_p(wins: int, losses: int) -> float:
    """Exact two-sided sign test (binomial, p = 1/2) of ``wins`` against ``losses``; 1.0 with neither."""
    n, k = wins + losses, min(wins, losses)
    return min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n) if n else 1.0


PAIRED_METRICS: Final = ("min_distance_m", "min_ttc_s", "progress_m")
"""Per-episode figures that the paired comparison also tests (larger is better for each)."""
PAIRED_TIE: Final = 1e-3
"""Differences smaller than this (1 mm, 1 ms) are ties: two cells whose plans differ by rounding drive the
same episode."""


def paired_metric(a: dict[int, dict[str, Any]], b: dict[int, dict[str, Any]], key: str) -> dict[str, Any]:
    """One per-episode figure of two cells on the episodes both ran, with a sign test.

    Where collisions are too rare to separate two strategies, the smallest gap, the smallest
    time-to-collision and the progress of the same episodes still can.

    Args:
        a: stored records of the first cell, by episode index.
        b: stored records of the second cell.
        key: a key of the episode metrics (None values, e.g. no TTC, are left out).

    Returns:
        ``episodes`` (paired with both values), ``a_higher``, ``b_higher`` (ties, within `PAIRED_TIE`, left out),
        ``median_difference`` (a - b) and ``p_value``.
    """
    diffs = [float(a[i]["metrics"][key]) - float(b[i]["metrics"][key]) for i in sorted(set(a) & set(b))
             if a[i]["metrics"].get(key) is not None and b[i]["metrics"].get(key) is not None]
    hi, lo = sum(d > PAIRED_TIE for d in diffs), sum(d < -PAIRED_TIE for d in diffs)
    return {"episodes": len(diffs), "a_higher": hi, "b_higher": lo,
            "median_difference": float(np.median(diffs)) if diffs else None, "p_value": _sign_test_p(hi, lo)}


OUTCOMES: Final = {
    "at_fault": lambda m: bool(m.get("at_fault", False)),
    "at_fault_or_near_miss": lambda m: bool(m.get("at_fault", False) or m.get("near_miss") or False),
}
"""Per-episode binary outcomes the paired tests compare (an episode without a near-miss figure counts
only its at-fault collision)."""


def paired_outcome(a: dict[int, dict[str, Any]], b: dict[int, dict[str, Any]], outcome: str) -> dict[str, Any]:
    """A binary outcome of two cells on the episodes both ran, with McNemar's exact test.

    Pairing removes the episode-to-episode variance that the Wilson intervals of the two cells carry,
    so it can separate two strategies where the intervals overlap: only episodes where exactly one
    cell had the outcome say anything about which is better (the exact two-sided sign test on them).

    Args:
        a: stored records of the first cell, by episode index.
        b: stored records of the second cell.
        outcome: a key of `OUTCOMES`.

    Returns:
        ``episodes`` (paired), ``both``, ``only_a``, ``only_b``, ``neither`` and ``p_value`` (1.0 with no
        discordant episode).
    """
    flag = OUTCOMES[outcome]
    common = sorted(set(a) & set(b))
    fa = [flag(a[i]["metrics"]) for i in common]
    fb = [flag(b[i]["metrics"]) for i in common]
    only_a = sum(x and not y for x, y in zip(fa, fb, strict=True))
    only_b = sum(y and not x for x, y in zip(fa, fb, strict=True))
    both = sum(x and y for x, y in zip(fa, fb, strict=True))
    return {"episodes": len(common), "both": both, "only_a": only_a, "only_b": only_b,
            "neither": len(common) - both - only_a - only_b, "p_value": _sign_test_p(only_a, only_b)}


def paired_at_fault(a: dict[int, dict[str, Any]], b: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """At-fault outcomes of two cells on the episodes both ran (`paired_outcome`), and the paired figures.

    Args:
        a: stored records of the first cell, by episode index.
        b: stored records of the second cell.

    Returns:
        `paired_outcome` of ``at_fault``, and ``metrics``: `paired_metric` of each of `PAIRED_METRICS`.
    """
    return {**paired_outcome(a, b, "at_fault"), "metrics": {key: paired_metric(a, b, key) for key in PAIRED_METRICS}}


def _rate(records: dict[int, dict[str, Any]], outcome: str) -> float | None:
    flag = OUTCOMES[outcome]
    return float(np.mean([flag(r["metrics"]) for r in records.values()])) if records else None


def calibration(records: dict[str, dict[int, dict[str, Any]]]) -> dict[str, Any]:
    """Whether prediction matters in the suite: ``cheap-0`` against ``all-all`` on at-fault-or-near-miss.

    Args:
        records: stored episode records per cell label.

    Returns:
        ``outcome``, ``cheap_vs_all_p`` (McNemar's exact test, `paired_outcome`; None without both
        cells), ``cheap_rate``, ``all_rate``, ``only_cheap``, ``only_all``, ``episodes``, ``holds``
        (``cheap-0`` worse at p < `CALIBRATION_P`; None without both cells), ``at_fault`` (at-fault
        collisions alone: both rates, ``difference`` = cheap minus all, the discordant counts and their
        ``p_value``) and ``by_scenario``: the same per scenario.
    """
    cheap, full = records.get("cheap-0") or {}, records.get("all-all") or {}
    outcome = "at_fault_or_near_miss"

    def test(a: dict[int, dict[str, Any]], b: dict[int, dict[str, Any]]) -> dict[str, Any]:
        if not a or not b:
            return {"cheap_vs_all_p": None, "holds": None, "episodes": 0}
        r = paired_outcome(a, b, outcome)
        common = set(a) & set(b)
        pa, pb = {i: a[i] for i in common}, {i: b[i] for i in common}
        fault = paired_outcome(a, b, "at_fault")
        cheap_fault, all_fault = _rate(pa, "at_fault"), _rate(pb, "at_fault")
        return {"cheap_vs_all_p": r["p_value"], "episodes": r["episodes"], "only_cheap": r["only_a"],
                "only_all": r["only_b"], "both": r["both"],
                "cheap_rate": _rate(pa, outcome), "all_rate": _rate(pb, outcome),
                "holds": bool(r["p_value"] < CALIBRATION_P and r["only_a"] > r["only_b"]),
                "at_fault": {"cheap_rate": cheap_fault, "all_rate": all_fault,
                             "difference": (None if cheap_fault is None or all_fault is None
                                            else cheap_fault - all_fault),
                             "only_cheap": fault["only_a"], "only_all": fault["only_b"], "p_value": fault["p_value"]}}

    scenarios = sorted({str(r["scenario"]) for r in (*cheap.values(), *full.values())})
    by = {sc: test({i: r for i, r in cheap.items() if r["scenario"] == sc},
                   {i: r for i, r in full.items() if r["scenario"] == sc}) for sc in scenarios}
    return {"outcome": outcome, **test(cheap, full), "by_scenario": by}


def cell_summary(records: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """`planner_demo.io.summarize` and `outcome_summary` of a cell, and both per scenario (``by_scenario``).

    Args:
        records: the cell's stored records by episode index.

    Returns:
        The summary.
    """
    from planner_demo.io import summarize

    results = [result_from(r) for _, r in sorted(records.items())]
    out = {**summarize(results), **(outcome_summary(results) if results else {})}
    scenarios = sorted({str(r["scenario"]) for r in records.values()})
    if len(scenarios) > 1:
        keep = ("episodes", "at_fault_rate", "near_miss_rate", "at_fault_or_near_miss_rate", "rows_per_cycle_mean",
                "agents_mean", "min_ttc_s_p5", "progress_m_mean")
        by: dict[str, dict[str, Any]] = {}
        for sc in scenarios:
            part = [result_from(r) for _, r in sorted(records.items()) if r["scenario"] == sc]
            full = {**summarize(part), **outcome_summary(part)}
            by[sc] = {k: full.get(k) for k in keep}
        out["by_scenario"] = by
    return out


def stability(records: dict[str, dict[int, dict[str, Any]]], summaries: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Each ``<strategy>_stateful-<budget>`` cell against ``<strategy>-<budget>``.

    Args:
        records: stored records per cell label.
        summaries: summaries per cell label (`cell_summary`).

    Returns:
        Per stateful label: both cells' selected-set changes per 10 s and dwell, their
        at-fault-or-near-miss rates, ``changes_ratio`` (stateful over stateless) and ``paired`` =
        `paired_outcome` on at-fault-or-near-miss (stateless first).
    """
    out: dict[str, Any] = {}
    for label, recs in records.items():
        strategy, budget = split_cell_label(label)
        if not strategy.endswith(STATEFUL_SUFFIX) or not recs:
            continue
        plain = f"{base_strategy(strategy)}-{budget}"
        if not records.get(plain):
            continue
        a, b = summaries.get(plain, {}), summaries.get(label, {})
        ca, cb = a.get("selection_changes_per_10s_mean"), b.get("selection_changes_per_10s_mean")
        out[label] = {
            "stateless": plain, "changes_per_10s_stateless": ca, "changes_per_10s_stateful": cb,
            "changes_ratio": cb / ca if ca and cb is not None else None,
            "dwell_s_stateless": a.get("selection_dwell_s_mean"), "dwell_s_stateful": b.get("selection_dwell_s_mean"),
            "at_fault_or_near_miss_stateless": a.get("at_fault_or_near_miss_rate"),
            "at_fault_or_near_miss_stateful": b.get("at_fault_or_near_miss_rate"),
            "paired": paired_outcome(records[plain], recs, "at_fault_or_near_miss"),
        }
    return out


def comparisons(
    summaries: dict[str, dict[str, Any]], records: dict[str, dict[int, dict[str, Any]]] | None = None
) -> dict[str, Any]:
    """The figures the issue's targets compare (None where a cell is missing).

    Args:
        summaries: summary per cell label.
        records: stored episode records per cell label (adds the paired comparisons).

    Returns:
        ``mi-4`` vs ``distance-4`` and vs ``all-all`` at-fault rates (and whether their intervals
        overlap), cycle p50 at budget 8 and for ``all``, conditional rows saved against ``all``; with
        ``records``, ``paired`` = `paired_at_fault` of ``mi-4`` vs ``distance-4``, ``mi-4`` vs
        ``all-all`` and ``distance-4`` vs ``all-all`` (where both cells have episodes), and
        ``paired_near_miss`` = `paired_outcome` on at-fault-or-near-miss of those and ``cheap-0`` vs
        ``all-all``.
    """

    def get(label: str, key: str) -> Any:
        s = summaries.get(label, {})
        return s.get(key) if s.get("episodes") else None

    def overlap(a: str, b: str) -> bool | None:
        ca, cb = get(a, "at_fault_ci95"), get(b, "at_fault_ci95")
        return None if ca is None or cb is None else bool(ca[0] <= cb[1] and cb[0] <= ca[1])

    mi4, d4, al = get("mi-4", "at_fault_rate"), get("distance-4", "at_fault_rate"), get("all-all", "at_fault_rate")
    rows_all = get("all-all", "conditional_rows_per_cycle")
    out: dict[str, Any] = {
        "mi4_at_fault_rate": mi4, "distance4_at_fault_rate": d4, "all_at_fault_rate": al,
        "mi4_vs_distance4_ci_overlap": overlap("mi-4", "distance-4"),
        "mi4_vs_all_ci_overlap": overlap("mi-4", "all-all"),
        "mi4_over_all_ratio": (mi4 / al) if mi4 is not None and al else None,
        "cycle_ms_p50_all": get("all-all", "cycle_ms_p50"),
    }
    for s in sorted(SELECTION_STRATEGIES):
        out[f"cycle_ms_p50_{s}8"] = get(f"{s}-8", "cycle_ms_p50")
        rows = get(f"{s}-8", "conditional_rows_per_cycle")
        out[f"conditional_rows_saved_{s}8_vs_all"] = (rows_all - rows) if rows is not None and rows_all else None
    if records is not None:
        pairs = (("mi-4", "distance-4"), ("mi-4", "all-all"), ("distance-4", "all-all"), ("cheap-0", "all-all"))
        out["paired"] = {f"{x}_vs_{y}": paired_at_fault(records[x], records[y])
                         for x, y in pairs[:3] if records.get(x) and records.get(y)}
        out["paired_near_miss"] = {f"{x}_vs_{y}": paired_outcome(records[x], records[y], "at_fault_or_near_miss")
                                   for x, y in pairs if records.get(x) and records.get(y)}
        out["key_cells"] = key_cells(summaries, records)
    return out


def key_cells(summaries: dict[str, dict[str, Any]], records: dict[str, dict[int, dict[str, Any]]]) -> dict[str, Any]:
    """Every selection cell against ``distance`` at its budget and against ``all-all``, on at-fault-or-near-miss.

    The targets' test: a strategy at budget N beats ``distance-N`` (the same budget, so about the same
    conditional rows per cycle: a compute-matched comparison) in a paired exact test, and stays within
    a factor of ``all-all``'s rate while spending a share of its rows.

    Args:
        summaries: `cell_summary` per cell label.
        records: stored episode records per cell label.

    Returns:
        Cell label (``<strategy>-<N>``, strategies other than ``distance``, finite N > 0) -> ``vs_distance`` and
        ``vs_all`` (`paired_outcome`; None where that cell is missing), ``rate``, ``rate_ratio_to_all``
        (None when ``all-all``'s rate is 0 or missing) and ``rows_share_of_all`` (conditional rows per cycle
        over ``all-all``'s).
    """
    outcome = "at_fault_or_near_miss"
    all_sum, all_rec = summaries.get("all-all", {}), records.get("all-all")
    out: dict[str, Any] = {}
    for label, summ in summaries.items():
        strategy, budget = split_cell_label(label)
        if (not budget.isdigit() or int(budget) == 0 or not summ.get("episodes") or not records.get(label)
                or base_strategy(strategy) not in SELECTION_STRATEGIES or strategy == "distance"):
            continue
        dist = records.get(f"distance-{budget}")
        rate, rate_all = summ.get(f"{outcome}_rate"), all_sum.get(f"{outcome}_rate")
        rows, rows_all = summ.get("rows_per_cycle_mean"), all_sum.get("rows_per_cycle_mean")
        out[label] = {
            "vs_distance": paired_outcome(records[label], dist, outcome) if dist else None,
            "vs_all": paired_outcome(records[label], all_rec, outcome) if all_rec else None,
            "rate": rate,
            "rate_ratio_to_all": (rate / rate_all) if rate is not None and rate_all else None,
            "rows_share_of_all": (rows / rows_all) if rows is not None and rows_all else None,
        }
    return out


def key_cells_markdown(cells: dict[str, Any]) -> str:
    """`key_cells` as Markdown (a table), or "" without any.

    Args:
        cells: the output of `key_cells`.

    Returns:
        The text.
    """
    if not cells:
        return ""

    def pair(r: dict[str, Any] | None) -> str:
        return "-" if r is None else f"{r['only_a']} / {r['only_b']} of {r['episodes']} (p = {r['p_value']:.3g})"

    def num(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    lines = ["\n\nKey cells on at-fault collision or near-miss, paired by episode (only this cell / only the other, "
             "McNemar exact); `distance` at the same budget spends about the same conditional rows:\n",
             "| cell | rate | vs `distance` at its budget | vs `all-all` | rate / `all-all` | rows / `all-all` |",
             "|---|---|---|---|---|---|"]
    for label, r in cells.items():
        lines.append(f"| {label} | {num(r['rate'], '.3f')} | {pair(r['vs_distance'])} | {pair(r['vs_all'])} "
                     f"| {num(r['rate_ratio_to_all'], '.2f')} | {num(r['rows_share_of_all'], '.2f')} |")
    return "\n".join(lines)


def paired_markdown(compared: dict[str, Any]) -> str:
    """The paired comparisons of `comparisons` as Markdown, to follow the study's table.

    Args:
        compared: the output of `comparisons` (with or without ``paired``).

    Returns:
        A paragraph and one bullet per comparison, or "" without paired comparisons.
    """

    def metric_text(m: dict[str, Any], key: str) -> str:
        med = "n/a" if m["median_difference"] is None else f"{m['median_difference']:+.3g}"
        return f"{key} higher in {m['a_higher']} / {m['b_higher']} (median difference {med}, p = {m['p_value']:.3g})"

    paired = "".join(
        f"\n- {key.replace('_vs_', ' vs ')}: {r['episodes']} paired episodes; at fault in both {r['both']}, "
        f"only the first {r['only_a']}, only the second {r['only_b']}; exact sign test p = {r['p_value']:.3g}; "
        + "; ".join(metric_text(m, k) for k, m in r["metrics"].items())
        for key, r in compared.get("paired", {}).items())
    if not paired:
        return ""
    return ("\n\nPaired by episode (the same scenario and seed in every cell): at-fault collisions, and the "
            "episode's smallest gap, smallest TTC and progress (first cell higher / second higher, "
            "exact sign tests):\n" + paired)


def outcome_markdown(summaries: dict[str, dict[str, Any]], calib: dict[str, Any], stab: dict[str, Any]) -> str:
    """The near-miss table, the calibration and the stability comparison as Markdown.

    Args:
        summaries: `cell_summary` per cell label.
        calib: `calibration`.
        stab: `stability`.

    Returns:
        The text (a table, then a paragraph per part).
    """

    def f(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    def ci(v: Any) -> str:
        return "" if not v else f" [{v[0]:.3f}, {v[1]:.3f}]"

    lines = ["| run | episodes | near-miss rate [95% CI] | at fault or near-miss [95% CI] | cond. rows / cycle "
             "| prediction p50 [ms] | set changes / 10 s | dwell [s] | events |", "|" + "---|" * 9]
    for label, c in summaries.items():
        if not c.get("episodes"):
            continue
        events = ", ".join(f"{k} {v}" for k, v in sorted(c.get("events_fired", {}).items())) or "-"
        lines.append(
            f"| {label} | {c['episodes']} | {f(c.get('near_miss_rate'), '.3f')}{ci(c.get('near_miss_ci95'))} "
            f"| {f(c.get('at_fault_or_near_miss_rate'), '.3f')}{ci(c.get('at_fault_or_near_miss_ci95'))} "
            f"| {f(c.get('rows_per_cycle_mean'), '.0f')} | {f(c.get('prediction_ms_p50'), '.1f')} "
            f"| {f(c.get('selection_changes_per_10s_mean'), '.2f')} | {f(c.get('selection_dwell_s_mean'), '.2f')} "
            f"| {events} |")
    text = "\n".join(lines)
    if calib.get("cheap_vs_all_p") is not None:
        per = "; ".join(f"{sc} {f(r.get('cheap_rate'), '.2f')} vs {f(r.get('all_rate'), '.2f')} (p = "
                        f"{f(r.get('cheap_vs_all_p'), '.3g')})" for sc, r in calib["by_scenario"].items())
        text += (f"\n\nCalibration (at-fault collision or near-miss, `cheap-0` vs `all-all`, McNemar exact): "
                 f"{calib['cheap_rate']:.3f} vs {calib['all_rate']:.3f} on {calib['episodes']} paired episodes, "
                 f"only cheap {calib['only_cheap']}, only all {calib['only_all']}, p = {calib['cheap_vs_all_p']:.3g}: "
                 f"{'holds' if calib['holds'] else 'does not hold'} (needs p < {CALIBRATION_P}). Per scenario: {per}.")
        fault = calib.get("at_fault")
        if fault and fault.get("difference") is not None:
            text += (f" At-fault collisions alone: {fault['cheap_rate']:.3f} vs {fault['all_rate']:.3f} (difference "
                     f"{fault['difference']:+.3f}; only cheap {fault['only_cheap']}, only all {fault['only_all']}, "
                     f"p = {fault['p_value']:.3g}).")
    for label, r in stab.items():
        pr = r["paired"]
        text += (f"\n\nStability, `{r['stateless']}` vs `{label}`: set changes / 10 s "
                 f"{f(r['changes_per_10s_stateless'], '.2f')} vs {f(r['changes_per_10s_stateful'], '.2f')}, "
                 f"dwell {f(r['dwell_s_stateless'], '.2f')} vs {f(r['dwell_s_stateful'], '.2f')} s, "
                 f"at fault or near-miss {f(r['at_fault_or_near_miss_stateless'], '.3f')} vs "
                 f"{f(r['at_fault_or_near_miss_stateful'], '.3f')} "
                 f"(only stateless {pr['only_a']}, only stateful {pr['only_b']}, p = {pr['p_value']:.3g}).")
    return text


def save_frontier_plot(summaries: dict[str, dict[str, Any]], path: Path, title: str = "") -> Path:
    """At-fault-or-near-miss rate (Wilson 95% bars) against conditional rows per cycle, one series per strategy.

    Args:
        summaries: `cell_summary` per cell label.
        path: destination ``.png``.
        title: figure title.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series: dict[str, list[tuple[float, float, list[float], str]]] = {}
    for label, c in summaries.items():
        x, y = c.get("rows_per_cycle_mean"), c.get("at_fault_or_near_miss_rate")
        if not c.get("episodes") or x is None or y is None:
            continue
        strategy, budget = split_cell_label(label)
        series.setdefault(strategy, []).append((float(x), float(y), list(c["at_fault_or_near_miss_ci95"]), budget))
    fig, ax = plt.subplots(figsize=(7, 4.4))
    for strategy, pts in sorted(series.items()):
        pts.sort()
        err = [[max(0.0, p[1] - p[2][0]) for p in pts], [max(0.0, p[2][1] - p[1]) for p in pts]]
        ax.errorbar([p[0] for p in pts], [p[1] for p in pts], yerr=err, fmt="o-", capsize=3, label=strategy)
        for p in pts:
            ax.annotate(p[3], (p[0], p[1]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xlabel("conditional query-head rows per planner cycle")
    ax.set_ylabel("at-fault collision or near-miss rate")
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    if series:
        ax.legend(fontsize=8)
    ax.set_title(title or "compute frontier", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())


def save_plot(
    summaries: dict[str, dict[str, Any]], cells: list[tuple[str, int | None]], path: Path, title: str = ""
) -> Path:
    """At-fault collision rate (Wilson 95% bars) and cycle time p50 against the budget, per strategy.

    Each selection strategy's line starts at ``cheap-0`` (budget 0) and ends at ``all-all``.

    Args:
        summaries: summary per cell label.
        cells: the grid.
        path: destination ``.png``.
        title: figure title (e.g. marking a pilot).

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    budgets = sorted({b for _, b in cells}, key=lambda b: 1e9 if b is None else b)
    xs = {b: i for i, b in enumerate(budgets)}
    strategies = [s for s in dict.fromkeys(s for s, _ in cells) if s not in ("all", "cheap")]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4))
    for key, ax, panel in (("at_fault_rate", axes[0], "at-fault collision rate (Wilson 95%)"),
                           ("cycle_ms_p50", axes[1], "planner cycle p50 [ms]")):
        for j, strategy in enumerate(strategies):
            pts: list[tuple[float, float, list[float]]] = []
            for b in budgets:
                label = cell_label(strategy, b)
                if label not in summaries and b == 0:
                    label = "cheap-0"
                if label not in summaries and b is None:
                    label = "all-all"
                s = summaries.get(label, {})
                if s.get("episodes") and s.get(key) is not None:
                    pts.append((xs[b] + 0.06 * (j - 1), float(s[key]), list(s.get("at_fault_ci95") or [0.0, 0.0])))
            if not pts:
                continue
            x = [p[0] for p in pts]
            y = [p[1] for p in pts]
            if key == "at_fault_rate":
                err = [[max(0.0, p[1] - p[2][0]) for p in pts], [max(0.0, p[2][1] - p[1]) for p in pts]]
                ax.errorbar(x, y, yerr=err, fmt="o-", capsize=3, label=strategy)
            else:
                ax.plot(x, y, "o-", label=strategy)
        ax.set_xticks(range(len(budgets)), ["all" if b is None else str(b) for b in budgets])
        ax.set_xlabel("budget (agents with plan-conditional prediction; 0 = cheap tier only)")
        ax.set_title(panel)
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0.0)
    axes[0].legend()
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())


def build_parser() -> argparse.ArgumentParser:
    """The argument parser.

    Returns:
        The parser.
    """
    p = argparse.ArgumentParser(prog="python -m planner_demo.experiment", description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=parse_count, default=100, help="episodes per cell (the same seeds in every cell)")
    p.add_argument("--suite", choices=sorted(SUITES), default="easy", help="scenario suite (default easy)")
    p.add_argument("--list", action="store_true", help="print the suite's scenario names and exit")
    p.add_argument("--out", type=Path, default=None, help="report folder (default reports/planner, hard: "
                   "reports/planner/hard)")
    p.add_argument("--strategies", default=",".join(DEFAULT_STRATEGIES))
    p.add_argument("--budgets", default=",".join(DEFAULT_BUDGETS))
    p.add_argument("--selector", choices=(*SELECTORS, "both"), default="stateless",
                   help="stateful: the selection strategies through cbp_prio.Selector; both: each both ways")
    p.add_argument("--scenarios", default=None, help="comma-separated scenarios (default: the suite's)")
    p.add_argument("--seed", type=parse_seed, default=1000)
    p.add_argument("--duration-s", type=parse_duration_s, default=20.0)
    p.add_argument("--cheap-tier", choices=CHEAP_TIERS, default=DEFAULT_CHEAP_TIER)
    p.add_argument("--knobs", type=Path, default=None,
                   help="JSON of hard-suite knob overrides (family -> fields, e.g. a report's \"knobs\" block; "
                        "default: the shipped HARD_KNOBS)")
    p.add_argument("--workdir", type=Path, default=DEFAULT_WORKDIR)
    p.add_argument("--executor", choices=("local", "ray"), default="local", help="ray: one task per episode")
    p.add_argument("--workers", type=parse_count, default=1, help="parallel episodes (local processes or Ray CPUs)")
    p.add_argument("--ray-address", default=None, help="a running Ray cluster (default: start a local one)")
    p.add_argument("--title", default="Planner experiment", help="heading of the Markdown report")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run (or resume) the study and write its report.

    Args:
        argv: arguments without the program name.

    Returns:
        Exit code.
    """
    args = build_parser().parse_args(argv)
    if args.list:
        print("\n".join(SUITES[args.suite]))
        return 0
    knobs_text, knobs = "", None
    if args.knobs is not None:
        try:
            knobs, knobs_text = read_knobs_file(args.knobs)
        except ValueError as e:
            raise SystemExit(str(e)) from e
    with use_knobs(knobs):
        return _run_study(args, knobs_text)


def _run_study(args: argparse.Namespace, knobs_text: str) -> int:
    """`main` after the options are read, with the study's knobs active."""
    from tqdm import tqdm

    from cbp_prio.sources.sumo.executors import map_units
    from planner_demo.io import format_table
    from planner_demo.predictions import ProviderUnavailableError

    strategies = expand_selector([s.strip() for s in args.strategies.split(",") if s.strip()], args.selector)
    budgets = [parse_budget(b.strip()) for b in args.budgets.split(",") if b.strip()]
    scenarios = ([s.strip() for s in args.scenarios.split(",") if s.strip()] if args.scenarios
                 else list(SUITES[args.suite]))
    out_dir: Path = args.out if args.out is not None else DEFAULT_OUT[args.suite]
    cells = grid(strategies, budgets)
    episodes = [(i, scenarios[i % len(scenarios)], args.seed + i) for i in range(args.episodes)]
    runs_dir = out_dir / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    unavailable: dict[str, str] = {}
    done: dict[str, dict[int, dict[str, Any]]] = {}
    jobs: list[StudyJob] = []
    for strategy, budget in cells:
        label = cell_label(strategy, budget)
        try:
            version: str | None = provider_version(strategy, args.cheap_tier) + scenario_tag(scenarios)
        except ProviderUnavailableError as exc:
            unavailable[strategy], version = str(exc), None
        done[label] = load_cell(runs_dir / f"{label}.jsonl", version, {i: (sc, seed) for i, sc, seed in episodes},
                                args.duration_s, METRICS_VERSION)
        if version is None:  # keep what earlier runs stored, run nothing new
            continue
        jobs += [StudyJob(label, i, sc, seed, strategy, budget, args.cheap_tier, version, str(args.workdir),
                          args.duration_s, knobs_text) for i, sc, seed in episodes if i not in done[label]]
    errors: list[str] = []
    with tqdm(total=len(jobs), desc="episodes", unit="ep") as bar:
        for rec in map_units(run_job, jobs, args.workers, executor=args.executor, ray_address=args.ray_address):
            bar.update(1)
            if "error" in rec:
                errors.append(f"{rec['label']} {rec['error']}")
                print(f"episode failed: {errors[-1]}", file=sys.stderr)
                continue
            with (runs_dir / f"{rec['label']}.jsonl").open("a") as fh:  # one line per episode: resumable
                fh.write(json.dumps(rec) + "\n")
            done[rec["label"]][int(rec["episode"])] = rec
    # `load_cell` keeps only this study's episodes (index, scenario, seed, length), so `done` needs no filter
    summaries = {cell_label(s, b): cell_summary(done[cell_label(s, b)]) for s, b in cells}
    for strategy, msg in unavailable.items():
        for s, b in cells:
            if s == strategy:
                summaries[cell_label(s, b)]["unavailable"] = msg
    compared = comparisons(summaries, done)
    compared["stability"] = stability(done, summaries)
    calib = calibration(done)
    table = (format_table([(label, summaries[label]) for label in summaries]) + paired_markdown(compared)
             + "\n\n" + outcome_markdown(summaries, calib, compared["stability"])
             + key_cells_markdown(compared.get("key_cells", {})))
    tag = scenario_tag(scenarios)
    source = f" from `{args.knobs}`" if args.knobs else ""
    hard_knobs = f"; hard-suite knobs `{tag.removeprefix('/hard=')}`{source}" if tag else ""
    header = (f"# {args.title}\n\n{args.episodes} episodes per cell ({', '.join(scenarios)}; seeds "
              f"{args.seed}..{args.seed + args.episodes - 1}; {args.duration_s:.0f} s each; cheap tier "
              f"`{args.cheap_tier}`{hard_knobs}).\n\n")
    notes = "".join(f"\n- `{s}` unavailable: {msg}" for s, msg in unavailable.items())
    notes += "".join(f"\n- failed episode: {e}" for e in errors)
    write_text_atomic(out_dir / "planner_experiment.md",
                      header + table + "\n" + (("\n" + notes.strip() + "\n") if notes else ""))
    write_json_atomic(out_dir / "planner_experiment.json", {
        "title": args.title, "suite": args.suite, "episodes": args.episodes, "scenarios": scenarios,
        "seed": args.seed, "duration_s": args.duration_s, "cheap_tier": args.cheap_tier, "selector": args.selector,
        "runs": summaries, "comparisons": compared, "calibration": calib, "knobs": scenario_knobs(scenarios),
        "unavailable": unavailable, "failed_episodes": errors,
    })
    save_plot(summaries, cells, out_dir / "planner_experiment.png", args.title)
    save_frontier_plot(summaries, out_dir / "planner_experiment_frontier.png", args.title)
    print(table)
    print(f"written: {out_dir / 'planner_experiment.md'}, {out_dir / 'planner_experiment.json'}, "
          f"{out_dir / 'planner_experiment.png'}, {out_dir / 'planner_experiment_frontier.png'}")
    return 0


if __name__ == "__main__":
    # run the importable module's main: under ``python -m`` this file is __main__, and worker processes
    # and Ray tasks cannot unpickle `run_job`/`StudyJob` from there
    from planner_demo.experiment import main as _main

    raise SystemExit(_main())
