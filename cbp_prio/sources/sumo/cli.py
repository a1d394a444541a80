"""``cbp-prio generate``: make sharded SUMO scenes (resumable; same arguments give identical shards)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Final

HELP: Final = "generate sharded scenes with SUMO (training: --seed < 1000, held-out: --seed >= 1000)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the subcommand's options.

    Args:
        parser: the subcommand parser.
    """
    parser.add_argument("--out", type=Path, required=True, help="data folder (index.json + shards)")
    parser.add_argument("--scenes", type=int, required=True, help="number of scenes")
    parser.add_argument("--seed", type=int, default=1, help="run seed; training < 1000 <= held-out")
    parser.add_argument("--workers", type=int, default=2, help="processes, one SUMO simulation each")
    parser.add_argument("--shard-size", type=int, default=500, help="scenes per shard")
    add_executor_arguments(parser)
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--executor`` and ``--ray-address`` (shared by the generating subcommands).

    Args:
        parser: the subcommand parser.
    """
    parser.add_argument("--executor", choices=("local", "ray"), default="local",
                        help="local processes, or Ray tasks (pip install 'cbp-prio[ray]'); same shards either way")
    parser.add_argument("--ray-address", default=None,
                        help="Ray cluster address (default: start a local Ray instance with --workers CPUs)")


def format_summary(summary: dict[str, object]) -> str:
    """Human-readable interaction statistics of a run.

    Args:
        summary: ``index["summary"]`` (`generate.summarize`).

    Returns:
        Multi-line text.
    """
    shares = summary.get("interaction_share", {})
    lines = [
        f"scenes: {summary.get('num_scenes')}, "
        f"mean agents/scene: {summary.get('mean_agents_per_scene', 0):.1f}",
        "interaction share of scenes (definitions: cbp_prio/sources/sumo/scenes.py):",
    ]
    if isinstance(shares, dict):
        lines += [f"  {k}: {v:.3f}" for k, v in shares.items()]
    lines.append(f"scenes per network kind: {json.dumps(summary.get('scenes_per_network_kind', {}))}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Generate (or resume) a data folder.

    Args:
        args: parsed options.

    Returns:
        Exit code (0 when the folder is complete).
    """
    from cbp_prio.sources.sumo.generate import TEST_SEED_MIN, GenerateConfig, generate

    if args.scenes <= 0 or args.shard_size <= 0 or args.seed < 0:
        raise SystemExit("--scenes and --shard-size must be positive and --seed >= 0")
    role = "held-out" if args.seed >= TEST_SEED_MIN else "training"
    print(f"generating {args.scenes} {role} scenes into {args.out} "
          f"(seed {args.seed}, {args.workers} workers, executor {args.executor})")
    cfg = GenerateConfig(scenes=args.scenes, seed=args.seed, shard_size=args.shard_size)
    index = generate(args.out, cfg, workers=args.workers, progress=not args.no_progress,
                     executor=args.executor, ray_address=args.ray_address)
    print(format_summary(index["summary"]))
    return 0 if index["complete"] else 1
