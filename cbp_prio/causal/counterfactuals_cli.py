"""``cbp-prio counterfactuals``: SUMO scenes with counterfactual branches (ego and agent plans, removals) and labels."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Final

from cbp_prio.sources.sumo.cli import add_executor_arguments

HELP: Final = "generate scenes with counterfactual SUMO branches (ego plans, removals) as causal ground truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the subcommand's options.

    Args:
        parser: the subcommand parser.
    """
    from cbp_prio.causal.labels import add_threshold_arguments

    parser.add_argument("--out", type=Path, required=True, help="data folder (index.json, shards, cf records)")
    parser.add_argument("--scenes", type=int, required=True, help="number of scenes")
    parser.add_argument("--seed", type=int, default=1000, help="run seed; training < 1000 <= held-out")
    parser.add_argument("--workers", type=int, default=2, help="processes (or Ray CPUs), one SUMO simulation each")
    parser.add_argument("--shard-size", type=int, default=25, help="scenes per shard (one simulation each)")
    parser.add_argument("--egos-per-cut", type=int, default=4, help="egos cut at one time step of a simulation")
    parser.add_argument("--removals", type=int, default=20, help="REMOVE branches: the agents nearest the ego")
    parser.add_argument("--no-ego-plans", action="store_true", help="skip the ego plans (brake, accelerate, ...)")
    parser.add_argument("--agent-plans", type=int, default=0,
                        help="agent plans (brake, accelerate, lane change) for this many vehicles nearest the ego, "
                             "the ego SUMO-driven: the ego's reaction to an agent's plan, as labels and training data")
    parser.add_argument("--reseed-streams", action="store_true",
                        help="relabel the same scenes under other random draws (every branch first removes the far "
                             "probe vehicles, which perturbs SUMO's shared random streams; no placebo, no bit-for-bit "
                             "check of branch 0): the second folder of `causal-bench --relabelled`, for the ceiling of "
                             "the labels; use the --seed and --shard-size of the folder to compare with")
    add_threshold_arguments(parser)
    add_executor_arguments(parser)
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    """Generate (or resume) a counterfactual folder, then print its rate and label statistics.

    Args:
        args: parsed options.

    Returns:
        Exit code (0 when the folder is complete).
    """
    from dataclasses import replace

    from cbp_prio.causal.labels import format_label_stats, label_stats, thresholds_from_args
    from cbp_prio.sources.sumo.counterfactual import (
        CounterfactualConfig,
        InterventionConfig,
        generate_counterfactuals,
    )
    from cbp_prio.sources.sumo.generate import TEST_SEED_MIN, GenerateConfig, run_rate
    from cbp_prio.sources.sumo.scenes import CutConfig

    if (args.scenes <= 0 or args.shard_size <= 0 or args.seed < 0 or args.removals < 0 or args.egos_per_cut <= 0
            or args.agent_plans < 0):
        raise SystemExit("--scenes, --shard-size, --egos-per-cut must be positive; --seed, --removals, --agent-plans "
                         ">= 0")
    role = "held-out" if args.seed >= TEST_SEED_MIN else "training"
    base = GenerateConfig(scenes=args.scenes, seed=args.seed, shard_size=args.shard_size,
                          cut=CutConfig(egos_per_cut=args.egos_per_cut))
    cfg = CounterfactualConfig(base=base, interventions=replace(
        InterventionConfig(), max_removals=args.removals, ego_plans=not args.no_ego_plans,
        reseed_streams=args.reseed_streams, agent_plans=args.agent_plans))
    mode = ", random streams perturbed (relabelling)" if args.reseed_streams else ""
    print(f"counterfactual {role} scenes: {args.scenes} into {args.out} (seed {args.seed}, "
          f"{args.workers} workers, executor {args.executor}{mode})")
    index = generate_counterfactuals(args.out, cfg, workers=args.workers, progress=not args.no_progress,
                                     executor=args.executor, ray_address=args.ray_address)
    summary = index["summary"]
    print(f"scenes: {summary['num_scenes']}, mean agents/scene {summary['mean_agents_per_scene']:.1f}, "
          f"mean branches/scene {summary['mean_branches_per_scene']:.1f}")
    print(f"rate: {run_rate(index):.1f} scenes/min over the recorded runs "
          f"(load average now {os.getloadavg()[0]:.1f})")
    if index["complete"]:
        print(format_label_stats(label_stats(args.out, thresholds_from_args(args))))
    return 0 if index["complete"] else 1
