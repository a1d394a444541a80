"""Measuring an episode without SUMO: collision kinds and fault (nuPlan's convention), gaps, accounting,
the study's statistics and its resumable cell files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from planner_demo.closed_loop import (
    EGO_ID,
    CycleRecord,
    EpisodeMetrics,
    EpisodeTrace,
    StepRecord,
    account_cycle,
    classify_collision,
    measure,
)
from planner_demo.experiment import cell_label, comparisons, grid, load_cell
from planner_demo.io import summarize, wilson_interval
from planner_demo.scene_builder import AgentSnapshot
from planner_demo.state import EgoState

EGO_LW = (5.0, 1.8)
CAR = np.array([4.8, 1.9])


def _classify(ego_speed: float, other_xy: tuple[float, float], other_heading: float, other_speed: float,
              multi: bool = False) -> tuple[str, str, bool]:
    c = classify_collision(EgoState(0.0, 0.0, 0.0, ego_speed), EGO_LW, np.array(other_xy), other_heading,
                           other_speed, CAR, multi)
    return c.kind, c.nuplan_type, c.at_fault


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        ((10.0, (4.8, 0.0), 0.0, 3.0), ("ego_rear_ends", "ACTIVE_FRONT", True)),
        ((10.0, (4.8, 0.0), 0.0, 0.0), ("ego_rear_ends", "STOPPED_TRACK", True)),
        ((2.0, (-4.8, 0.0), 0.0, 8.0), ("rear_ended", "ACTIVE_REAR", False)),
        ((0.0, (-4.8, 0.0), 0.0, 8.0), ("rear_ended", "STOPPED_EGO", False)),
        ((6.0, (0.5, 1.8), np.pi / 2, 6.0), ("side_junction", "ACTIVE_LATERAL", False)),
        ((6.0, (0.5, 1.8), np.pi / 2, 6.0, True), ("side_junction", "ACTIVE_LATERAL", True)),
        ((6.0, (3.3, 1.0), -np.pi / 2, 6.0), ("side_junction", "ACTIVE_FRONT", True)),
    ],
    ids=["rear-ends-slower", "rear-ends-stopped", "rear-ended-braking", "rear-ended-stopped",
         "side-in-lane", "side-straddling", "t-bone"],
)
def test_collision_kind_and_fault(args: tuple[Any, ...], expected: tuple[str, str, bool]) -> None:
    assert _classify(*args) == expected


def _snap(t: float, xy: list[tuple[float, float]], speed: float = 5.0) -> AgentSnapshot:
    n = len(xy)
    return AgentSnapshot(time_s=t, ids=tuple(f"v{i}" for i in range(n)), xy=np.array(xy, dtype=float).reshape(n, 2),
                         heading=np.zeros(n), velocity=np.tile([speed, 0.0], (n, 1)), size_lw=np.tile(CAR, (n, 1)))


def _step(t: float, ego_x: float, ego_v: float, others: AgentSnapshot, overlap: tuple[str, ...] = ()) -> StepRecord:
    return StepRecord(time_s=t, ego=EgoState(ego_x, 0.0, 0.0, ego_v, 0.0), others=others, sumo_partners=(),
                      overlap_ids=overlap, ego_lane_id="e_0", ego_lateral_m=0.0, lane_width_m=3.2,
                      progress_m=ego_x)


def _cycle(unaccounted: tuple[str, ...] = (), rows: int = 16) -> CycleRecord:
    return CycleRecord(time_s=0.0, scene_agents=3, top_agents=2, cheap_agents=1, rows_conditional=rows,
                       rows_marginal=1, in_range=3, top_in_range=2, cheap_in_range=1, unaccounted=unaccounted,
                       fallback="")


def _trace(steps: list[StepRecord], cycles: list[CycleRecord]) -> EpisodeTrace:
    return EpisodeTrace(scenario="s", seed=1, strategy="mi", budget=2, dt_s=0.1, ego_size_lw=EGO_LW,
                        route_length_m=100.0, steps=tuple(steps), cycles=tuple(cycles),
                        cycle_times_ms=(10.0, 20.0), counters={"fallback_reason_unsafe": 1}, wall_time_s=1.0)


def test_measure_a_rear_end_collision() -> None:
    steps = [_step(0.1, 0.0, 10.0, _snap(0.1, [(10.0, 0.0)], 3.0)),
             _step(0.2, 1.0, 10.0, _snap(0.2, [(8.0, 0.0)], 3.0)),
             _step(0.3, 2.0, 10.0, _snap(0.3, [(6.8, 0.0)], 3.0), overlap=("v0",))]
    m = measure(_trace(steps, [_cycle(), _cycle(("v9",), rows=8)]))
    assert m.collided and m.overlap_steps == 1 and m.first_collision_s == pytest.approx(0.3)
    assert (m.collision_kind, m.collision_type, m.at_fault) == ("ego_rear_ends", "ACTIVE_FRONT", True)
    assert m.min_distance_m == 0.0
    assert m.min_ttc_s == 0.0  # touching and closing in
    early = measure(_trace(steps[:1], []))
    assert early.min_closing_ttc_s == pytest.approx((10.0 - 4.9) / 7.0)  # gap 5.1 m closing at 7 m/s
    assert early.min_ttc_s == pytest.approx(0.8)  # nuPlan: the first 0.1 s step with the boxes overlapping
    assert m.unaccounted_agents == 1 and m.conditional_rows_mean == pytest.approx(12.0)
    assert m.route_completion == pytest.approx(0.02) and m.fallbacks == 1
    back = EpisodeMetrics.from_json(json.loads(json.dumps(m.to_json())))
    assert back == m


def test_measure_no_collision() -> None:
    steps = [_step(0.1 * i, float(i), 10.0, _snap(0.1 * i, [(float(i) + 30.0, 0.0)], 10.0)) for i in range(1, 5)]
    m = measure(_trace(steps, [_cycle()]))
    assert not m.collided and not m.at_fault and m.collision_kind is None and m.collision_type is None
    assert m.min_ttc_s == float("inf") and m.min_distance_m == pytest.approx(30.0 - 4.9)
    assert m.to_json()["min_ttc_s"] is None and m.unaccounted_agents == 0


def test_account_cycle_finds_uncovered_agents(make_scene: Any) -> None:
    from planner_demo.predictions import PredictedAgents, TieredPredictions
    from planner_demo.state import PlannedTrajectory, PlannerOutput

    ego = EgoState(0.0, 0.0, 0.0, 10.0)
    scene = make_scene(ego, [(20.0, 0.0, 0.0, 5.0), (30.0, 3.0, 0.0, 5.0), (45.0, 0.0, 0.0, 5.0)])
    import dataclasses

    scene = dataclasses.replace(scene, id_names=np.array(["ego", "a", "b", "c"]))

    def tier(ids: list[int]) -> PredictedAgents:
        n = len(ids)
        return PredictedAgents(ids=np.array(ids, dtype=np.int64), size_lw=np.tile(CAR, (n, 1)),
                               probs=np.ones((1, n, 1)), means=np.zeros((1, n, 1, 40, 2)),
                               cov_m2=np.zeros((1, n, 1, 40, 2, 2)), dt_s=0.2)

    plan = PlannedTrajectory(0.2, np.zeros((41, 2)), np.zeros(41), np.zeros(41), np.zeros(41))
    out = PlannerOutput(trajectory=plan, candidates_xy=np.zeros((0, 40, 2)), candidate_labels=(), chosen=-1,
                        fallback="", fallback_reason="", risk=0.0,
                        predictions=TieredPredictions(top=tier([1]), cheap=tier([2]),
                                                      cheap_is_model=np.zeros(1, bool)))
    snapshot = AgentSnapshot(time_s=0.0, ids=(EGO_ID, "a", "b", "c", "far"),
                             xy=np.array([[0.0, 0.0], [20.0, 0.0], [30.0, 3.0], [45.0, 0.0], [80.0, 0.0]]),
                             heading=np.zeros(5), velocity=np.zeros((5, 2)), size_lw=np.tile(CAR, (5, 1)))
    assert account_cycle(snapshot, ego.xy, 50.0, scene, out) == (3, 1, 1, ("c",))


def test_wilson_interval() -> None:
    lo, hi = wilson_interval(0, 100)
    assert lo == 0.0 and hi == pytest.approx(0.0370, abs=1e-4)
    lo, hi = wilson_interval(4, 30)
    assert lo == pytest.approx(0.0531, abs=1e-4) and hi == pytest.approx(0.2968, abs=1e-4)
    assert wilson_interval(10, 10)[1] == 1.0
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_summary_and_comparisons() -> None:
    from planner_demo.closed_loop import EpisodeResult

    steps = [_step(0.1, 2.0, 10.0, _snap(0.1, [(6.8, 0.0)], 3.0), overlap=("v0",))]
    hit = EpisodeResult(measure(_trace(steps, [_cycle()])), cycle_times_ms=(30.0,))
    ok = EpisodeResult(measure(_trace([_step(0.1, 0.0, 10.0, _snap(0.1, []))], [_cycle(rows=4)])),
                       cycle_times_ms=(10.0,))
    s = summarize([hit, ok, ok, ok])
    assert s["episodes"] == 4 and s["collisions"] == 1 and s["at_fault_collisions"] == 1
    assert s["at_fault_rate"] == 0.25 and s["at_fault_ci95"] == list(wilson_interval(1, 4))
    assert s["collision_kinds"] == {"ego_rear_ends": 1}
    assert s["conditional_rows_per_cycle"] == pytest.approx((16 + 3 * 4) / 4)
    c = comparisons({"mi-4": s, "distance-4": s, "all-all": summarize([ok]), "mi-8": s})
    assert c["mi4_vs_distance4_ci_overlap"] is True and c["mi4_over_all_ratio"] is None  # all: rate 0
    assert c["conditional_rows_saved_mi8_vs_all"] == pytest.approx(4.0 - 7.0)


def test_paired_at_fault_counts_discordant_episodes_with_an_exact_sign_test() -> None:
    from planner_demo.experiment import paired_at_fault

    def cell(faults: list[bool]) -> dict[int, dict[str, object]]:
        return {i: {"metrics": {"at_fault": f}} for i, f in enumerate(faults)}

    a = cell([True] * 6 + [False] * 14)
    b = cell([False] * 20)
    r = paired_at_fault(a, b)
    assert (r["episodes"], r["both"], r["only_a"], r["only_b"], r["neither"]) == (20, 0, 6, 0, 14)
    assert r["p_value"] == pytest.approx(2 / 2**6)  # 6 discordant, all one way
    assert paired_at_fault(a, a)["p_value"] == 1.0  # no discordant episode
    r = paired_at_fault(cell([True, False, True, False]), cell([False, True, True]))  # episode 3 not in b
    assert (r["episodes"], r["both"], r["only_a"], r["only_b"]) == (3, 1, 1, 1)
    assert r["p_value"] == 1.0  # 1 vs 1 discordant: min(1, 2 * 3/4)
    c = comparisons({"mi-4": {"episodes": 20}, "distance-4": {"episodes": 20}}, {"mi-4": a, "distance-4": b})
    assert c["paired"]["mi-4_vs_distance-4"]["only_a"] == 6 and "mi-4_vs_all-all" not in c["paired"]
    assert c["paired"]["mi-4_vs_distance-4"]["metrics"]["min_ttc_s"]["episodes"] == 0  # no such figure stored


def test_paired_metric_sign_test_skips_ties_and_missing_values() -> None:
    from planner_demo.experiment import paired_metric

    a = {i: {"metrics": {"min_ttc_s": v}} for i, v in enumerate([2.0, 3.0, 1.0, 5.0, None, 4.0, 6.0, 7.0, 8.0])}
    b = {i: {"metrics": {"min_ttc_s": v}} for i, v in enumerate([1.0, 2.0, 1.0, 4.0, 1.0, 3.0, 5.0, 6.0])}
    r = paired_metric(a, b, "min_ttc_s")  # episode 4: None, 8: not in b, 2: a tie
    assert (r["episodes"], r["a_higher"], r["b_higher"]) == (7, 6, 0)
    assert r["median_difference"] == pytest.approx(1.0) and r["p_value"] == pytest.approx(2 / 2**6)


def test_grid_has_no_duplicates_and_budget_zero_is_cheap() -> None:
    cells = grid(["mi", "distance", "hybrid", "all", "cheap"], [0, 1, 2, 4, 8, None])
    labels = [cell_label(s, b) for s, b in cells]
    assert len(labels) == len(set(labels)) == 14
    assert "cheap-0" in labels and "all-all" in labels and "mi-0" not in labels and "mi-all" not in labels
    assert grid(["mi"], [0, None]) == [("mi", 0), ("mi", None)]  # without cheap/all they stand in
    assert grid(["cv"], [0, 4, None]) == [("cv", 0), ("cv", 4), ("cv", None)]


def test_cell_file_resumes_and_skips_truncated_lines(tmp_path: Path) -> None:
    path = tmp_path / "mi-4.jsonl"
    good = {"episode": 0, "provider_version": "v1/cheap=marginal", "metrics": {}}
    other = {"episode": 1, "provider_version": "v0/cheap=marginal", "metrics": {}}
    path.write_text(json.dumps(good) + "\n" + json.dumps(other) + "\n" + '{"episode": 2, "provid')
    assert list(load_cell(path, "v1/cheap=marginal")) == [0]
    assert sorted(load_cell(path, None)) == [0, 1]
    assert load_cell(tmp_path / "missing.jsonl", None) == {}
    own = {"episode": 0, "provider_version": "v1", "scenario": "merge", "seed": 1000, "duration_s": 20.0, "metrics": {}}
    path.write_text(json.dumps(own) + "\n")
    assert list(load_cell(path, "v1", {0: ("merge", 1000)}, 20.0)) == [0]
    assert load_cell(path, "v1", {0: ("merge", 1001)}, 20.0) == {}  # another --seed
    assert load_cell(path, "v1", {0: ("random", 1000)}, 20.0) == {}  # another --scenarios
    assert load_cell(path, "v1", {0: ("merge", 1000)}, 15.0) == {}  # another --duration-s
    assert load_cell(path, "v1", {}, 20.0) == {}  # not an episode of this study
