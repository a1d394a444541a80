"""Interventional training data: counterfactual branches (helper E's ``cbp-prio counterfactuals``) as scenes.

Each ego-plan branch of a counterfactual folder (brake, accelerate, lane change / stop before a
junction, executed by TraCI while SUMO's drivers react) becomes one ordinary scene: the recorded
history, the ego's executed plan as its future, every other agent's counterfactual future as
theirs. Trained on these (with the ego as the query), "conditional on the ego's plan" is
p(others | do(ego plan)). The scenes are written as an ordinary shard folder, one output shard per
counterfactual shard under the same name, so the folder grows with its source (shards already
written are kept: re-running resumes) and `cbp_prio.model.data.FeatureArrays` caches it as any other.

With ``agent_plans`` (``--agent-plans``; the folder made with ``cbp-prio counterfactuals --agent-plans
N``) the agent-plan branches (agent j brakes, accelerates or changes lane while the ego and the others
are SUMO-driven) become scenes too, one more output shard per counterfactual shard, named
``agent-plans-<shard>``: agent j's executed plan is its future, and the shard's index record lists
j per scene as ``query_index``, which makes j the scene's designated query agent in training
(`cbp_prio.model.data`): those scenes teach p(ego, others | do(agent j's plan)), the direction in
which an agent affects the ego. The ego-plan shards are the same with and without the option.

Usage: ``python -m cbp_prio.model.interventional --cf data/cf-train [data/cf-train-b ...] --out data/cf-train-scenes
[--agent-plans]``.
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


AGENT_PLAN_PREFIX = "agent-plans-"
"""Output shards of the agent-plan branches are named ``agent-plans-<ego-plan shard name>``."""


def materialise(
    cf_dir: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    progress: bool = True,
    agent_plans: bool = False,
) -> Path:
    """Write the ego-plan (and agent-plan) branches of one or more counterfactual folders as a shard folder.

    Args:
        cf_dir: a counterfactual folder (its complete shards are read), or several: their branches go
            into one folder, each output shard named ``<source folder name>-<shard file>`` (one source:
            the shard's own name, as before).
        out_dir: destination; shards already there are kept.
        progress: show a progress bar.
        agent_plans: also write the agent-plan branches, shard ``agent-plans-<name>`` after each
            ego-plan shard, with the planned agent of each scene as ``query_index`` (module docstring);
            a source folder made without ``--agent-plans`` has none, and gets no such shards.

    Returns:
        The index path of ``out_dir`` (its records carry ``network_kind`` and the branch kinds).

    Raises:
        ValueError: no source, two sources with the same folder name, or a shard whose scene and
            record counts differ.
    """
    from tqdm import tqdm

    from cbp_prio.sources.shards import file_sha256, load_index, read_shard, write_index, write_shard
    from cbp_prio.sources.sumo.counterfactual import EGO_PLANS, index_has_agent_plans, read_records, record_branches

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
            records.append(_shard_record(name, n, sha256, src, rec, kinds))
            if agent_plans and index_has_agent_plans(index):
                records.append(_agent_plan_shard(src, rec, out, AGENT_PLAN_PREFIX + name))
    one = len(sources) == 1
    return write_index(
        out,
        {
            "format": "cbp-prio-shards",
            "generator": "cbp_prio.model.interventional (ego-plan "
            + ("and agent-plan " if agent_plans else "") + "branches of counterfactual folders)",
            "source": str(sources[0]) if one else [str(src) for src in sources],
            "arguments": indexes[0].get("arguments") if one else [ix.get("arguments") for ix in indexes],
            "seed_policy": indexes[0].get("seed_policy"),
            "complete": True,
            "shards": records,
        },
    )


def _shard_record(
    name: str, n: int, sha256: str, src: Path, rec: dict[str, Any], kinds: dict[str, int]
) -> dict[str, Any]:
    """The index record of an output shard made from the counterfactual shard ``rec`` of ``src``."""
    return {
        "file": name,
        "num_scenes": n,
        "sha256": sha256,
        "network_kind": rec.get("network_kind", "all"),
        "source": str(src / rec["file"]),
        "branch_kinds": kinds or None,
    }


def _agent_plan_shard(src: Path, rec: dict[str, Any], out: Path, name: str) -> dict[str, Any]:
    """Write (or keep) the agent-plan scenes of one counterfactual shard; its index record with ``query_index``.

    The planned agents are read from the counterfactual records also when the shard is kept (a
    resume), so the record is the same either way.
    """
    from cbp_prio.sources.shards import file_sha256, read_shard, write_shard
    from cbp_prio.sources.sumo.counterfactual import AGENT_PLANS, read_records, record_branches

    cfs = read_records(src / rec["counterfactual_file"])
    per_scene = [[b for b in record_branches(cf) if b.kind in AGENT_PLANS] for cf in cfs]
    kinds: dict[str, int] = {}
    for branches in per_scene:
        for b in branches:
            kinds[b.kind.name] = kinds.get(b.kind.name, 0) + 1
    query = [b.agent for branches in per_scene for b in branches]
    target = out / name
    if target.exists():
        sha256 = file_sha256(target)
        n = len(read_shard(target))
    else:
        scenes = read_shard(src / rec["file"])
        if len(cfs) != len(scenes):
            raise ValueError(f"{src / rec['file']}: {len(scenes)} scenes but {len(cfs)} records")
        made = [s for scene, branches in zip(scenes, per_scene, strict=True) for s in branch_scenes(scene, branches)]
        sha256 = write_shard(target, made)
        n = len(made)
    if n != len(query):
        raise ValueError(f"{target}: {n} scenes, but its source has {len(query)} agent-plan branches")
    return _shard_record(name, n, sha256, src, rec, kinds) | {"query_index": query}


def main() -> None:
    """Command line: ``--cf DIR [DIR ...] --out DIR [--agent-plans]``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cf", required=True, nargs="+", help="counterfactual folder(s) (`cbp-prio counterfactuals`)")
    p.add_argument("--out", required=True, help="shard folder to write")
    p.add_argument("--agent-plans", action="store_true",
                   help="also the agent-plan branches (folders made with --agent-plans), agent j the query")
    args = p.parse_args()
    path = materialise(args.cf, args.out, agent_plans=args.agent_plans)
    print(json.dumps({"index": str(path)}))


if __name__ == "__main__":
    main()
