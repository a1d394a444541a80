"""``cbp-prio show SCENE -o scene.png``: render a scene to an image.

SCENE is anything `cbp_prio.sources.load_scene_from_path` reads: a scene ``.npz``, a shard or
data folder with ``--index I``, an Argoverse 2 scenario folder or parquet, or a WOMD TFRecord.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Final

from cbp_prio.scene import SceneError
from cbp_prio.sources.loading import load_scene_from_path

HELP: Final = "render a scene (.npz, shard or data folder + --index, AV2 folder, WOMD TFRecord) to an image"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``show`` options to a parser.

    Args:
        parser: the subcommand parser.
    """
    parser.add_argument("scene", metavar="SCENE", type=Path, help="scene .npz, AV2 scenario folder, or shard file")
    parser.add_argument("-o", "--output", type=Path, default=Path("scene.png"), help="image file (default scene.png)")
    parser.add_argument("--index", type=int, default=None, help="scene index inside a shard file")
    parser.add_argument("--radius", type=float, default=60.0, help="half-width of the view [m] (default 60)")
    parser.add_argument("--highlight", type=int, nargs="*", default=[], metavar="ID", help="agent ids to highlight")
    parser.add_argument("--labels", action="store_true", help="label every agent with its id")
    parser.add_argument("--title", default=None, help="plot title (default: the scene's name)")
    parser.add_argument("--dpi", type=int, default=150, help="resolution (default 150)")


def run(args: argparse.Namespace) -> int:
    """Render the scene named in ``args``.

    Args:
        args: parsed ``show`` arguments.

    Returns:
        0 on success, 2 when the scene cannot be read.
    """
    from cbp_prio.viz.scene_plot import PlotOptions, save_scene_plot

    try:
        scene = load_scene_from_path(args.scene, args.index)
    except (OSError, SceneError) as err:  # FileNotFoundError, shards.ShardError
        print(f"cbp-prio show: {err}")
        return 2
    title = args.title
    if title is None:
        title = args.scene.name + (f" [{args.index}]" if args.index is not None else "")
    options = PlotOptions(
        highlight_ids=tuple(args.highlight), view_radius_m=args.radius, label_ids=args.labels, title=title
    )
    out = save_scene_plot(scene, args.output, dpi=args.dpi, options=options)
    valid_now = int(scene.current_valid.sum())
    print(f"wrote {out} ({scene.num_agents} agents, {valid_now} present now, {scene.num_lanes} lanes)")
    return 0
