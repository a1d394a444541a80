"""Data-parallel training builds the feature cache once: rank 0 builds, the other ranks wait and read it."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import torch
import torch.multiprocessing as mp
from model_helpers import following_scene, tiny_config

from cbp_prio.sources.shards import write_index, write_shard


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rank_main(rank: int, world: int, port: int, data: str, log: str) -> None:
    import os

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    import datetime

    from cbp_prio.model import data as data_mod
    from cbp_prio.model import train as train_mod

    torch.distributed.init_process_group("gloo", rank=rank, world_size=world, timeout=datetime.timedelta(seconds=120))
    original = data_mod.FeatureArrays.load

    def recording_load(data_dir, features, **kw):  # type: ignore[no-untyped-def]
        cache = data_mod._cache_dir(Path(data_dir), features)
        complete = any(cache.glob("all-*/cache.json")) if cache.exists() else False
        with open(log, "a") as fh:
            fh.write(json.dumps({"rank": rank, "cache_complete_on_entry": complete}) + "\n")
        return original(data_dir, features, **kw)

    data_mod.FeatureArrays.load = staticmethod(recording_load)  # type: ignore[method-assign]
    try:
        arrays = train_mod._load_features_once(data, tiny_config(), rank, world, progress=False)
        assert arrays.num_scenes == 40
    finally:
        torch.distributed.destroy_process_group()


def test_rank_0_alone_builds_the_feature_cache(tmp_path: Path) -> None:
    root = tmp_path / "data"
    root.mkdir()
    rng = np.random.default_rng(0)
    write_shard(root / "shard-00000.npz", [following_scene(rng, 4) for _ in range(40)])
    write_index(root, {"shards": [{"file": "shard-00000.npz", "num_scenes": 40}]})
    log = tmp_path / "calls.jsonl"
    mp.spawn(_rank_main, args=(2, _free_port(), str(root), str(log)), nprocs=2, join=True)
    calls = {c["rank"]: c["cache_complete_on_entry"] for c in map(json.loads, log.read_text().splitlines())}
    assert calls == {0: False, 1: True}, calls  # rank 1 only ever reads a complete cache
