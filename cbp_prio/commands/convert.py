"""``cbp-prio convert --from {av2,womd} SRC --out DIR``: real scenarios -> the shard format of generated scenes."""

from __future__ import annotations

import argparse
import json
import sys

HELP = "convert Argoverse 2 or Waymo Open Motion scenarios to a shard data folder (train/evaluate/report/mine)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    from cbp_prio.sources.convert import DEFAULT_AV2_SCENES_PER_SHARD, SOURCE_KINDS

    parser.add_argument("--from", dest="kind", required=True, choices=SOURCE_KINDS, help="source dataset")
    parser.add_argument(
        "src", help="av2: a scenario folder or a folder of them; womd: a scenario TFRecord file or a folder of them"
    )
    parser.add_argument("--out", required=True, help="data folder to write (an interrupted run resumes there)")
    parser.add_argument("--workers", type=int, default=1, help="processes converting shards in parallel")
    parser.add_argument(
        "--scenes-per-shard",
        type=int,
        default=DEFAULT_AV2_SCENES_PER_SHARD,
        help="av2: scenario folders per shard (womd: one shard per TFRecord file)",
    )
    parser.add_argument(
        "--skip-bad", action="store_true", help="leave out bad scenarios (listed in the index) instead of stopping"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Convert and print a one-line JSON summary.

    Args:
        args: parsed arguments.

    Returns:
        Exit code (2 on bad input).
    """
    from cbp_prio.scene import SceneError
    from cbp_prio.sources.convert import ConvertConfig, ConvertError, convert
    from cbp_prio.sources.shards import ShardError

    try:
        config = ConvertConfig(
            kind=args.kind, scenes_per_shard=args.scenes_per_shard, errors="skip" if args.skip_bad else "raise"
        )
        index = convert(args.src, args.out, config, workers=max(1, args.workers), progress=not args.no_progress)
    except (ConvertError, SceneError, ShardError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary = index["summary"] | {"shards": len(index["shards"]), "out": str(args.out)}
    print(json.dumps(summary))
    for s in index["skipped"]:
        print(f"skipped: {s}", file=sys.stderr)
    return 0
