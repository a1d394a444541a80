"""``cbp-prio mine``: rank every (scene, query, target) pair of a data folder by MI and ΔwADE, draw the top K.

Scores pairs with the same code as ``cbp-prio report`` (`cbp_prio.report.pairs.score_scene`, ONNX
runtime), shard by shard with a progress bar. Each finished shard is written at once to
``OUT/shards/<shard>.csv`` (with a ``.json`` sidecar of its settings), so an interrupted run
resumes where it stopped and a large data set splits across machines::

    cbp-prio mine --data D --out part0 --shards 0,1,2      # machine 0
    cbp-prio mine --data D --out part1 --shards 3,4,5      # machine 1
    cbp-prio mine --data D --out mined --merge part0 part1 # anywhere: merge, rank, draw

Outputs in ``OUT``: ``pairs.csv`` (all pairs, sorted by MI, with ``rank_mi`` and
``rank_delta_wade`` columns), ``top_mi/``, ``top_delta_wade/`` and ``correlated/`` (pictures of
the top K pairs of each ranking; ``correlated`` = pairs matching the traffic-light rule, by MI),
and ``mine.json`` (settings, counts, files).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, Final

import numpy as np

HELP: Final = "rank (scene, query, target) pairs by MI and ΔwADE into a CSV, with pictures of the top K"
RANKINGS: Final = (("top_mi", "mi", "Top MI"), ("top_delta_wade", "delta_wade", "Top ΔwADE"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument("--data", required=True, help="sharded data folder with ground truth")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--top", type=int, default=10, help="pairs drawn per ranking (default 10; 0 = none)")
    parser.add_argument("--shards", default=None, help="comma-separated shard positions to score (default all)")
    parser.add_argument("--max-scenes", type=int, default=None, help="spread this many scenes over the shards")
    parser.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="DIR_OR_CSV",
        help="do not score: merge the per-shard CSVs of earlier runs' output folders (or CSV files)",
    )
    parser.add_argument("--model", default=None, help="models folder (default: the shipped models/)")
    parser.add_argument("--max-queries", type=int, default=6, help="query vehicles per scene")
    parser.add_argument("--max-targets", type=int, default=20, help="targets predicted per query")
    parser.add_argument("--seed", type=int, default=0, help="seed of the MI / KL estimates")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--force", action="store_true", help="rescore shards already scored in OUT")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def parse_shards(text: str | None) -> list[int] | None:
    """Parse ``--shards``.

    Args:
        text: ``"0,2,5"``, ranges like ``"0-3"`` allowed; None = all.

    Returns:
        Sorted unique shard positions, or None.

    Raises:
        ValueError: not a list of non-negative integers.
    """
    if text is None:
        return None
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        if sep:
            out.update(range(int(lo), int(hi) + 1))
        else:
            out.add(int(part))
    if any(s < 0 for s in out):
        raise ValueError(f"--shards: negative shard in {text!r}")
    return sorted(out)


def _part_paths(out: Path, shard_file: str) -> tuple[Path, Path]:
    return out / "shards" / f"{shard_file}.csv", out / "shards" / f"{shard_file}.json"


def collect_parts(sources: list[str]) -> list[Path]:
    """The per-shard CSVs named by ``--merge``.

    Args:
        sources: output folders of earlier runs (their ``shards/*.csv``) or CSV files.

    Returns:
        The CSV paths.

    Raises:
        FileNotFoundError: a source has no CSV.
    """
    paths: list[Path] = []
    for s in sources:
        p = Path(s)
        found = sorted((p / "shards").glob("*.csv")) if p.is_dir() else ([p] if p.is_file() else [])
        if not found:
            raise FileNotFoundError(f"--merge: {p} has no shards/*.csv (and is not a CSV file)")
        paths.extend(found)
    return paths


def finalize(
    table: Any,
    out: Path,
    top: int,
    predictor: Any,
    data_dir: str,
    config: Any,
    info: dict[str, Any],
) -> dict[str, Any]:
    """Rank the pairs, write ``pairs.csv``, the pictures and ``mine.json``.

    Args:
        table: all pairs (`cbp_prio.report.pairs.PairTable`).
        out: output folder.
        top: pictures per ranking.
        predictor: the model (to redraw pairs).
        data_dir: the data folder the pairs come from.
        config: the `PairConfig` used.
        info: extra fields for ``mine.json``.

    Returns:
        The content of ``mine.json``.
    """
    from cbp_prio.io_utils import write_json_atomic
    from cbp_prio.report.mining import draw_row, progress, scene_of, slug, top_rows
    from cbp_prio.report.stats import rankdata

    ranked = table.sorted_by("mi")
    n = len(ranked)
    dw = np.asarray(ranked["delta_wade"], dtype=np.float64)
    rank_dw = (n + 1 - rankdata(np.where(np.isfinite(dw), dw, -np.inf))).astype(np.int64) if n else np.zeros(0)
    ranked.write_csv(out / "pairs.csv", {"rank_mi": np.arange(1, n + 1), "rank_delta_wade": rank_dw})
    rule = np.asarray(ranked["correlated_rule"], dtype=bool)
    jobs = []
    for folder, column, label in (*RANKINGS, ("correlated", "mi", "Correlated (traffic-light rule), by MI")):
        mask = rule if folder == "correlated" else None
        (out / folder).mkdir(parents=True, exist_ok=True)
        for old in (out / folder).glob("[0-9][0-9]_*.png"):
            old.unlink()
        for r, i in enumerate(top_rows(ranked, column, top, distinct="pair", mask=mask).tolist(), start=1):
            jobs.append((folder, label, r, ranked.row(i)))
    files = []
    for folder, label, r, row in progress(jobs, len(jobs), "pictures", info.get("progress", True)):
        name = f"{r:02d}_{slug(row['scene'])}_q{row['query_id']}_t{row['target_id']}.png"
        draw_row(predictor, scene_of(data_dir, row["scene"]), row, out / folder / name, f"{label} #{r}", config)
        files.append(f"{folder}/{name}")
    summary = {
        **{k: v for k, v in info.items() if k != "progress"},
        "pairs": n,
        "scenes": int(np.unique(ranked["scene"]).size) if n else 0,
        "correlated_rule_pairs": int(rule.sum()),
        "config": asdict(config),
        "csv": "pairs.csv",
        "pictures": files,
    }
    write_json_atomic(out / "mine.json", summary)
    return summary


def run(args: argparse.Namespace) -> int:
    """Score (or merge), rank and draw.

    Args:
        args: parsed arguments.

    Returns:
        Exit code (2 on bad input).
    """
    from cbp_prio.report.pairs import PairConfig
    from cbp_prio.runtime import ModelFileError, Predictor
    from cbp_prio.sources.shards import ShardError, load_index

    show = not args.no_progress
    config = PairConfig(max_queries=args.max_queries, max_targets=args.max_targets, seed=args.seed)
    try:
        predictor = Predictor.load(args.model, threads=args.threads) if args.model else Predictor.default(args.threads)
        records = load_index(args.data)["shards"]
        shards = parse_shards(args.shards)
        if args.merge:
            table, info = merge_parts(list(args.merge))
        else:
            table, info = score_shards(predictor, args, records, shards, config, show)
    except (ModelFileError, ShardError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary = finalize(table, Path(args.out), args.top, predictor, args.data, config, {**info, "progress": show})
    print(json.dumps({k: summary[k] for k in ("pairs", "scenes", "correlated_rule_pairs")}))
    return 0


def merge_parts(folders: Sequence[str]) -> tuple[Any, dict[str, Any]]:
    """The pair tables of earlier (partial) runs as one table, each pair once.

    Args:
        folders: output folders of ``cbp-prio mine`` runs (their per-shard CSVs are collected).

    Returns:
        ``(table, info)``: the merged `PairTable` (the first copy of a pair merged twice) and the
        ``merged_from`` entry of ``mine.json``.

    Raises:
        FileNotFoundError: a folder holds no part.
        ValueError: a part is not a pair table.
    """
    from cbp_prio.report.pairs import PairTable

    parts = collect_parts(list(folders))
    merged = PairTable.concat([PairTable.read_csv(p) for p in parts])
    if len(merged):  # the same shard merged twice: keep the first copy of each pair
        keys = [
            f"{s}|{q}|{t}" for s, q, t in zip(merged["scene"], merged["query_id"], merged["target_id"], strict=True)
        ]
        _, first = np.unique(np.asarray(keys), return_index=True)
        merged = merged.take(np.sort(first))
    return merged, {"merged_from": [str(p) for p in parts]}


def score_shards(
    predictor: Any,
    args: argparse.Namespace,
    records: Sequence[Mapping[str, Any]],
    shards: Sequence[int] | None,
    config: Any,
    show: bool,
) -> tuple[Any, dict[str, Any]]:
    """Score the chosen shards, one resumable part (CSV + meta JSON) per shard.

    Args:
        predictor: the predictor.
        args: parsed arguments (``out``, ``data``, ``max_scenes``, ``force``).
        records: the data index's shard records.
        shards: shard numbers to score (None = all).
        config: the `PairConfig`.
        show: progress bars.

    Returns:
        ``(table, info)``: every part's pairs and the run's entries of ``mine.json`` (data, shards,
        resumed shards, model version).

    Raises:
        ValueError: a shard number is out of range.
    """
    from cbp_prio.io_utils import write_json_atomic
    from cbp_prio.report.mining import score_scenes
    from cbp_prio.report.pairs import PairTable, iter_scene_refs, spread_indices

    chosen = list(range(len(records))) if shards is None else list(shards)
    bad = [s for s in chosen if s >= len(records)]
    if bad:
        raise ValueError(f"--shards {bad} out of range ({len(records)} shards)")
    quota = [int(p.size) for p in spread_indices([int(records[s]["num_scenes"]) for s in chosen], args.max_scenes)]
    settings = {"config": asdict(config), "model_version": predictor.model_version}
    out = Path(args.out)
    tables = []
    done: list[str] = []
    for s, q in zip(chosen, quota, strict=True):
        name = str(records[s]["file"])
        csv_path, meta_path = _part_paths(out, name)
        meta = {**settings, "shard": name, "scenes": q}
        finished = not args.force and csv_path.is_file() and meta_path.is_file()
        if finished and json.loads(meta_path.read_text()) == meta:
            tables.append(PairTable.read_csv(csv_path))
            done.append(name)
            continue
        if q == 0:
            part = PairTable.empty()
        else:
            total, scenes = iter_scene_refs(args.data, shards=[s], max_scenes=q)
            part = score_scenes(predictor, scenes, total, config, show, desc=name)
        part.write_csv(csv_path)
        write_json_atomic(meta_path, meta)  # written last: its presence marks the shard as finished
        tables.append(part)
    info = {
        "data": str(args.data),
        "shards": [str(records[s]["file"]) for s in chosen],
        "resumed": done,
        "model_version": predictor.model_version,
    }
    return PairTable.concat(tables), info
