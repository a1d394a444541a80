"""``cbp-prio select SCENE --budget N``: the agents to predict in one scene (AV2 folder, scene or shard)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from cbp_prio.scene import Scene, SceneError

HELP = "select the agents to predict in one scene (AV2 scenario folder, .npz scene, or shard + --index)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    from cbp_prio.selection import STRATEGIES

    parser.add_argument("scene", help="AV2 scenario folder, a scene .npz, or a shard .npz (with --index)")
    parser.add_argument("--budget", type=int, required=True, help="agents to predict at most (ego excluded)")
    parser.add_argument("--strategy", default="mi", choices=sorted(STRATEGIES), help="selection strategy")
    parser.add_argument("--index", type=int, default=None, help="scene number inside a shard file")
    parser.add_argument("--models", default=None, help="models folder (default: the shipped models/)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the MI estimate")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--json", action="store_true", help="print the selection as JSON (marginals included)")


def load_any_scene(path: str | Path, index: int | None = None) -> Scene:
    """Read a scene from an AV2 scenario folder, a scene ``.npz`` or one scene of a shard.

    Args:
        path: the folder or file.
        index: scene number inside a shard (required for shards holding several scenes).

    Returns:
        The scene.

    Raises:
        SceneError: the file is neither a scene nor a shard, or ``index`` is missing/out of range.
        FileNotFoundError: the path does not exist.
    """
    p = Path(path)
    if p.is_dir():
        from cbp_prio.sources.av2 import load_scenario

        return load_scenario(p)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such scene file or folder")
    with np.load(p, allow_pickle=False) as data:
        is_scene_file = "format_version" in data.files
    if is_scene_file:
        from cbp_prio.scene import load_scene

        return load_scene(p)
    from cbp_prio.sources.shards import read_shard

    scenes = read_shard(p)
    if index is None:
        if len(scenes) != 1:
            raise SceneError(f"{p}: shard holds {len(scenes)} scenes; pick one with --index")
        index = 0
    if not 0 <= index < len(scenes):
        raise SceneError(f"{p}: --index {index} out of range (shard holds {len(scenes)} scenes)")
    return scenes[index]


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
        scene = load_any_scene(args.scene, args.index)
        predictor = (
            Predictor.load(args.models, threads=args.threads)
            if args.models
            else Predictor.default(threads=args.threads)
        )
        sel = select(scene, args.budget, strategy=args.strategy, predictor=predictor, seed=args.seed)
    except SceneError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(sel.to_dict(), indent=1))
        return 0
    names = dict(zip(scene.ids.tolist(), scene.id_names.tolist(), strict=True)) if scene.id_names is not None else {}
    print(f"scene {args.scene}: {scene.num_agents} agents, ego {scene.ego_id}, model {sel.model_version}")
    print(f"strategy {sel.strategy}, budget {sel.budget}: {len(sel.selected_ids)} selected")
    unit = "nats" if sel.strategy != "distance" else "-m"
    for rank, i in enumerate(sel.selected_ids.tolist(), start=1):
        label = f" ({names[i]})" if i in names else ""
        print(f"  {rank:2d}. id {i}{label}  score {sel.scores[i]:.4f} {unit}")
    print(f"context: {len(sel.context_ids)}, invalid now: {len(sel.invalid_ids)}, beyond cap: {len(sel.dropped_ids)}")
    print("timings ms: " + ", ".join(f"{k} {v:.2f}" for k, v in sel.timings_ms.items()))
    return 0
