"""Interventional training data: counterfactual branches (helper E's ``cbp-prio counterfactuals``) as scenes.

Each ego-plan branch of a counterfactual folder (brake, accelerate, lane change / stop before a
junction, executed by TraCI while SUMO's drivers react) becomes one ordinary scene: the recorded
history, the ego's executed plan as its future, every other agent's counterfactual future as
theirs. Trained on these (with the ego as the query), "conditional on the ego's plan" is
p(others | do(ego plan)). The scenes are written as an ordinary shard folder, one output shard per
counterfactual shard under the same name, so the folder grows with its source (shards already
written are kept: re-running resumes) and `cbp_prio.model.data.FeatureArrays` caches it as any other.

Usage: ``python -m cbp_prio.model.interventional --cf data/cf-train [data/cf-train-b ...] --out data/cf-train-scenes``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cbp_prio.scene import Scene


def branch_scenes(scene: Scene, branches: list[Any]) -> list[Scene]:
    """Scenes whose futures are those of the given branches.

    Args:
        scene: the factual scene (history and factual future).
        branches: `cbp_prio.sources.sumo.counterfactual.Branch` objects of that scene.

    Returns:
        One scene per branch: the same history, future ``branch.future_xy`` / ``future_valid``
        (the ego's row is its executed plan).
    """
    out = []
    for br in branches:
        fut = np.asarray(br.future_xy, np.float64).copy()
        valid = np.asarray(br.future_valid, bool).copy()
        ego = scene.ego_index
        if br.agent == ego:
            fut[ego] = br.query_future_xy
            valid[ego] = br.query_future_valid
        out.append(dataclasses.replace(scene, future_xy=fut, future_valid=valid))
    return out


def materialise(
    cf_dir: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    progress: bool = True,
) -> Path:
    """Write the ego-plan branches of one or more counterfactual folders as an ordinary shard folder.

    Args:
        cf_dir: a counterfactual folder (its complete shards are read), or several: their branches go
            into one folder, each output shard named ``<source folder name>-<shard file>`` (one source:
            the shard's own name, as before).
        out_dir: destination; shards already there are kept.
        progress: show a progress bar.

    Returns:
        The index path of ``out_dir`` (its records carry ``network_kind`` and the branch kinds).

    Raises:
        ValueError: no source, two sources with the same folder name, or a shard whose scene and
            record counts differ.
    """
    from tqdm import tqdm

    from cbp_prio.sources.shards import file_sha256, load_index, read_shard, write_index, write_shard
    from cbp_prio.sources.sumo.counterfactual import EGO_PLANS, read_records, record_branches

    sources = [Path(cf_dir)] if isinstance(cf_dir, str | os.PathLike) else [Path(d) for d in cf_dir]
    if not sources:
        raise ValueError("materialise: no counterfactual folder given")
    names = [src.name for src in sources]
    if len(set(names)) != len(names):
        raise ValueError(f"materialise: counterfactual folders must have distinct names, got {names}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    indexes = [load_index(src) for src in sources]
    records = []
    for src, index in zip(sources, indexes, strict=True):
        for rec in tqdm(index["shards"], desc=f"branches of {src.name}", disable=not progress):
            name = rec["file"] if len(sources) == 1 else f"{src.name}-{rec['file']}"
            target = out / name
            kinds: dict[str, int] = {}
            if not target.exists():
                scenes = read_shard(src / rec["file"])
                cfs = read_records(src / rec["counterfactual_file"])
                if len(cfs) != len(scenes):
                    raise ValueError(f"{src / rec['file']}: {len(scenes)} scenes but {len(cfs)} records")
                made: list[Scene] = []
                for scene, cf in zip(scenes, cfs, strict=True):
                    branches = [b for b in record_branches(cf) if b.kind in EGO_PLANS]
                    made.extend(branch_scenes(scene, branches))
                    for b in branches:
                        kinds[b.kind.name] = kinds.get(b.kind.name, 0) + 1
                sha256 = write_shard(target, made)
                n = len(made)
            else:
                sha256 = file_sha256(target)
                n = len(read_shard(target))
            records.append(
                {
                    "file": name,
                    "num_scenes": n,
                    "sha256": sha256,
                    "network_kind": rec.get("network_kind", "all"),
                    "source": str(src / rec["file"]),
                    "branch_kinds": kinds or None,
                }
            )
    one = len(sources) == 1
    return write_index(
        out,
        {
            "format": "cbp-prio-shards",
            "generator": "cbp_prio.model.interventional (ego-plan branches of counterfactual folders)",
            "source": str(sources[0]) if one else [str(src) for src in sources],
            "arguments": indexes[0].get("arguments") if one else [ix.get("arguments") for ix in indexes],
            "seed_policy": indexes[0].get("seed_policy"),
            "complete": True,
            "shards": records,
        },
    )


def main() -> None:
    """Command line: ``--cf DIR [DIR ...] --out DIR``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cf", required=True, nargs="+", help="counterfactual folder(s) (`cbp-prio counterfactuals`)")
    p.add_argument("--out", required=True, help="shard folder to write")
    args = p.parse_args()
    path = materialise(args.cf, args.out)
    print(json.dumps({"index": str(path)}))


if __name__ == "__main__":
    main()
