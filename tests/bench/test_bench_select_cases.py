"""``cbp-prio bench-select --lanes``: the realistic-map cases (synthetic city grid, AV2 fixture) and their JSON."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.bench.select import bench_cases, busy_note, find_av2_fixture
from cbp_prio.cli import main
from cbp_prio.config import FeatureConfig, TrafficLightState
from cbp_prio.features import LANE_FEATURES, build_features, near_lane_pieces
from cbp_prio.runtime import Predictor
from cbp_prio.scene import Scene
from cbp_prio.sources.synthetic import urban_scene
from tests.conftest import AV2_SCENARIO_DIR

CASE_KEYS = {"agents", "lanes", "budget", "strategy", "ort_p50_ms", "ort_p99_ms", "stages_ms"}
"""Keys every entry of ``cases`` has (read by scripts)."""


def test_urban_scene_has_the_lane_pieces_of_a_recorded_city_map() -> None:
    cfg = FeatureConfig()
    scene = urban_scene(64, seed=3)
    assert scene.num_agents == 64 and scene.ego_index != 0
    assert near_lane_pieces(scene, cfg) >= 250
    assert scene.num_lanes > 4 * near_lane_pieces(scene, cfg)  # the map reaches beyond the lane radius
    f = build_features(scene, cfg)
    assert f.num_agents == 64 and f.num_lanes == cfg.max_lanes  # the cap keeps the nearest pieces
    assert f.lane_points.shape[2] == LANE_FEATURES
    assert f.lane_points[:, 0, 8].any() and not f.lane_points[:, 0, 8].all()  # junction and street pieces
    assert scene.lane_tl_state is not None and set(np.unique(scene.lane_tl_state)) > {TrafficLightState.NONE}
    assert (scene.types == 2).any() and (scene.types == 1).sum() > 50  # pedestrians beside vehicles
    speed = np.linalg.norm(scene.history_velocity[:, -1], axis=-1)
    assert np.all(np.linalg.norm(scene.current_xy - scene.current_xy[scene.ego_index], axis=1) < 80.0)
    assert speed[scene.ego_index] > 0
    again = urban_scene(64, seed=3)
    np.testing.assert_array_equal(again.history_xy, scene.history_xy)
    np.testing.assert_array_equal(again.lane_xy, scene.lane_xy)


def test_urban_scene_takes_more_lanes_per_direction_for_more_pieces() -> None:
    sparse, dense = urban_scene(8, min_lane_pieces=100), urban_scene(8, min_lane_pieces=400)
    assert 100 <= near_lane_pieces(sparse) < 400 <= near_lane_pieces(dense)
    with pytest.raises(ValueError, match="densest grid"):
        urban_scene(8, min_lane_pieces=100_000)


def test_bench_cases_time_every_strategy_with_the_stage_split(tiny_model_dir: Path) -> None:
    pred = Predictor.load(tiny_model_dir)
    scenes = {"urban-A6": urban_scene(6, min_lane_pieces=50, config=pred.feature_config)}
    cases = bench_cases({"onnxruntime": pred}, scenes, [2], ["mi", "distance"], repeats=2, warmup=1)
    assert [c["strategy"] for c in cases] == ["mi", "distance"]
    for c in cases:
        assert set(c) >= CASE_KEYS and c["scene"] == "urban-A6"
        assert c["agents"] == 6 and c["lanes"] >= 50 and c["lanes_kept"] == pred.feature_config.max_lanes
        assert set(c["stages_ms"]) == {"features", "graph", "final", "total"}
        assert c["stages_ms"]["features"] > 0 and c["stages_ms"]["graph"] > 0
        assert c["stages_ms"]["total"] >= c["stages_ms"]["features"] + c["stages_ms"]["final"]
        assert 0 < c["ort_p50_ms"] <= c["ort_p99_ms"] and len(c["loadavg"]) == 3
    mi, distance = cases
    assert mi["timings_ms"]["conditionals"] > 0 and distance["timings_ms"]["conditionals"] == 0.0


def test_the_av2_fixture_is_found_beside_the_repository_from_any_working_folder(tmp_path: Path) -> None:
    here = os.getcwd()
    try:
        os.chdir(tmp_path)  # no ../shared here: the repository's is used
        found = find_av2_fixture()
    finally:
        os.chdir(here)
    if AV2_SCENARIO_DIR.is_dir():
        assert found is not None and found.resolve() == AV2_SCENARIO_DIR.resolve()
    else:
        assert found is None
    assert find_av2_fixture(tmp_path / "given") == tmp_path / "given"


def test_bench_cases_on_the_av2_fixture(tiny_model_dir: Path, av2_scene: Scene) -> None:
    pred = Predictor.load(tiny_model_dir)
    (case,) = bench_cases({"onnxruntime": pred}, {"av2": av2_scene}, [4], ["mi"], repeats=1, warmup=0)
    assert set(case) >= CASE_KEYS
    assert case["agents"] == av2_scene.num_agents == 26
    assert case["lanes"] == case["lanes_kept"] > 40  # fewer pieces within the radius than the cap


def test_bench_select_lanes_writes_cases_with_the_default_strategy(tiny_model_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "cases.json"
    missing = tmp_path / "no_av2"  # the AV2 scene is skipped with a note, the city grid still runs
    assert main(["bench-select", "--models", str(tiny_model_dir), "--no-torch", "--agents", "6", "--lanes", "40",
                 "--strategies", "distance", "--budgets", "2", "--repeats", "2", "--av2", str(missing),
                 "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["strategies"] == ["mi", "distance"]  # the default strategy is always timed
    assert [(c["scene"], c["strategy"]) for c in doc["cases"]] == [("urban-A6", "mi"), ("urban-A6", "distance")]
    for c in doc["cases"]:
        assert set(c) >= CASE_KEYS and c["agents"] == 6 and c["lanes"] >= 40
    assert any("no_av2" in note for note in doc["notes"])
    machine = doc["machine"]
    assert len(machine["loadavg_before"]) == 3 and len(machine["loadavg_after"]) == 3


def test_bench_select_lanes_refuses_an_unknown_strategy(tiny_model_dir: Path) -> None:
    with pytest.raises(SystemExit, match="unknown strategies"):
        main(["bench-select", "--models", str(tiny_model_dir), "--no-torch", "--agents", "6", "--lanes", "40",
              "--strategies", "no-such", "--budgets", "2", "--repeats", "1"])


@pytest.mark.parametrize(
    ("before", "after", "busy"),
    [([0.1, 0.1, 0.1], [0.4, 0.2, 0.1], False), ([0.3, 0.1, 0.1], [2.5, 1.0, 0.5], True),
     ([float("nan")] * 3, [float("nan")] * 3, False)],
    ids=["quiet", "busy-after", "no-load-average"],
)
def test_busy_note_flags_a_run_that_shared_the_cpus(before: list[float], after: list[float], busy: bool) -> None:
    note = busy_note({"logical_cpus": 2, "loadavg_before": before, "loadavg_after": after})
    assert (note is not None) == busy
    if note is not None:
        assert "2.50 on 2 logical CPUs" in note and "ratios" in note
