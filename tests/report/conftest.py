"""Fixtures of the report tests: the committed tiny model and a tiny two-shard data folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from cbp_prio.runtime import Predictor
from cbp_prio.sources.shards import shard_name, write_index, write_shard
from cbp_prio.sources.synthetic import synthetic_scene

SCENES_PER_SHARD = 3


@pytest.fixture(scope="session")
def report_models(tiny_model_dir: Path) -> Path:
    """The committed tiny random model (tests/data/tiny_model; no torch needed)."""
    return tiny_model_dir


@pytest.fixture(scope="session")
def report_predictor(report_models: Path) -> Predictor:
    """The tiny model's predictor."""
    return Predictor.load(report_models)


@pytest.fixture(scope="session")
def report_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A data folder of 2 shards x 3 synthetic scenes (12-16 agents, ground-truth futures)."""
    root = tmp_path_factory.mktemp("report_data")
    records = []
    for s in range(2):
        scenes = [synthetic_scene(12 + 2 * i, seed=10 * s + i) for i in range(SCENES_PER_SHARD)]
        write_shard(root / shard_name(s), scenes)
        records.append({"file": shard_name(s), "num_scenes": len(scenes)})
    write_index(root, {"shards": records})
    return root
