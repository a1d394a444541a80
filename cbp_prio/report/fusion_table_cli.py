"""``cbp-prio fusion-table``: the paper's Table I on our data (one trained model per fusion variant).

An experiment on top of training: it evaluates each variant's checkpoint with
`cbp_prio.model.evaluate` (torch, imported when the command runs) and formats the table with the
report's `cbp_prio.report.page.table1_markdown`, so training never imports the report.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

HELP = "Table I: evaluate non-conditional / early / late / early+late fusion models side by side"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument("--data", required=True, help="held-out scenes")
    parser.add_argument(
        "--runs", required=True, help="folder with one run folder per variant: none, early, late, early_late"
    )
    parser.add_argument("--out", required=True, help="output stem: writes OUT.json and OUT.md")
    parser.add_argument("--max-scenes", type=int, default=None)
    parser.add_argument("--max-queries", type=int, default=8)
    parser.add_argument(
        "--extra",
        action="append",
        default=[],
        metavar="LABEL=RUN",
        help="also evaluate this run (model.pt or its folder) as a row named LABEL, e.g. the shipped model "
        "trained with another recipe; repeatable",
    )


def _extra_runs(specs: list[str], taken: set[str]) -> dict[str, Path]:
    """``LABEL=RUN`` options → label → checkpoint path, with a clear error on a malformed one, a label
    used twice or one that would overwrite a variant's row (``taken``)."""
    from cbp_prio.model.checkpoint import checkpoint_file

    out: dict[str, Path] = {}
    for spec in specs:
        label, sep, path = spec.partition("=")
        label = label.strip()
        if not sep or not label or not path.strip():
            raise SystemExit(f"--extra {spec!r}: expected LABEL=RUN (a label, '=', a model.pt or run folder)")
        if label in taken or label in out:
            raise SystemExit(f"--extra {spec!r}: the label {label!r} is already a row of the table "
                             f"(variants: {', '.join(sorted(taken))}); choose another")
        try:
            out[label] = checkpoint_file(path)
        except FileNotFoundError:
            raise SystemExit(f"--extra {spec!r}: {path} is neither a model.pt nor a folder holding one") from None
    return out


def run(args: argparse.Namespace) -> int:
    """Evaluate every variant found and write the table.

    Args:
        args: parsed arguments.

    Returns:
        Exit code.
    """
    from cbp_prio.io_utils import write_bytes_atomic, write_json_atomic
    from cbp_prio.model.evaluate import evaluate
    from cbp_prio.report.page import TABLE1_ROWS, table1_markdown

    runs = Path(args.runs)
    extras = _extra_runs(args.extra, {key for key, _ in TABLE1_ROWS})
    results: dict[str, dict[str, Any]] = {}
    for key, _ in TABLE1_ROWS:
        if (runs / key / "model.pt").exists():
            results[key] = evaluate(runs / key, args.data, max_scenes=args.max_scenes, max_queries=args.max_queries)
    if not results:
        raise SystemExit(f"{runs}: no variant run folders (none/, early/, late/, early_late/) with model.pt")
    for label, run in extras.items():
        results[label] = evaluate(run, args.data, max_scenes=args.max_scenes, max_queries=args.max_queries)
    out = Path(args.out)
    write_json_atomic(out.with_suffix(".json"), results)
    md = table1_markdown(results)
    write_bytes_atomic(out.with_suffix(".md"), md.encode())
    print(md)
    print(json.dumps({"json": str(out.with_suffix(".json")), "markdown": str(out.with_suffix(".md"))}))
    return 0
