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
    assert m.unaccounted_agents == 0  # every vehicle within 50 m had a prediction
    assert m.in_range_mean >= m.top_in_range_mean + m.cheap_in_range_mean - 1e-9
    assert m.conditional_rows_mean == 0.0  # cv: no query-head rows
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
    ep = data["episodes"][0]
    assert ep["scenario"] == "roundabout"
    assert {"unaccounted_agents", "at_fault", "collision_kind", "conditional_rows_mean"} <= set(ep)
    assert ep["unaccounted_agents"] == 0 and isinstance(ep["at_fault"], bool)
    assert ep["collision_kind"] in (None, "ego_rear_ends", "rear_ended", "side_junction")
    assert png.exists()


def test_model_episode_two_tiers(workdir: Path) -> None:
    """With the model: top-tier agents are predicted for every candidate (P * N rows), the rest get the
    marginal, and no vehicle within 50 m is left out."""
    from planner_demo.closed_loop import run_episode
    from planner_demo.predictions import ProviderUnavailableError, make_provider

    try:
        provider = make_provider("mi")
    except ProviderUnavailableError as exc:
        pytest.skip(f"no model: {exc}")
    res = run_episode("left_turn", 0, "mi", 1, workdir, LoopConfig(duration_s=3.0), provider=provider)
    m = res.metrics
    assert m.unaccounted_agents == 0
    assert m.predicted_mean <= 1.0
    if m.predicted_mean > 0:
        assert m.conditional_rows_mean >= m.predicted_mean * 2  # P >= 2 candidates per top-tier agent
    assert m.marginal_rows_mean >= 0.0 and m.agents_mean >= m.predicted_mean


def test_model_episode_is_reproducible(workdir: Path) -> None:
    """The same episode twice gives the same figures (IPOPT stops at ``max_iter``, not at a CPU-time
    limit, and the model calls are seeded): the budget study's cells may run at different loads."""
    from planner_demo.closed_loop import run_episode
    from planner_demo.predictions import ProviderUnavailableError, make_provider

    try:
        provider = make_provider("mi")
    except ProviderUnavailableError as exc:
        pytest.skip(f"no model: {exc}")
    runs = [run_episode("merge", 5, "mi", 2, workdir, LoopConfig(duration_s=4.0), provider=provider).metrics.to_json()
            for _ in range(2)]
    timing = {k for k in runs[0] if "_ms" in k or "wall" in k}
    assert runs[0]["cycles"] >= 15
    first, second = ({k: v for k, v in run.items() if k not in timing} for run in runs)
    assert first == second


def test_experiment_pipeline_resumes(workdir: Path, tmp_path: Path) -> None:
    from planner_demo.experiment import main

    out = tmp_path / "study"
    argv = ["--episodes", "2", "--strategies", "cv", "--budgets", "0,all", "--scenarios", "merge,car_following",
            "--duration-s", "2", "--out", str(out), "--workdir", str(workdir), "--title", "test study"]
    assert main(argv) == 0
    data = json.loads((out / "planner_experiment.json").read_text())
    for label in ("cv-0", "cv-all"):
        run = data["runs"][label]
        assert run["episodes"] == 2 and 0.0 <= run["at_fault_rate"] <= 1.0
        lo, hi = run["at_fault_ci95"]
        assert 0.0 <= lo <= run["at_fault_rate"] <= hi <= 1.0
        assert run["unaccounted_agents_max"] == 0
    lines = (out / "runs" / "cv-0.jsonl").read_text().splitlines()
    assert len(lines) == 2
    assert main(argv) == 0  # resumed: nothing re-run
    assert (out / "runs" / "cv-0.jsonl").read_text().splitlines() == lines
    assert (out / "planner_experiment.png").stat().st_size > 5_000


def test_parse_budget() -> None:
    from planner_demo.cli import parse_budget

    assert parse_budget("all") is None and parse_budget("4") == 4 and parse_budget("0") == 0


def test_bench_runs_cells_side_by_side(workdir: Path, tmp_path: Path) -> None:
    from planner_demo.bench import main, parse_cell

    assert parse_cell("mi:8") == ("mi", 8) and parse_cell("all:all") == ("all", None)
    out = tmp_path / "bench.json"
    assert main(["--scenario", "merge", "--episodes", "1", "--duration-s", "2", "--a", "cv:1", "--b", "cv:all",
                 "--workdir", str(workdir), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["a"]["cycles"] == data["b"]["cycles"] > 0  # same episode for both cells
    assert data["a"]["cycle_ms_p50"] > 0 and len(data["load_average_start"]) == 3
    assert data["conditional_rows_saved_per_cycle"] == 0.0  # cv spends no query-head rows
