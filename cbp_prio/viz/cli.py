"""``cbp-prio show SCENE -o scene.png``: render a scene to an image.

SCENE is a scene ``.npz`` (`cbp_prio.load_scene`), an Argoverse 2 scenario folder
(`cbp_prio.sources.av2.load_scenario`), or a shard file of many scenes with ``--index I``.
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.scene import Scene, SceneError, scene_from_npz_dict

HELP: Final = "render a scene (.npz, AV2 scenario folder, or shard file + --index) to an image"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``show`` options to a parser.

    Args:
        parser: the subcommand parser.
    """
    parser.add_argument(
        "scene", metavar="SCENE", type=Path, help="scene .npz, AV2 scenario folder, or shard file"
    )
    parser.add_argument(
        "-o", "--output", type=Path, default=Path("scene.png"), help="image file (default scene.png)"
    )
    parser.add_argument("--index", type=int, default=None, help="scene index inside a shard file")
    parser.add_argument("--radius", type=float, default=60.0, help="half-width of the view [m] (default 60)")
    parser.add_argument(
        "--highlight", type=int, nargs="*", default=[], metavar="ID", help="agent ids to highlight"
    )
    parser.add_argument("--labels", action="store_true", help="label every agent with its id")
    parser.add_argument("--title", default=None, help="plot title (default: the scene's name)")
    parser.add_argument("--dpi", type=int, default=150, help="resolution (default 150)")


def load_any_scene(path: Path, index: int | None = None) -> Scene:
    """Load a scene from a scene ``.npz``, an AV2 scenario folder, or a shard file.

    Args:
        path: scene file, AV2 scenario folder, or shard file.
        index: scene index inside a shard; must be None for single-scene inputs.

    Returns:
        The scene.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        OSError: a shard file is corrupt (``cbp_prio.sources.shards.ShardError``).
        SceneError: the file is not a scene, or ``--index`` is missing / out of range for a shard.
    """
    if path.is_dir():
        from cbp_prio.sources.av2 import load_scenario

        return load_scenario(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such scene file or folder")
    with np.load(path, allow_pickle=False) as data:
        keys = set(data.files)
        if "format_version" in keys:
            if index not in (None, 0):
                raise SceneError(f"{path}: a single scene file has no scene {index}")
            return scene_from_npz_dict(data)
    if index is None:
        raise SceneError(f"{path}: looks like a shard of several scenes; pass --index I")
    return _shard_scene(path, index)


def _shard_scene(path: Path, index: int) -> Scene:
    shards: Any
    try:  # the shard API; fall back to its documented layout (scene i under prefix s{i:04d}/)
        shards = importlib.import_module("cbp_prio.sources.shards")
    except ImportError:
        shards = None
    if shards is not None:
        scenes = shards.read_shard(path)
        if not 0 <= index < len(scenes):
            raise SceneError(f"{path}: --index {index} out of range for {len(scenes)} scenes")
        scene: Scene = scenes[index]
        return scene
    prefix = f"s{index:04d}/"
    with np.load(path, allow_pickle=False) as data:
        if f"{prefix}format_version" not in data.files:
            raise SceneError(f"{path}: no scene with --index {index} (no keys with prefix {prefix!r})")
        return scene_from_npz_dict(data, prefix=prefix)


def run(args: argparse.Namespace) -> int:
    """Render the scene named in ``args``.

    Args:
        args: parsed ``show`` arguments.

    Returns:
        0 on success, 2 when the scene cannot be read.
    """
    from cbp_prio.viz.scene_plot import save_scene_plot

    try:
        scene = load_any_scene(args.scene, args.index)
    except (OSError, SceneError) as err:  # FileNotFoundError, shards.ShardError
        print(f"cbp-prio show: {err}")
        return 2
    title = args.title
    if title is None:
        title = args.scene.name + (f" [{args.index}]" if args.index is not None else "")
    out = save_scene_plot(
        scene,
        args.output,
        dpi=args.dpi,
        highlight_ids=args.highlight,
        view_radius_m=args.radius,
        label_ids=args.labels,
        title=title,
    )
    valid_now = int(scene.current_valid.sum())
    print(f"wrote {out} ({scene.num_agents} agents, {valid_now} present now, {scene.num_lanes} lanes)")
    return 0
