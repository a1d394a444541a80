"""The report's targets and its Markdown page, both computed from the results dict alone.

`evaluate_targets` states each of the report's four targets (early fusion beats the non-conditional model,
Spearman(MI, ΔwADE) > 0.3, and two pruning targets) as met or not with its numbers; `render_page` turns
the results (the content of ``results.json``) into ``README.md``, so the page can be regenerated from the
JSON without rerunning the model.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final

TABLE1_ROWS: Final = (
    ("none", "Non-conditional"),
    ("early", "Early fusion"),
    ("late", "Late fusion"),
    ("early_late", "Early + late fusion"),
)
FUSION_TARGET: Final = 0.10
"""Early fusion must have at least this much lower wADE^6 than the non-conditional model."""
SPEARMAN_TARGET: Final = 0.3
CONTEXT_FROM_N: Final = 3
MI_BEATS_DISTANCE_UP_TO: Final = 4


def _f(x: Any, digits: int = 3) -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return "n/a"
    return "n/a" if not math.isfinite(v) else f"{v:.{digits}f}"


def _target(name: str, met: bool | None, value: str, detail: str) -> dict[str, Any]:
    return {"name": name, "met": met, "value": value, "detail": detail}


def evaluate_targets(results: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The four targets, each met / not met / not measurable, with the numbers behind it.

    Args:
        results: the report's results (keys ``table1``, ``pairs``, ``spearman``, ``pruning``).

    Returns:
        One dict per target: ``name``, ``met`` (True, False or None when not measurable),
        ``value`` (the measured number as text) and ``detail``.
    """
    return [_fusion_target(results), _spearman_target(results), *_pruning_targets(results.get("pruning"))]


def _fusion_target(results: Mapping[str, Any]) -> dict[str, Any]:
    """Early fusion vs the non-conditional model (Table I), or why it cannot be judged."""
    name = "early fusion >= 10% lower wADE^6 than non-conditional (Table I)"
    table = results.get("table1")
    if table and "early" in table and "none" in table:
        early = float(table["early"]["conditional"]["wade6"])
        none = float(table["none"]["conditional"]["wade6"])
        red = 1.0 - early / none
        return _target(
            name,
            red >= FUSION_TARGET,
            f"{100 * red:.1f}%",
            f"early fusion {early:.3f} m vs non-conditional {none:.3f} m (the early-fusion model's own "
            f"marginal: {_f(table['early'].get('marginal', {}).get('wade6'))} m)",
        )
    red = results.get("pairs", {}).get("conditional_wade6_reduction")
    return _target(
        name,
        None,
        "Table I missing",
        f"{results.get('table1_source', 'reports/table1.json')} not found; the shipped model's own "
        "conditional vs marginal wADE^6 "
        f"reduction on the report's pairs is {_f(100 * red if red is not None else None, 1)}% "
        "(not the Table I comparison of two models)",
    )


def _spearman_target(results: Mapping[str, Any]) -> dict[str, Any]:
    """Rank correlation of MI with ΔwADE over all pairs."""
    rho = results.get("spearman", {}).get("mi_delta_wade")
    return _target(
        "Spearman(MI, ΔwADE) > 0.3",
        None if rho is None or not math.isfinite(float(rho)) else float(rho) > SPEARMAN_TARGET,
        _f(rho),
        f"over {results.get('pairs', {}).get('count', 0):,} (query, target) pairs",
    )


