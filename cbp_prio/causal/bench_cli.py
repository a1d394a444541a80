"""``cbp-prio causal-bench``: score MI, distance, hybrid and influence against counterfactual SUMO ground truth."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Final

from cbp_prio.io_utils import json_safe

HELP: Final = "score interactivity (mi, distance, hybrid, influence) against counterfactual SUMO labels"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the subcommand's options.

    Args:
        parser: the subcommand parser.
    """
    from cbp_prio.causal.labels import add_threshold_arguments

    parser.add_argument("--data", type=Path, required=True, help="counterfactual folder (cbp-prio counterfactuals)")
    parser.add_argument("--model", type=Path, default=None, help="models folder (default: the shipped model)")
    parser.add_argument("--json", type=Path, required=True, help="output JSON")
    parser.add_argument("--markdown", type=Path, default=None,
                        help="markdown page with tables and figures (default: the JSON path with .md)")
    parser.add_argument("--max-scenes", type=int, default=None, help="use at most this many scenes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the MI/KL estimates and random removals")
    parser.add_argument("--relabelled", type=Path, default=None,
                        help="the first scenes of --data labelled again under perturbed random streams "
                             "(cbp-prio counterfactuals --reseed-streams, same --seed): report the ceiling of the "
                             "labels (label_stats.ceiling)")
    parser.add_argument("--agent-plan-data", type=Path, default=None,
                        help="counterfactual folder made with --agent-plans (default: --data, if it was): report "
                             "the ego's accuracy given another agent's plan (interventional_agent_plans)")
    add_threshold_arguments(parser)
    parser.add_argument("--no-figures", action="store_true", help="skip the figures (no matplotlib needed)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and write the JSON and the markdown page.

    Args:
        args: parsed options.

    Returns:
        Exit code.
    """
    from cbp_prio.causal.bench import agent_plan_accuracy, has_agent_plans, markdown_page, run_bench, write_figures
    from cbp_prio.causal.ceiling import label_ceiling
    from cbp_prio.causal.labels import format_label_stats, thresholds_from_args
    from cbp_prio.io_utils import write_json_atomic, write_text_atomic
    from cbp_prio.runtime import Predictor, default_models_dir

    if args.max_scenes is not None and args.max_scenes <= 0:
        raise SystemExit("--max-scenes must be positive")
    predictor = Predictor.load(args.model if args.model is not None else default_models_dir())
    thresholds = thresholds_from_args(args)
    try:  # before the benchmark: folders of other scenes fail in seconds
        ceiling = None if args.relabelled is None else label_ceiling(args.data, args.relabelled, thresholds)
    except ValueError as e:
        raise SystemExit(f"--relabelled {args.relabelled}: {e}") from e
    agent_dir = args.agent_plan_data
    if agent_dir is None and has_agent_plans(args.data):
        agent_dir = args.data
    elif agent_dir is not None and not has_agent_plans(agent_dir):
        raise SystemExit(f"--agent-plan-data {agent_dir}: not a counterfactual folder made with --agent-plans")
    result = run_bench(args.data, predictor, thresholds, max_scenes=args.max_scenes,
                       seed=args.seed, progress=not args.no_progress, ceiling=ceiling)
    if agent_dir is not None:
        result.summary["interventional_agent_plans"] = agent_plan_accuracy(
            agent_dir, predictor, thresholds, max_scenes=args.max_scenes, progress=not args.no_progress)
    summary = json_safe(result.summary)
    write_json_atomic(args.json, summary)
    md = args.markdown if args.markdown is not None else args.json.with_suffix(".md")
    figures = [] if args.no_figures else write_figures(result, md.parent, md.stem)
    command = "cbp-prio causal-bench " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    write_text_atomic(md, markdown_page(result.summary, figures, command))
    print(format_label_stats(result.summary["label_stats"]))
    rk = result.summary["ranking"]
    for label in ("reacts_to_ego", "affects_ego", "either"):
        print(f"AUROC {label}: " + ", ".join(f"{s} {rk[s][label]['auroc']:.3f}" for s in rk))
    iv = result.summary["interventional"]
    print("interventional wADE6: " + json.dumps({k: round(v, 3) for k, v in iv["wade6"].items()})
          + f", endpoint shift ratio {iv['endpoint_shift_ratio']:.3f} over {iv['pairs']} pairs")
    ap = result.summary.get("interventional_agent_plans")
    if ap:
        print("ego given an agent's plan, wADE6: " + json.dumps({k: round(v, 3) for k, v in ap["wade6"].items()})
              + f" over {ap['pairs']} pairs")
    nc = result.summary["non_causal_invariance"]
    print(f"non-causal invariance: remove non-causal {nc['remove_non_causal_m']:.3f} m, "
          f"remove causal {nc['remove_causal_m']:.3f} m")
    for key, what in (("mi_nats_by_label", "marginal head"), ("mi_nats_by_label_query_mixture", "query mixture")):
        mi = result.summary[key]
        print(f"MI median [nats], {what}: " + ", ".join(f"{k} {v['median']:.3f} ({v['pairs']})" for k, v in mi.items()))
    print(f"wrote {args.json} and {md}")
    return 0
