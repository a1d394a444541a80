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
import os
import shlex
import sys
import time
from dataclasses import asdict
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


def _json_safe(obj: Any) -> Any:
    """NaN/inf to None and numpy scalars to Python, recursively (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        v = float(obj)
        return v if np.isfinite(v) else None
    return obj


def _nan_back(obj: Any) -> Any:
    """Inverse of `_json_safe` for rendering: None inside number lists back to NaN."""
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
    from cbp_prio.runtime import MARGINAL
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
        F = predictor.future_steps
        full = np.arange(min(enc.num_agents, FULL_PREDICTED), dtype=np.int64)  # as the pruning's full scene
        g = predictor.predict_ego_frame(enc, np.zeros((1, F, 2)), np.array([MARGINAL]), full)
        ego_wade = float(metrics.weighted_ade(g[0, 0], f.future_xy[0], f.future_valid[0]))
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


def run(args: argparse.Namespace) -> int:
    """Produce the report.

    Args:
        args: parsed arguments.

    Returns:
        Exit code (2 when the data folder or the model cannot be read).
    """
    import json

    from cbp_prio.io_utils import write_bytes_atomic, write_json_atomic
    from cbp_prio.report import figures, stats
    from cbp_prio.report.mining import draw_row, scene_of, score_scenes, top_rows
    from cbp_prio.report.page import evaluate_targets, render_page
    from cbp_prio.report.pairs import PairConfig, iter_scene_refs
    from cbp_prio.report.pruning import PruningConfig, PruningSummary, prune_scene
    from cbp_prio.runtime import ModelFileError, Predictor
    from cbp_prio.scene import Scene
    from cbp_prio.sources.shards import ShardError, load_index

    t_start = time.perf_counter()
    load_at_start = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    out_dir = Path(args.out)
    show = not args.no_progress
    try:
        predictor = Predictor.load(args.model, threads=args.threads) if args.model else Predictor.default(args.threads)
        index = load_index(args.data)
        max_scenes = None if args.max_scenes in (None, 0) else int(args.max_scenes)
        total, scenes = iter_scene_refs(args.data, max_scenes=max_scenes)
    except (ModelFileError, ShardError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    pair_cfg = PairConfig(max_queries=args.max_queries, max_targets=args.max_targets, seed=args.seed)
    prune_cfg = PruningConfig(seed=args.seed, full_predicted=FULL_PREDICTED)
    summary = PruningSummary(prune_cfg)
    overlaps: list[tuple[int, int, str]] = []  # (overlap of MI/distance top-k, -agents, scene key)
    timing = {"pairs": 0.0, "pruning": 0.0}
    t_pairs = time.perf_counter()

    cross_check: list[tuple[float, float]] = []  # (this report's ego-query MI, cbp_prio.select's MI)

    def on_scene(ref: Any, scene: Scene, pairs: Any) -> None:
        if args.pruning_scenes is not None and summary.scenes >= args.pruning_scenes:
            return
        t0 = time.perf_counter()
        res = prune_scene(predictor, scene, prune_cfg)
        summary.add(res)
        if res is not None:
            ego = np.asarray(pairs["query_is_ego"], dtype=bool)
            for tid, v in zip(pairs["target_id"][ego].tolist(), pairs["mi"][ego].tolist(), strict=True):
                if int(tid) in res.mi_scores:
                    cross_check.append((float(v), float(res.mi_scores[int(tid)])))
            k = SELECTION_EXAMPLE_BUDGET
            common = set(res.selected["mi"][:k].tolist()) & set(res.selected["distance"][:k].tolist())
            overlaps.append((len(common), -scene.num_agents, ref.key))
        timing["pruning"] += time.perf_counter() - t0

    table = score_scenes(predictor, scenes, total, pair_cfg, show, on_scene=on_scene, desc="report")
    timing["pairs"] = time.perf_counter() - t_pairs - timing["pruning"]
    if len(table) == 0:
        print("error: no scene had a query vehicle and another target vehicle with ground truth", file=sys.stderr)
        return 2

    # ------------------------------------------------------------------ statistics
    mi, kl, dw = table["mi"], table["kl_gt"], table["delta_wade"]
    wm, wc = table["wade_marginal"], table["wade_conditional"]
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
        "ego_query_pairs": int(np.asarray(table["query_is_ego"]).sum()),
        "mi_share_below_0.1": float(np.mean(np.asarray(mi) < 0.1)),
        "mi_share_above_1": float(np.mean(np.asarray(mi) > 1.0)),
    }
    spearman = {
        "mi_delta_wade": stats.spearman(mi, dw),
        "kl_delta_wade": stats.spearman(kl, dw),
        "mi_delta_ll": stats.spearman(mi, table["delta_ll"]),
        "mi_kl": stats.spearman(mi, kl),
        "mi_distance": stats.spearman(mi, table["distance_m"]),
        "ego_query_mi_vs_select": stats.spearman(*np.asarray(cross_check, dtype=np.float64).reshape(-1, 2).T),
        "ego_query_mi_delta_wade": stats.spearman(mi[table["query_is_ego"]], dw[table["query_is_ego"]]),
    }
    bands = {"mi": stats.binned_percentiles(mi, dw), "kl": stats.binned_percentiles(kl, dw)}
    hist = stats.log_histogram(mi)

    # ------------------------------------------------------------------ figures
    t_fig = time.perf_counter()
    figures.histogram_figure(hist, out_dir / "mi_histogram.png")
    figures.bands_figure(
        bands["mi"], bands["kl"], out_dir / "delta_wade_bands.png", spearman["mi_delta_wade"], spearman["kl_delta_wade"]
    )
    pruning = summary.to_dict()
    if summary.scenes:
        figures.pruning_figure(pruning, out_dir / "pruning.png")
    selection_example = None
    if overlaps:
        from cbp_prio.selection import select

        _, _, key = min(overlaps)
        scene = scene_of(args.data, key)
        k = SELECTION_EXAMPLE_BUDGET
        sels = {s: select(scene, k, strategy=s, predictor=predictor, seed=args.seed) for s in ("mi", "distance")}
        figures.selection_figure(
            scene,
            [
                (f"top {k} by {s if s != 'mi' else 'MI'}", sels[s].selected_ids.tolist(), sels[s].marginals)
                for s in ("mi", "distance")
            ],
            out_dir / "selection_example.png",
            f"{key}: the {k} agents kept for prediction, MI (left) vs distance (right)",
        )
        selection_example = {
            "scene": key,
            "budget": k,
            "figure": "selection_example.png",
            "mi": sels["mi"].selected_ids.tolist(),
            "distance": sels["distance"].selected_ids.tolist(),
        }

    examples: list[dict[str, Any]] = []
    n_ex = max(int(args.examples), 0)
    picks: list[tuple[str, int]] = []
    for r, i in enumerate(top_rows(table, "mi", n_ex, distinct="scene").tolist(), start=1):
        picks.append((f"Top MI #{r}", i))
    for r, i in enumerate(top_rows(table, "delta_wade", n_ex, distinct="scene").tolist(), start=1):
        picks.append((f"Top ΔwADE #{r}", i))
    high_mi = np.asarray(mi) >= np.nanpercentile(mi, 95)
    high_mi &= ~np.isin(np.asarray(table["scene"]), [str(table["scene"][i]) for _, i in picks])  # a new scene
    both = top_rows(table, "delta_wade", 1, distinct="scene", mask=high_mi)
    if both.size:
        picks.append(("Top ΔwADE among the top 5% MI", int(both[0])))
    for label, i in picks:
        row = table.row(i)
        name = f"example_{len(examples) + 1}.png"
        scene = scene_of(args.data, row["scene"])
        draw_row(predictor, scene, row, out_dir / name, label, pair_cfg)
        examples.append(_example_dict(row, label, name, scene.ego_id))
    rule = np.asarray(table["correlated_rule"], dtype=bool)
    correlated = None
    corr_rows = top_rows(table, "mi", 1, distinct="pair", mask=rule)
    if corr_rows.size:
        row = table.row(int(corr_rows[0]))
        scene = scene_of(args.data, row["scene"])
        label = "Correlated, not causal (traffic light)"
        draw_row(predictor, scene, row, out_dir / "correlated_example.png", label, pair_cfg)
        correlated = _example_dict(row, label, "correlated_example.png", scene.ego_id)
    av2 = _av2_section(predictor, Path(args.av2), out_dir)
    timing["figures"] = time.perf_counter() - t_fig

    # ------------------------------------------------------------------ table I, targets, page
    table1_path = Path(args.table1)
    table1 = json.loads(table1_path.read_text()) if table1_path.is_file() else None
    num_available = int(sum(int(r["num_scenes"]) for r in index["shards"]))
    command = (
        "cbp-prio report " + " ".join(shlex.quote(a) for a in sys.argv[2:])
        if sys.argv[1:2] == ["report"]
        else (
            f"cbp-prio report --data {args.data} --model {args.model or 'models'} --out {args.out} "
            f"--max-scenes {args.max_scenes}"
        )
    )
    table.write_csv(out_dir / "pairs.csv.gz")
    timing["total"] = time.perf_counter() - t_start
    results: dict[str, Any] = {
        "generated_utc": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "command": command,
        "machine": f"{os.cpu_count()} CPU cores, onnxruntime {args.threads} thread(s), "
        f"load average {load_at_start:.1f} at start",
        "model": {
            "dir": str(predictor.source),
            "version": predictor.model_version,
            "evaluation": predictor.manifest.get("evaluation"),
            "run": (predictor.manifest.get("training") or {}).get("run"),
        },
        "data": {
            "dir": str(args.data),
            "scenes_used": total,
            "scenes_available": num_available,
            "max_scenes": args.max_scenes,
            "num_shards": len(index["shards"]),
        },
        "config": {"pairs": asdict(pair_cfg), "pruning": asdict(prune_cfg)},
        "runtime_s": timing,
        "table1_source": str(table1_path),
        "table1": table1,
        "pairs": pairs_summary,
        "spearman": spearman,
        "histogram": hist,
        "bands": bands,
        "pruning": pruning,
        "selection_example": selection_example,
        "examples": {
            "pairs": examples,
            "correlated": correlated,
            "correlated_candidates": int(rule.sum()),
            "correlated_rule": pair_cfg.rule_text(),
        },
        "av2": av2,
    }
    results["targets"] = evaluate_targets(results)
    safe = _json_safe(results)
    write_json_atomic(out_dir / "results.json", safe)
    write_bytes_atomic(out_dir / "README.md", render_page(_nan_back(safe)).encode())
    for t in results["targets"]:
        met = {True: "MET", False: "NOT MET", None: "not measured"}[t["met"]]
        print(f"[{met}] {t['name']}: {t['value']} ({t['detail']})")
    print(f"wrote {out_dir / 'README.md'} ({len(table):,} pairs, {total} scenes, {timing['total']:.0f} s)")
    return 0
