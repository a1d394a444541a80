"""``cbp-prio select SCENE --budget N``: the agents to predict in one scene (AV2 folder, scene or shard)."""

from __future__ import annotations

import argparse
import json
import sys

from cbp_prio.scene import SceneError
from cbp_prio.sources.loading import load_scene_from_path

HELP = "select the agents to predict in one scene (AV2 scenario folder, .npz scene, or shard + --index)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    from cbp_prio.selection import STRATEGIES

    parser.add_argument(
        "scene", help="scene .npz, shard .npz or data folder (+ --index), AV2 folder/parquet, or WOMD TFRecord"
    )
    parser.add_argument("--budget", type=int, required=True, help="agents to predict at most (ego excluded)")
    parser.add_argument("--strategy", default=None, choices=sorted(STRATEGIES),
                        help="selection strategy (default: the model's default_strategy; fast for the shipped model)")
    parser.add_argument("--index", type=int, default=None, help="scene number in a shard, data folder or TFRecord")
    parser.add_argument("--models", default=None, help="models folder (default: the shipped models/)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the MI estimate")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--json", action="store_true", help="print the selection as JSON (marginals included)")


def run(args: argparse.Namespace) -> int:
    """Select and print.

    Args:
        args: parsed arguments.

    Returns:
        Exit code (2 on a bad scene or budget).
    """
    from cbp_prio.runtime import Predictor
    from cbp_prio.selection import select

    try:
        scene = load_scene_from_path(args.scene, args.index)
        predictor = (
            Predictor.load(args.models, threads=args.threads)
            if args.models
            else Predictor.default(threads=args.threads)
        )
        sel = select(scene, args.budget, strategy=args.strategy, predictor=predictor, seed=args.seed)
    except (SceneError, OSError) as e:  # OSError: missing path, corrupt shard (ShardError)
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(sel.to_dict(), indent=1))
        return 0
    names = dict(zip(scene.ids.tolist(), scene.id_names.tolist(), strict=True)) if scene.id_names is not None else {}
    print(f"scene {args.scene}: {scene.num_agents} agents, ego {scene.ego_id}, model {sel.model_version}")
    print(f"strategy {sel.strategy}, budget {sel.budget}: {len(sel.selected_ids)} selected")
    unit = {"distance": "-m", "combined": "logit", "fast": "logit"}.get(sel.strategy, "nats")
    for rank, i in enumerate(sel.selected_ids.tolist(), start=1):
        label = f" ({names[i]})" if i in names else ""
        print(f"  {rank:2d}. id {i}{label}  score {sel.scores[i]:.4f} {unit}")
    print(f"context: {len(sel.context_ids)}, invalid now: {len(sel.invalid_ids)}, beyond cap: {len(sel.dropped_ids)}")
    print("timings ms: " + ", ".join(f"{k} {v:.2f}" for k, v in sel.timings_ms.items()))
    return 0
