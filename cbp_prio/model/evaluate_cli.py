"""``cbp-prio evaluate``: wADE^6 / minADE^6 / minFDE^6 / miss rate of a model on held-out scenes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "evaluate a trained model on held-out scenes (marginal, conditional, constant velocity)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument("--data", required=True, help="held-out scenes (`cbp-prio generate` with unseen seeds)")
    parser.add_argument("--model", required=True, help="model.pt, or a run/models folder holding it")
    parser.add_argument("--json", dest="json_out", help="write the figures here (atomically)")
    parser.add_argument("--max-scenes", type=int, default=None)
    parser.add_argument("--max-queries", type=int, default=8, help="query vehicles per scene")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    parser.add_argument(
        "--counterfactuals", default=None, help='held-out `cbp-prio counterfactuals` folder: adds "interventional"'
    )
    parser.add_argument("--max-counterfactual-scenes", type=int, default=None)
    parser.add_argument(
        "--convention",
        default="paper",
        choices=("paper", "av2", "womd"),
        help="also report the leaderboard's own metrics (docs/real_data.md)",
    )
    parser.add_argument(
        "--targets",
        default="pairs",
        choices=("pairs", "designated"),
        help="pairs: every (query, target) vehicle pair; designated: the benchmark's scored tracks of a "
        "`cbp-prio convert` folder, marginal, once each (with --convention av2|womd)",
    )


def run(args: argparse.Namespace) -> int:
    """Evaluate and print (and optionally write) the JSON.

    Args:
        args: parsed arguments.

    Returns:
        Exit code.
    """
    import torch

    from cbp_prio.io_utils import write_json_atomic
    from cbp_prio.model.evaluate import evaluate

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.targets == "designated":
        from cbp_prio.model.designated import evaluate_designated

        summary = evaluate_designated(args.model, args.data, args.convention, max_scenes=args.max_scenes)
    else:
        summary = evaluate(
            args.model,
            args.data,
            max_scenes=args.max_scenes,
            max_queries=args.max_queries,
            convention=args.convention,
            counterfactuals=args.counterfactuals,
            max_counterfactual_scenes=args.max_counterfactual_scenes,
        )
    text = json.dumps(summary, indent=2)
    print(text)
    if args.json_out:
        write_json_atomic(Path(args.json_out), summary)
    return 0
