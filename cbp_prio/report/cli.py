"""``cbp-prio report``: the paper's Results section redone on our data, as one Markdown page with figures.

Writes into ``--out`` (default ``reports/paper``): ``README.md``, ``results.json`` (every number on
the page), ``pairs.csv.gz`` (every scored pair) and the PNG figures. Runs on the ONNX runtime only.

One pass over ``--max-scenes`` held-out scenes (spread over the shards) scores every (query, target)
pair (`cbp_prio.report.pairs`) and runs the pruning experiment (`cbp_prio.report.pruning`); then the
statistics, the figures, the mined examples, the Argoverse 2 fixture, Table I (read from the JSON of
``cbp-prio fusion-table``) and the targets.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

HELP: Final = "the paper's Results on our data: README.md + figures + results.json (ONNX runtime)"
DEFAULT_MAX_SCENES: Final = 600
"""Scenes used by default (as `cbp-prio fusion-table` for Table I; about 3 minutes on two CPU cores)."""
DEFAULT_AV2: Final = (
    Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
)
"""The Argoverse 2 sample scenario beside the repository (``../shared/fixtures/av2/...``)."""
AV2_BUDGET: Final = 5
SELECTION_EXAMPLE_BUDGET: Final = 4
FULL_PREDICTED: Final = 20


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument("--data", required=True, help="held-out sharded data folder (with ground truth)")
    parser.add_argument("--model", default=None, help="models folder (default: the shipped models/)")
    parser.add_argument("--out", default="reports/paper", help="output folder (default reports/paper)")
    parser.add_argument(
        "--max-scenes",
        type=int,
        default=DEFAULT_MAX_SCENES,
        help=f"scenes used, spread over the shards (default {DEFAULT_MAX_SCENES}; 0 = all)",
    )
    parser.add_argument("--table1", default="reports/table1.json", help="Table I JSON of `cbp-prio fusion-table`")
    parser.add_argument("--av2", default=str(DEFAULT_AV2), help="Argoverse 2 scenario folder drawn at the end")
    parser.add_argument("--max-queries", type=int, default=6, help="query vehicles per scene (nearest the ego)")
    parser.add_argument("--max-targets", type=int, default=20, help="targets predicted per query")
    parser.add_argument("--pruning-scenes", type=int, default=None, help="cap on scenes of the pruning experiment")
    parser.add_argument("--examples", type=int, default=2, help="pairs drawn per ranking (MI, ΔwADE)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the MI / KL estimates")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _summary(values: np.ndarray) -> dict[str, Any]:
    from cbp_prio.metrics import mean_and_se

    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    m, se = mean_and_se(v)
    if v.size == 0:
        return {
            "mean": m,
            "se": se,
            "median": float("nan"),
            "p90": float("nan"),
            "p99": float("nan"),
            "max": float("nan"),
            "min": float("nan"),
            "negative": 0,
        }
    return {
        "mean": m,
        "se": se,
        "median": float(np.median(v)),
        "p90": float(np.percentile(v, 90)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
        "min": float(v.min()),
        "negative": int((v < 0).sum()),
    }


def _nan_back(obj: Any) -> Any:
    """Inverse of `cbp_prio.io_utils.json_safe` for rendering: None inside number lists back to NaN."""
    if isinstance(obj, dict):
        return {k: _nan_back(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [float("nan") if v is None else _nan_back(v) for v in obj]
    return obj


def _example_dict(row: dict[str, Any], label: str, figure: str, ego_id: int) -> dict[str, Any]:
    keep = (
        "scene",
        "query_id",
        "target_id",
        "query_is_ego",
        "mi",
        "kl_gt",
        "wade_marginal",
        "wade_conditional",
        "delta_wade",
        "distance_m",
        "lateral_m",
        "longitudinal_m",
        "heading_diff_deg",
        "final_heading_diff_deg",
        "query_signal",
        "target_signal",
        "query_speed_change_mps",
        "target_speed_change_mps",
    )
    out = {k: row[k] for k in keep}
    out.update(label=label, figure=figure, target_is_ego=int(row["target_id"]) == int(ego_id))
    return out


def _av2_section(predictor: Any, path: Path, out_dir: Path) -> dict[str, Any]:
    """Selections (MI vs distance) on the AV2 fixture, drawn; a dict for results.json."""
    from cbp_prio import metrics
    from cbp_prio.report.figures import selection_figure
    from cbp_prio.selection import select

    if not path.is_dir():
        return {"skipped": f"{path} not found"}
    try:
        from cbp_prio.sources.av2 import load_scenario

        scene = load_scenario(path)
    except ImportError as e:
        return {"skipped": f"cannot read AV2 ({e}; install the 'av2' extra)"}
    sel = {s: select(scene, AV2_BUDGET, strategy=s, predictor=predictor) for s in ("mi", "distance")}
    names: dict[int, str] = {}
    if scene.id_names is not None:
        names = {int(i): str(n) for i, n in zip(scene.ids, scene.id_names, strict=True)}
    enc = predictor.encode(scene)
    xy = enc.features.agent_xy.astype(np.float64)
    dist = {int(i): float(np.linalg.norm(xy[k] - xy[0])) for k, i in enumerate(enc.ids.tolist())}
    mi_scores = sel["mi"].scores

    def rows(s: str) -> list[dict[str, Any]]:
        return [
            {
                "id": int(i),
                "name": names.get(int(i), str(int(i))),
                "mi": float(mi_scores.get(int(i), float("nan"))),
                "distance_m": dist.get(int(i), float("nan")),
            }
            for i in sel[s].selected_ids.tolist()
        ]

    fig = selection_figure(
        scene,
        [
            (f"top {AV2_BUDGET} by MI", sel["mi"].selected_ids.tolist(), sel["mi"].marginals),
            (f"top {AV2_BUDGET} by distance", sel["distance"].selected_ids.tolist(), sel["distance"].marginals),
        ],
        out_dir / "av2_selection.png",
        f"Argoverse 2 scenario {path.name}: agents selected for prediction (ego red, selected orange)",
        view_radius_m=55.0,
    )
    ego_wade = float("nan")
    f = enc.features
    if f.future_xy is not None and f.future_valid is not None and f.future_valid[0].any():
        full = np.arange(min(enc.num_agents, FULL_PREDICTED), dtype=np.int64)  # as the pruning's full scene
        g = predictor.marginal(enc, full)
        ego_wade = float(metrics.weighted_ade(g[0], f.future_xy[0], f.future_valid[0]))
    return {
        "scenario": path.name,
        "agents": int(scene.num_agents),
        "agents_seen": int(enc.num_agents),
        "budget": AV2_BUDGET,
        "mi": rows("mi"),
        "distance": rows("distance"),
        "overlap": len(set(sel["mi"].selected_ids.tolist()) & set(sel["distance"].selected_ids.tolist())),
        "ego_wade6": ego_wade,
        "timings_ms": {s: dict(sel[s].timings_ms) for s in sel},
        "figure": fig.name,
    }


@dataclass(frozen=True)
class ReportInputs:
    """What the report reads before scoring: the model, the data index and the scenes to score."""

    predictor: Any
    index: dict[str, Any]
    total: int
    scenes: Iterable[Any]


@dataclass
class ScoredPairs:
    """The one pass over the scenes: the pair table, the pruning summary and side observations.

    Attributes:
        table: every scored (query, target) pair (`cbp_prio.report.pairs.PairTable`).
        pruning: the pruning experiment's running summary (`PruningSummary`).
        overlaps: per pruned scene (overlap of the MI / distance top-k, -agents, scene key).
        cross_check: (this report's ego-query MI, `cbp_prio.select`'s MI) of the same targets.
        timing_s: wall time of the ``pairs`` and ``pruning`` parts [s].
    """

    table: Any
    pruning: Any
    overlaps: list[tuple[int, int, str]] = field(default_factory=list)
    cross_check: list[tuple[float, float]] = field(default_factory=list)
    timing_s: dict[str, float] = field(default_factory=dict)


def run(args: argparse.Namespace) -> int:
    """Produce the report: read, score and prune in one pass, compute the statistics, draw, write.

    Args:
        args: parsed arguments.

    Returns:
        Exit code (2 when the data folder or the model cannot be read, or no pair could be scored).
    """
    from cbp_prio.report.page import evaluate_targets
    from cbp_prio.report.pairs import PairConfig
    from cbp_prio.report.pruning import STRATEGIES as PRUNING_STRATEGIES
    from cbp_prio.report.pruning import PruningConfig
    from cbp_prio.runtime import ModelFileError
    from cbp_prio.selection import available_strategies
    from cbp_prio.sources.shards import ShardError

    t_start = time.perf_counter()
    load_at_start = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    try:
        inputs = load_inputs(args)
    except (ModelFileError, ShardError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    pair_cfg = PairConfig(max_queries=args.max_queries, max_targets=args.max_targets, seed=args.seed)
    runnable = set(available_strategies(inputs.predictor))  # ``fast`` needs a models folder with a fast scorer
    prune_cfg = PruningConfig(seed=args.seed, full_predicted=FULL_PREDICTED,
                              strategies=tuple(s for s in PRUNING_STRATEGIES if s in runnable))
    scored = score_and_prune(inputs, pair_cfg, prune_cfg, args.pruning_scenes, show=not args.no_progress)
    if len(scored.table) == 0:
        print("error: no scene had a query vehicle and another target vehicle with ground truth", file=sys.stderr)
        return 2
    stats = pair_statistics(scored)
    t_fig = time.perf_counter()
    drawn = draw_figures(inputs.predictor, scored, stats, args, pair_cfg)
    timing = {**scored.timing_s, "figures": time.perf_counter() - t_fig}
    scored.table.write_csv(Path(args.out) / "pairs.csv.gz")
    table1_path = Path(args.table1)
    results: dict[str, Any] = {
        **_provenance(args, inputs, pair_cfg, prune_cfg, load_at_start),
        "runtime_s": {**timing, "total": time.perf_counter() - t_start},
        "table1_source": str(table1_path),
        "table1": json.loads(table1_path.read_text()) if table1_path.is_file() else None,
        **stats,
        **drawn,
    }
    results["targets"] = evaluate_targets(results)
    write_report(Path(args.out), results)
    for t in results["targets"]:
        met = {True: "MET", False: "NOT MET", None: "not measured"}[t["met"]]
        print(f"[{met}] {t['name']}: {t['value']} ({t['detail']})")
    print(
        f"wrote {Path(args.out) / 'README.md'} ({len(scored.table):,} pairs, {inputs.total} scenes, "
        f"{results['runtime_s']['total']:.0f} s)"
    )
    return 0


def load_inputs(args: argparse.Namespace) -> ReportInputs:
    """The predictor (``--model`` or the shipped one), the data index and the scenes to score.

    Args:
        args: parsed arguments (``model``, ``threads``, ``data``, ``max_scenes``).

    Returns:
        The inputs.

    Raises:
        ModelFileError: the model folder cannot be loaded.
        ShardError: the data folder's index or shards cannot be read.
    """
    from cbp_prio.report.pairs import iter_scene_refs
    from cbp_prio.runtime import Predictor
    from cbp_prio.sources.shards import load_index

    predictor = Predictor.load(args.model, threads=args.threads) if args.model else Predictor.default(args.threads)
    index = load_index(args.data)
    max_scenes = None if args.max_scenes in (None, 0) else int(args.max_scenes)
    total, scenes = iter_scene_refs(args.data, max_scenes=max_scenes)
    return ReportInputs(predictor, index, total, scenes)


def score_and_prune(
    inputs: ReportInputs, pair_cfg: Any, prune_cfg: Any, pruning_scenes: int | None, show: bool
) -> ScoredPairs:
    """Score every pair of every scene and run the pruning experiment on the same scenes, in one pass.

    Args:
        inputs: from `load_inputs`.
        pair_cfg: `cbp_prio.report.pairs.PairConfig`.
        prune_cfg: `cbp_prio.report.pruning.PruningConfig`.
        pruning_scenes: cap on the scenes of the pruning experiment (None = all).
        show: progress bar.

    Returns:
        The scored pairs, the pruning summary and the cross-check values.
    """
    from cbp_prio.report.mining import score_scenes
    from cbp_prio.report.pruning import PruningSummary, prune_scene

    predictor = inputs.predictor
    scored = ScoredPairs(table=None, pruning=PruningSummary(prune_cfg), timing_s={"pairs": 0.0, "pruning": 0.0})

    def on_scene(ref: Any, scene: Any, pairs: Any) -> None:
        if pruning_scenes is not None and scored.pruning.scenes >= pruning_scenes:
            return
        t0 = time.perf_counter()
        res = prune_scene(predictor, scene, prune_cfg)
        scored.pruning.add(res)
        if res is not None:
            ego = np.asarray(pairs["query_is_ego"], dtype=bool)
            for tid, v in zip(pairs["target_id"][ego].tolist(), pairs["mi"][ego].tolist(), strict=True):
                if int(tid) in res.mi_scores:
                    scored.cross_check.append((float(v), float(res.mi_scores[int(tid)])))
            k = SELECTION_EXAMPLE_BUDGET
            common = set(res.selected["mi"][:k].tolist()) & set(res.selected["distance"][:k].tolist())
            scored.overlaps.append((len(common), -scene.num_agents, ref.key))
        scored.timing_s["pruning"] += time.perf_counter() - t0

    t_pairs = time.perf_counter()
    scored.table = score_scenes(
        predictor, inputs.scenes, inputs.total, pair_cfg, show, on_scene=on_scene, desc="report"
    )
    scored.timing_s["pairs"] = time.perf_counter() - t_pairs - scored.timing_s["pruning"]
    return scored


def pair_statistics(scored: ScoredPairs) -> dict[str, Any]:
    """Summaries, rank correlations, ΔwADE bands and the MI histogram of the scored pairs (no drawing).

    Args:
        scored: from `score_and_prune`.

    Returns:
        ``pairs``, ``spearman``, ``bands``, ``histogram`` and ``pruning`` entries of ``results.json``.
    """
    from cbp_prio.report import stats

    table = scored.table
    mi, kl, dw = table["mi"], table["kl_gt"], table["delta_wade"]
    wm, wc = table["wade_marginal"], table["wade_conditional"]
    ego_query = table["query_is_ego"]
    pairs_summary = {
        "count": len(table),
        "scenes": int(np.unique(table["scene"]).size),
        "mi": _summary(mi),
        "kl_gt": _summary(kl),
        "delta_wade": _summary(dw),
        "wade_marginal": _summary(wm),
        "wade_conditional": _summary(wc),
        "minade_marginal": _summary(table["minade_marginal"]),
        "minade_conditional": _summary(table["minade_conditional"]),
        "conditional_wade6_reduction": float(1.0 - np.nanmean(wc) / np.nanmean(wm)),
        "ego_query_pairs": int(np.asarray(ego_query).sum()),
        "mi_share_below_0.1": float(np.mean(np.asarray(mi) < 0.1)),
        "mi_share_above_1": float(np.mean(np.asarray(mi) > 1.0)),
    }
    spearman = {
        "mi_delta_wade": stats.spearman(mi, dw),
        "kl_delta_wade": stats.spearman(kl, dw),
        "mi_delta_ll": stats.spearman(mi, table["delta_ll"]),
        "mi_kl": stats.spearman(mi, kl),
        "mi_distance": stats.spearman(mi, table["distance_m"]),
        "ego_query_mi_vs_select": stats.spearman(*np.asarray(scored.cross_check, dtype=np.float64).reshape(-1, 2).T),
        "ego_query_mi_delta_wade": stats.spearman(mi[ego_query], dw[ego_query]),
    }
    return {
        "pairs": pairs_summary,
        "spearman": spearman,
        "histogram": stats.log_histogram(mi),
        "bands": {"mi": stats.binned_percentiles(mi, dw), "kl": stats.binned_percentiles(kl, dw)},
        "pruning": scored.pruning.to_dict(),
    }


def draw_figures(
    predictor: Any, scored: ScoredPairs, results: Mapping[str, Any], args: argparse.Namespace, pair_cfg: Any
) -> dict[str, Any]:
    """Every figure of the page, from the computed statistics and the scored pairs.

    Args:
        predictor: the predictor (the examples and the AV2 scene are predicted again to be drawn).
        scored: from `score_and_prune`.
        results: from `pair_statistics` (``histogram``, ``bands``, ``spearman``, ``pruning``).
        args: parsed arguments (``out``, ``data``, ``seed``, ``examples``, ``av2``).
        pair_cfg: the pair configuration.

    Returns:
        ``selection_example``, ``examples`` and ``av2`` entries of ``results.json``.
    """
    from cbp_prio.report import figures

    out_dir = Path(args.out)
    sp = results["spearman"]
    figures.histogram_figure(results["histogram"], out_dir / "mi_histogram.png")
    figures.bands_figure(
        results["bands"]["mi"],
        results["bands"]["kl"],
        out_dir / "delta_wade_bands.png",
        sp["mi_delta_wade"],
        sp["kl_delta_wade"],
    )
    if scored.pruning.scenes:
        figures.pruning_figure(results["pruning"], out_dir / "pruning.png")
    return {
        "selection_example": _selection_example(predictor, scored.overlaps, args.data, out_dir, args.seed),
        "examples": _mined_examples(predictor, scored.table, args.data, out_dir, int(args.examples), pair_cfg),
        "av2": _av2_section(predictor, Path(args.av2), out_dir),
    }


def _selection_example(
    predictor: Any, overlaps: Sequence[tuple[int, int, str]], data: str, out_dir: Path, seed: int
) -> dict[str, Any] | None:
    """Draw the pruned scene where MI and distance disagree most (ties: the larger scene); None if none."""
    from cbp_prio.report.figures import selection_figure
    from cbp_prio.report.mining import scene_of
    from cbp_prio.selection import select

    if not overlaps:
        return None
    _, _, key = min(overlaps)
    scene = scene_of(data, key)
    k = SELECTION_EXAMPLE_BUDGET
    sels = {s: select(scene, k, strategy=s, predictor=predictor, seed=seed) for s in ("mi", "distance")}
    selection_figure(
        scene,
        [
            (f"top {k} by {s if s != 'mi' else 'MI'}", sels[s].selected_ids.tolist(), sels[s].marginals)
            for s in ("mi", "distance")
        ],
        out_dir / "selection_example.png",
        f"{key}: the {k} agents kept for prediction, MI (left) vs distance (right)",
    )
    return {
        "scene": key,
        "budget": k,
        "figure": "selection_example.png",
        "mi": sels["mi"].selected_ids.tolist(),
        "distance": sels["distance"].selected_ids.tolist(),
    }


def _example_picks(table: Any, n_ex: int) -> list[tuple[str, int]]:
    """(label, row) of the pairs to draw: top MI, top ΔwADE (one per scene) and top ΔwADE among the top 5% MI."""
    from cbp_prio.report.mining import top_rows

    picks: list[tuple[str, int]] = []
    for r, i in enumerate(top_rows(table, "mi", n_ex, distinct="scene").tolist(), start=1):
        picks.append((f"Top MI #{r}", i))
    for r, i in enumerate(top_rows(table, "delta_wade", n_ex, distinct="scene").tolist(), start=1):
        picks.append((f"Top ΔwADE #{r}", i))
    mi = np.asarray(table["mi"])
    high_mi = mi >= np.nanpercentile(mi, 95)
    high_mi &= ~np.isin(np.asarray(table["scene"]), [str(table["scene"][i]) for _, i in picks])  # a new scene
    both = top_rows(table, "delta_wade", 1, distinct="scene", mask=high_mi)
    if both.size:
        picks.append(("Top ΔwADE among the top 5% MI", int(both[0])))
    return picks


def _mined_examples(predictor: Any, table: Any, data: str, out_dir: Path, n_ex: int, pair_cfg: Any) -> dict[str, Any]:
    """Draw the mined pairs and the correlated-not-causal example; their entries of ``results.json``."""
    from cbp_prio.report.mining import draw_row, scene_of, top_rows

    examples: list[dict[str, Any]] = []
    for label, i in _example_picks(table, max(n_ex, 0)):
        row = table.row(i)
        name = f"example_{len(examples) + 1}.png"
        scene = scene_of(data, row["scene"])
        draw_row(predictor, scene, row, out_dir / name, label, pair_cfg)
        examples.append(_example_dict(row, label, name, scene.ego_id))
    rule = np.asarray(table["correlated_rule"], dtype=bool)
    correlated = None
    corr_rows = top_rows(table, "mi", 1, distinct="pair", mask=rule)
    if corr_rows.size:
        row = table.row(int(corr_rows[0]))
        scene = scene_of(data, row["scene"])
        label = "Correlated, not causal (traffic light)"
        draw_row(predictor, scene, row, out_dir / "correlated_example.png", label, pair_cfg)
        correlated = _example_dict(row, label, "correlated_example.png", scene.ego_id)
    return {
        "pairs": examples,
        "correlated": correlated,
        "correlated_candidates": int(rule.sum()),
        "correlated_rule": pair_cfg.rule_text(),
    }


def _command_line(args: argparse.Namespace) -> str:
    """The command that reproduces this report (the real argv when run from the console)."""
    if sys.argv[1:2] == ["report"]:
        return "cbp-prio report " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    return (
        f"cbp-prio report --data {args.data} --model {args.model or 'models'} --out {args.out} "
        f"--max-scenes {args.max_scenes}"
    )


def _provenance(
    args: argparse.Namespace, inputs: ReportInputs, pair_cfg: Any, prune_cfg: Any, load_at_start: float
) -> dict[str, Any]:
    """When, how and on what the report ran: command, machine, model, data and configuration."""
    predictor = inputs.predictor
    manifest = predictor.manifest
    return {
        "generated_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": _command_line(args),
        "machine": f"{os.cpu_count()} CPU cores, onnxruntime {args.threads} thread(s), "
        f"load average {load_at_start:.1f} at start",
        "model": {
            "dir": str(predictor.source),
            "version": predictor.model_version,
            "evaluation": manifest.evaluation,
            "run": manifest.training.get("run"),
        },
        "data": {
            "dir": str(args.data),
            "scenes_used": inputs.total,
            "scenes_available": int(sum(int(r["num_scenes"]) for r in inputs.index["shards"])),
            "max_scenes": args.max_scenes,
            "num_shards": len(inputs.index["shards"]),
        },
        "config": {"pairs": asdict(pair_cfg), "pruning": asdict(prune_cfg)},
    }


def write_report(out_dir: Path, results: Mapping[str, Any]) -> None:
    """Write ``results.json`` (strict JSON: NaN as null) and the page rendered from it, atomically.

    Args:
        out_dir: the report folder.
        results: every number of the page (targets included).
    """
    from cbp_prio.io_utils import json_safe, write_json_atomic, write_text_atomic
    from cbp_prio.report.page import render_page

    safe = json_safe(dict(results))
    write_json_atomic(out_dir / "results.json", safe)
    write_text_atomic(out_dir / "README.md", render_page(_nan_back(safe)))
