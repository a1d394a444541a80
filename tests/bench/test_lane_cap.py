"""`cbp-prio lane-cap`: the lane cap against keeping more lane pieces, on scenes where it binds (tiny model)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cbp_prio.bench.lane_cap import lane_cap_study
from cbp_prio.cli import main
from cbp_prio.runtime import Predictor
from cbp_prio.sources.shards import shard_name, write_index, write_shard
from cbp_prio.sources.synthetic import synthetic_scene, urban_scene


@pytest.fixture(scope="module")
def many_lanes(tmp_path_factory: pytest.TempPathFactory, tiny_model_dir: Path) -> Path:
    """Two city-grid scenes with 100+ lane pieces within the radius (the cap of 64 binds) and one with few."""
    fc = Predictor.load(tiny_model_dir).feature_config
    root = tmp_path_factory.mktemp("lane_cap")
    scenes = [urban_scene(10, min_lane_pieces=100, seed=s, config=fc) for s in (1, 2)] + [synthetic_scene(8, seed=3)]
    write_shard(root / shard_name(0), scenes)
    write_index(root, {"shards": [{"file": shard_name(0), "num_scenes": len(scenes)}]})
    return root


def test_lane_cap_study(many_lanes: Path, tiny_model_dir: Path) -> None:
    out = lane_cap_study(many_lanes, tiny_model_dir, 10, caps=[32, 64], radii=[120.0], progress=False)
    assert out["scenes"] == 3 and out["agents"] > 0
    assert out["pieces_within_radius"]["scenes_cap_binds"] == 2
    v = out["variants"]
    assert list(v) == ["shipped", "uncapped", "cap_32", "radius_120"]  # cap 64 is the shipped config
    assert v["shipped"]["lane_pieces_kept_max"] == 64 and v["uncapped"]["lane_pieces_kept_max"] > 64
    assert v["cap_32"]["lane_pieces_kept_max"] == 32 and v["uncapped"]["max_lanes"] is None
    assert v["radius_120"]["lane_pieces_kept_mean"] >= v["uncapped"]["lane_pieces_kept_mean"]
    # the extra pieces reach the model: its marginals change where the cap binds
    assert v["uncapped"]["shipped_minus_this_wade6_m"] != 0.0
    assert v["shipped"]["shipped_minus_this_wade6_m"] == 0.0
    change = (v["shipped"]["wade6_m"] - v["uncapped"]["wade6_m"]) / v["uncapped"]["wade6_m"]
    assert out["shipped_vs_uncapped_relative_wade6_change"] == pytest.approx(change)
    assert out["target_met"] == (abs(change) <= 0.01)


def test_lane_cap_command(many_lanes: Path, tiny_model_dir: Path, tmp_path: Path) -> None:
    js = tmp_path / "cap.json"
    assert main(["lane-cap", "--data", str(many_lanes), "--models", str(tiny_model_dir), "--max-scenes", "2",
                 "--caps", "--radii", "--json", str(js), "--no-progress"]) == 0
    res = json.loads(js.read_text())
    assert res["scenes"] == 2 and set(res["variants"]) == {"shipped", "uncapped"}
    with pytest.raises(SystemExit, match="positive"):
        main(["lane-cap", "--data", str(many_lanes), "--max-scenes", "0"])