def _pruning_targets(pruning: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """The two pruning targets (MI context no worse than everything; MI beats distance when removing)."""
    if not (pruning and pruning.get("scenes", 0) > 0):
        return [_target("pruning targets", None, "no scene qualified", "see the pruning section")]
    out = []
    budgets = list(pruning["budgets"])
    ctx = pruning["context"].get("mi")
    if ctx is not None:
        rows = [(n, m, s) for n, m, s in zip(budgets, ctx["mean"], ctx["se"], strict=True) if n >= CONTEXT_FROM_N]
        ok = all(math.isfinite(m) and m <= 2.0 * (s if math.isfinite(s) else 0.0) for _, m, s in rows)
        strict = all(math.isfinite(m) and m <= 0.0 for _, m, _ in rows)
        worst = max(rows, key=lambda r: r[1]) if rows else (0, float("nan"), float("nan"))
        out.append(
            _target(
                "context with the top >= 3 MI agents no worse than predicting everything",
                ok,
                f"worst N={worst[0]}: {_f(worst[1])} ± {_f(worst[2])} m",
                "met = for every N >= 3 the mean ego ΔwADE (kept as context minus full) is <= 0 or within "
                f"2 standard errors of 0; strictly <= 0 for all N >= 3: {'yes' if strict else 'no'}",
            )
        )
    rem = pruning["removed"]
    if "mi" in rem and "distance" in rem:
        idx = [i for i, n in enumerate(budgets) if n <= MI_BEATS_DISTANCE_UP_TO]
        mi = [rem["mi"]["mean"][i] for i in idx]
        dist = [rem["distance"]["mean"][i] for i in idx]
        wins = [a < b for a, b in zip(mi, dist, strict=True)]
        text = ", ".join(f"N={budgets[i]}: {_f(a)} vs {_f(b)}" for i, a, b in zip(idx, mi, dist, strict=True))
        ctx_all = pruning["context"]
        if "mi" in ctx_all and "distance" in ctx_all:
            ctx_wins = sum(ctx_all["mi"]["mean"][i] < ctx_all["distance"]["mean"][i] for i in idx)
            text += f"; kept as context (Fig. 4b) MI wins {ctx_wins}/{len(idx)}"
        out.append(
            _target(
                "MI beats distance for N up to 4 (agents removed, Fig. 4a)",
                all(wins) if wins else None,
                f"{sum(wins)}/{len(wins)} budgets",
                f"mean ego ΔwADE [m], MI vs distance: {text}",
            )
        )
    return out


def table1_markdown(table: Mapping[str, Any]) -> str:
    """The paper's Table I as Markdown, from ``cbp-prio fusion-table``'s JSON.

    Args:
        table: fusion variant (``none``, ``early``, ``late``, ``early_late``) → evaluation summary
            (`cbp_prio.model.evaluate.summarise`); missing variants are left out; any other key is an
            extra run (``fusion-table --extra LABEL=RUN``) shown after the variants under its key.

    Returns:
        One row per run (its prediction given the query's ground truth; for the non-conditional
        model that is its marginal) and a constant-velocity row, ± standard errors; where the
        summary has them, the evaluation's controls: the gain over the run's own marginal with the
        true query and with the wrong-query control (``conditional_shuffled``: another agent's true
        future) and the gain on leader/follower + crossing pairs.
    """
    lines = [
        "| Method | wADE^6 (m) | minADE^6 (m) | minFDE^6 (m) | miss rate @2 m | gain: true / wrong query "
        "| gain: leader/follower + crossing | pairs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    labels = dict(TABLE1_ROWS)
    keys = [key for key, _ in TABLE1_ROWS if key in table] + [key for key in table if key not in labels]
    cv = next(iter(table.values())).get("constant_velocity") if table else None
    rows: list[tuple[str, Mapping[str, Any], Mapping[str, Any] | None]] = [
        (labels.get(key, key), table[key]["conditional"], table[key]) for key in keys
    ]
    if cv:
        rows.append(("Constant velocity", cv, None))
    for label, c, summary in rows:
        lines.append(
            f"| {label} | {_f(c.get('wade6'))} ± {_f(c.get('wade6_se'), 4)} | {_f(c.get('minade6'))} ± "
            f"{_f(c.get('minade6_se'), 4)} | {_f(c.get('minfde6'))} | {_f(c.get('miss_rate'))} | "
            f"{_gains(summary)} | {_pair_type_gain(summary)} | {c.get('pairs', '')} |"
        )
    return "\n".join(lines) + "\n"


def _percent(x: Any) -> str:
    text = _f(None if x is None else 100 * float(x), 1)
    return text if text == "n/a" else f"{text} %"


def _gains(summary: Mapping[str, Any] | None) -> str:
    """'true % / wrong %' conditional wADE^6 reduction vs the run's marginal, '–' for baselines."""
    if summary is None or "conditional_wade6_reduction" not in summary:
        return "–"
    return (
        f"{_percent(summary['conditional_wade6_reduction'])} / "
        f"{_percent(summary.get('conditional_shuffled_wade6_reduction'))}"
    )


def _pair_type_gain(summary: Mapping[str, Any] | None) -> str:
    pair = (summary or {}).get("by_pair_type", {}).get("leader_follower+crossing")
    return "–" if not pair else f"{_percent(pair.get('conditional_wade6_reduction'))} ({pair.get('pairs')} pairs)"


def _table1(table: Mapping[str, Any] | None, source: str | None) -> list[str]:
    if not table:
        return [
            f"`{source}` was not found. Produce it with "
            "`cbp-prio fusion-table --data data/test --runs runs/table1 --out reports/table1` "
            "(trains nothing; evaluates the four fusion runs) and rerun the report.",
            "",
        ]
    lines = table1_markdown(table).splitlines()
    lines += [
        "",
        f"From `{source}` (written by `cbp-prio fusion-table`; not recomputed here). Each row is that "
        "variant's prediction of the target given the query's ground truth (the non-conditional model "
        "ignores the query, so its row is its marginal), averaged over (query, target) vehicle pairs ± "
        "standard error.",
        "",
    ]
    return lines


def _pruning_table(pruning: Mapping[str, Any], mode: str) -> list[str]:
    budgets = pruning["budgets"]
    lines = ["| strategy | " + " | ".join(f"N={n}" for n in budgets) + " |", "|---" * (len(budgets) + 1) + "|"]
    for s in pruning["strategies"]:
        r = pruning[mode][s]
        cells = [f"{_f(m)} ± {_f(e)}" for m, e in zip(r["mean"], r["se"], strict=True)]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return lines


def _example_lines(examples: Sequence[Mapping[str, Any]]) -> list[str]:
    lines = []
    for ex in examples:
        lines += [
            f"**{ex['label']}** — scene `{ex['scene']}`, query {ex['query_id']}"
            f"{' (ego)' if ex.get('query_is_ego') else ''} → target {ex['target_id']}"
            f"{' (ego)' if ex.get('target_is_ego') else ''}: "
            f"MI {_f(ex['mi'])} nats, KL given truth {_f(ex['kl_gt'])} nats, wADE marginal "
            f"{_f(ex['wade_marginal'], 2)} m → conditional {_f(ex['wade_conditional'], 2)} m "
            f"(ΔwADE {_f(ex['delta_wade'], 2)} m), distance {_f(ex['distance_m'], 1)} m.",
            "",
            f"![{ex['label']}]({ex['figure']})",
            "",
        ]
    return lines


def render_page(results: Mapping[str, Any]) -> str:
    """The Markdown page of the report: one section function per heading, in page order.

    Args:
        results: the content of ``results.json`` (targets included).

    Returns:
        The page.
    """
    lines: list[str] = []
    for section in PAGE_SECTIONS:
        lines += section(results)
    return "\n".join(lines)


def _header_section(results: Mapping[str, Any]) -> list[str]:
    """Title, how and when the page was made, and what model, data and pairs it covers."""
    data = results["data"]
    model = results["model"]
    pairs = results["pairs"]
    rt = results["runtime_s"]
    return [
        "# The paper's Results on our data",
        "",
        "Generated by `" + results["command"] + "` "
        f"at {results['generated_utc']} in {_f(rt.get('total'), 0)} s "
        f"(pairs {_f(rt.get('pairs'), 0)} s, pruning {_f(rt.get('pruning'), 0)} s, "
        f"figures {_f(rt.get('figures'), 0)} s; {results.get('machine', '')}). Every number is in "
        "[`results.json`](results.json); the pair scores are in [`pairs.csv.gz`](pairs.csv.gz).",
        "",
        f"- **Model:** `{model['dir']}`, version `{model['version']}` (ONNX runtime, no torch)"
        + (f"; trained as {model['run']}." if model.get("run") else "."),
        f"- **Data:** `{data['dir']}`, {data['scenes_used']:,} of {data['scenes_available']:,} held-out "
        f"scenes (`--max-scenes {data['max_scenes']}`, spread evenly over the {data['num_shards']} shards "
        "— one network kind each — and evenly within each shard).",
        f"- **Pairs:** per scene up to {results['config']['pairs']['max_queries']} query vehicles with a fully "
        f"known future (nearest the ego first) × the {results['config']['pairs']['max_targets']} nearest other "
        f"vehicles with a known future: {pairs['count']:,} (query, target) pairs in {pairs['scenes']:,} scenes. "
        "MI: the query's top-6 marginal modes as queries, weighted by their probabilities; KL: given the "
        "query's ground truth; both with the `stratified_cv` estimator, "
        f"{results['config']['pairs']['num_samples']} samples, seeded per scene. All rows of a query's call "
        "predict the same agents (query excluded, as in training), so marginal vs conditional differ only in "
        "the query.",
        "",
    ]


def _targets_section(results: Mapping[str, Any]) -> list[str]:
    """The targets table (from `evaluate_targets`)."""
    lines = ["## Targets", "", "| target | measured | met | how |", "|---|---|---|---|"]
    for t in results["targets"]:
        met = {True: "**yes**", False: "**no**", None: "not measured"}[t["met"]]
        lines.append(f"| {t['name']} | {t['value']} | {met} | {t['detail']} |")
    return lines


def _table1_section(results: Mapping[str, Any]) -> list[str]:
    """Table I (from fusion-table's JSON) and the shipped model's own conditional vs marginal wADE."""
    pairs = results["pairs"]
    return [
        "",
        "## Table I: conditional behaviour prediction",
        "",
        *_table1(results.get("table1"), results.get("table1_source")),
        "The shipped model on the report's pairs (target's prediction given the query's ground truth vs "
        f"its marginal, same model): wADE^6 {_f(pairs['wade_conditional']['mean'])} ± "
        f"{_f(pairs['wade_conditional']['se'], 4)} m vs {_f(pairs['wade_marginal']['mean'])} ± "
        f"{_f(pairs['wade_marginal']['se'], 4)} m, a {_f(100 * pairs['conditional_wade6_reduction'], 1)}% "
        f"reduction; minADE^6 {_f(pairs['minade_conditional']['mean'])} vs {_f(pairs['minade_marginal']['mean'])} m.",
        "",
    ]


def _histogram_section(results: Mapping[str, Any]) -> list[str]:
    """Fig. 2: the distribution of MI over the pairs."""
    pairs = results["pairs"]
    return [
        "## Distribution of interactivity scores (Fig. 2)",
        "",
        "![MI histogram](mi_histogram.png)",
        "",
        f"MI over {pairs['count']:,} pairs: median {_f(pairs['mi']['median'], 4)}, "
        f"mean {_f(pairs['mi']['mean'], 4)}, 90th percentile {_f(pairs['mi']['p90'], 4)}, "
        f"99th {_f(pairs['mi']['p99'], 4)}, max {_f(pairs['mi']['max'], 3)} "
        "nats; "
        + (
            f"{pairs['mi']['negative']:,} pairs slightly negative (the estimator is unbiased, not clipped). "
            if pairs["mi"]["negative"]
            else "none negative (the estimator is unbiased and not clipped, so it could be). "
        )
        + f"{_f(100 * pairs.get('mi_share_below_0.1', float('nan')), 1)}% of the pairs score below 0.1 nats and "
        f"{_f(100 * pairs.get('mi_share_above_1', float('nan')), 1)}% above 1 nat. "
        + (
            "As in the paper, most pairs score near zero: strong interactions are rare, which is what makes the "
            "score useful for mining."
            if pairs.get("mi_share_below_0.1", 0.0) >= 0.5
            else "Unlike the paper's histogram, where most pairs score near zero, this model gives every pair at "
            f"least {_f(pairs['mi']['min'], 2)} nats: a query shifts every target's prediction somewhat, whether "
            "or not the two interact, so only the tail of the distribution (and the ranking) is informative."
        ),
        "",
    ]


def _surprise_section(results: Mapping[str, Any]) -> list[str]:
    """Fig. 3: rank correlations of MI and KL with ΔwADE, and the percentile bands."""
    pairs = results["pairs"]
    sp = results["spearman"]
    lines = [
        "## Interactivity predicts surprise (Fig. 3)",
        "",
        "![Delta wADE vs MI and KL percentiles](delta_wade_bands.png)",
        "",
        f"Spearman rank correlation over all pairs: MI vs ΔwADE **{_f(sp['mi_delta_wade'])}**, KL (given the "
        f"query's ground truth) vs ΔwADE **{_f(sp['kl_delta_wade'])}**, MI vs ΔLL {_f(sp['mi_delta_ll'])}, "
        f"MI vs KL {_f(sp['mi_kl'])}, MI vs current distance {_f(sp.get('mi_distance'))}; with the ego as "
        "query only, MI vs ΔwADE "
        f"{_f(sp.get('ego_query_mi_delta_wade'))} ({pairs.get('ego_query_pairs', 0):,} pairs). Cross-check: "
        "for the ego as query these MI values agree with the scores of `cbp_prio.select` computing the same "
        "MI (marginal-head reference, the sampled estimator; it predicts all candidates, not the 20 nearest) "
        f"with Spearman {_f(sp.get('ego_query_mi_vs_select'))}. "
        f"Pairs are binned into {len(results['bands']['mi']['count'])} equal-count "
        "bins of score percentile; shaded: 10-90th, 20-80th, 30-70th and 40-60th percentiles of ΔwADE in each "
        "bin, black the median, red dashed the mean. ΔwADE > 0: the query's future made the target's "
        "prediction better.",
        "",
    ]
    mean_mi, mean_kl = results["bands"]["mi"]["mean"], results["bands"]["kl"]["mean"]
    if mean_mi:
        lines += [
            f"Mean ΔwADE in the lowest MI bin {_f(mean_mi[0])} m, in the highest {_f(mean_mi[-1])} m; "
            f"lowest KL bin {_f(mean_kl[0])} m, highest {_f(mean_kl[-1])} m.",
            "",
        ]
    return lines


def _pruning_section(results: Mapping[str, Any]) -> list[str]:
    """Fig. 4: the pruning experiment (removed / kept as context) and the selection example."""
    pruning = results.get("pruning")
    lines = ["## Selecting salient agents: pruning (Fig. 4)", ""]
    if not (pruning and pruning.get("scenes", 0) > 0):
        return [*lines, "No scene qualified for the pruning experiment.", ""]
    lines += [
        "![Agent pruning](pruning.png)",
        "",
        f"{pruning['scenes']} scenes whose ego future is fully known and which have at least "
        f"{pruning['min_candidates']} other agents ({pruning['skipped']} others skipped). Each strategy "
        "(`cbp_prio.select`) ranks the other agents once; the top N are kept. Bars: the ego's marginal "
        "wADE^6 in the pruned setting minus in the full scene, where the model predicts the "
        f"{pruning['full_predicted']} agents nearest the ego (as in training and the paper); ± standard "
        "error; below zero = better than the full scene. Full-scene ego wADE^6: "
        f"{_f(pruning['baseline_wade6']['mean'])} ± {_f(pruning['baseline_wade6']['se'])} m.",
        "",
        "- **(a) removed:** a new scene with only the ego and the N agents is encoded and all are predicted.",
        "- **(b) context:** the full scene is encoded (all agents are encoder context), and the ego is "
        "predicted *jointly with the N agents only*, so the query head's GNN refinement sees just them. "
        "Predicting the ego alone would make every strategy identical (the encoder sees everything either "
        'way); predicting the N agents with it is what separates "kept as context" from "predicted".',
        "",
        "(a) removed [m]:",
        "",
        *_pruning_table(pruning, "removed"),
        "",
        "(b) context [m]:",
        "",
        *_pruning_table(pruning, "context"),
        "",
    ]
    ex = results.get("selection_example")
    if ex:
        lines += [
            f"Scene `{ex['scene']}`: the {ex['budget']} agents chosen by MI (left) and by distance (right), with "
            "their marginal predictions (the paper's pruning example).",
            "",
            f"![selection example]({ex['figure']})",
            "",
        ]
    return lines


def _mined_section(results: Mapping[str, Any]) -> list[str]:
    """Figs. 5-6: the mined pairs and the correlated-not-causal example."""
    ex = results["examples"]
    lines = [
        "## Mined examples (Figs. 5-6)",
        "",
        "Left: the target's marginal prediction; right: given the query's ground-truth future (solid green). "
        "Target predictions dashed cyan (opacity = mode probability), target ground truth dotted black. "
        "Found by ranking all pairs (the same ranking `cbp-prio mine` writes).",
        "",
        *_example_lines(ex["pairs"]),
        "### Correlated, not causal",
        "",
        f"Rule: {ex['correlated_rule']}.",
        "",
    ]
    if not ex.get("correlated"):
        return [*lines, f"No pair matched the rule ({ex['correlated_candidates']} candidates).", ""]
    return [
        *lines,
        f"{ex['correlated_candidates']:,} pairs match the rule; the one with the highest MI is drawn. "
        "Side by side at a light and changing speed together, the two vehicles most likely react to the "
        "light rather than to each other, yet a query on one shifts the prediction of the other: the CBP "
        "model cannot tell correlation from causation (paper, Challenges).",
        "",
        *_example_lines([ex["correlated"]]),
    ]


def _av2_section(results: Mapping[str, Any]) -> list[str]:
    """The Argoverse 2 fixture: MI vs distance selections side by side."""
    av2 = results.get("av2")
    lines = ["## A real scene: the Argoverse 2 fixture", ""]
    if not (av2 and av2.get("figure")):
        return [*lines, f"Not drawn: {av2.get('skipped', 'fixture not found') if av2 else 'fixture not found'}.", ""]
    lines += [
        f"Scenario `{av2['scenario']}`: {av2['agents']} agents ({av2['agents_seen']} seen by the model at the "
        f"current step). Top {av2['budget']} by MI (left) and by distance (right), with their marginal "
        "predictions (AV2 has a 6 s future and no traffic-light states).",
        "",
        f"![AV2 selection]({av2['figure']})",
        "",
        "| rank | MI pick | its MI [nats] | its distance [m] | distance pick | its distance [m] | its MI [nats] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r, (a, b) in enumerate(zip(av2["mi"], av2["distance"], strict=True), start=1):
        lines.append(
            f"| {r} | {a['name']} | {_f(a['mi'], 4)} | {_f(a['distance_m'], 1)} | {b['name']} | "
            f"{_f(b['distance_m'], 1)} | {_f(b['mi'], 4)} |"
        )
    return [
        *lines,
        "",
        f"Overlap of the two selections: {av2['overlap']} of {av2['budget']}. Ego marginal wADE^6 over the "
        f"known 6 s: {_f(av2.get('ego_wade6'), 2)} m.",
        "",
    ]


def _reproduce_section(results: Mapping[str, Any]) -> list[str]:
    """The commands that regenerate the page and the mined sets."""
    return [
        "## Reproduce",
        "",
        "```",
        results["command"],
        "cbp-prio mine --data data/test --top 10 --out reports/mined          # whole set, pictures of the top 10",
        "cbp-prio mine --data data/test --top 10 --out part0 --shards 0,1,2   # one machine's share",
        "cbp-prio mine --merge part0 part1 --data data/test --top 10 --out reports/mined",
        "```",
        "",
    ]


PAGE_SECTIONS: Final[tuple[Callable[[Mapping[str, Any]], list[str]], ...]] = (
    _header_section,
    _targets_section,
    _table1_section,
    _histogram_section,
    _surprise_section,
    _pruning_section,
    _mined_section,
    _av2_section,
    _reproduce_section,
)
"""The page's sections in order; each maps the results dict to its Markdown lines."""
