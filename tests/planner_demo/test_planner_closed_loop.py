"""A short closed-loop episode in SUMO runs end to end and reports its figures; geometry helpers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from planner_demo.config import LoopConfig
from planner_demo.geometry import box_corners, box_distance, boxes_overlap
from planner_demo.scene_builder import sumo_angle, sumo_heading

pytest.importorskip("libsumo")


def test_episode_end_to_end(workdir: Path, tmp_path: Path) -> None:
    from planner_demo.closed_loop import run_episode
    from planner_demo.frames import save_frames
    from planner_demo.io import summarize, write_json_atomic

    res = run_episode("merge", 0, "cv", 4, workdir, LoopConfig(duration_s=10.0, warmup_s=15.0), record=True)
    m = res.metrics
    assert m.scenario == "merge" and m.strategy == "cv" and m.budget == 4
    assert m.cycles >= 20
    assert m.sim_time_s > 5.0
    assert m.progress_m > 20.0
    assert 0.0 < m.route_completion <= 1.0
    assert np.isfinite(m.cycle_ms_p50) and m.cycle_ms_p99 >= m.cycle_ms_p50
    assert m.mean_abs_jerk_mps3 >= 0.0
    assert m.min_distance_m >= 0.0
    assert m.predicted_mean <= 4.0
    assert len(res.frames) == m.cycles
    png = save_frames(res.frames, tmp_path / "frames.png", m)
    assert png.stat().st_size > 10_000
    out = write_json_atomic(tmp_path / "ep.json", {"episodes": [m.to_json()], "summary": summarize([res])})
    data = json.loads(out.read_text())
    assert data["summary"]["episodes"] == 1
    assert data["episodes"][0]["collided"] in (True, False)


def test_angles_round_trip() -> None:
    for angle in (0.0, 45.0, 90.0, 180.0, 270.0, 359.0):
        assert abs(sumo_angle(sumo_heading(angle)) - angle) < 1e-9
    assert abs(sumo_heading(90.0)) < 1e-12  # SUMO east = +x


def test_box_overlap_and_distance() -> None:
    ego = box_corners(np.zeros((1, 2)), np.zeros(1), np.array([4.0]), np.array([2.0]))[0]
    others = box_corners(np.array([[3.0, 0.0], [10.0, 0.0], [0.0, 5.0]]), np.array([0.0, 0.0, np.pi / 2]),
                         np.full(3, 4.0), np.full(3, 2.0))
    assert boxes_overlap(ego, others).tolist() == [True, False, False]
    np.testing.assert_allclose(box_distance(ego, others), [0.0, 6.0, 2.0], atol=1e-9)


def test_cli_writes_json_and_frames(workdir: Path, tmp_path: Path) -> None:
    from planner_demo.cli import main

    out, png = tmp_path / "run.json", tmp_path / "run.png"
    code = main(["--scenario", "roundabout", "--episodes", "1", "--budget", "all", "--strategy", "cv",
                 "--seed", "3", "--duration-s", "3", "--json", str(out), "--frames", str(png),
                 "--workdir", str(workdir)])
    assert code == 0
    data = json.loads(out.read_text())
    assert data["budget"] == "all" and data["summary"]["episodes"] == 1
    assert data["episodes"][0]["scenario"] == "roundabout"
    assert png.exists()


def test_experiment_grid_skips_duplicates() -> None:
    from planner_demo.cli import parse_budget
    from planner_demo.experiment import grid

    runs = grid(["mi", "distance", "all", "cv"], [1, 8, None])
    assert ("all", None) in runs and ("all", 1) not in runs
    assert ("mi", None) not in runs and ("cv", None) in runs
    assert len(runs) == 2 * 2 + 1 + 3
    assert parse_budget("all") is None and parse_budget("4") == 4
