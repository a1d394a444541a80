"""nuPlan's time-to-collision, the near-miss test and selection stability, on hand-built box pairs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from planner_demo.closed_loop import (
    METRICS_VERSION,
    CycleRecord,
    EpisodeMetrics,
    EpisodeTrace,
    StepRecord,
    measure,
    selection_stability,
    step_safety,
)
from planner_demo.experiment import load_cell
from planner_demo.scene_builder import AgentSnapshot
from planner_demo.state import EgoState
from planner_demo.ttc import TTCConfig, in_path, time_to_collision

LW = (5.0, 1.8)
"""Ego and other vehicles alike: 5 m x 1.8 m, so every gap is easy to write down."""


def _ttc(ego_speed: float, other: tuple[float, float, float, float], between: bool = False,
         filtered: bool = True) -> float:
    x, y, h, v = other
    xy = np.array([[x, y]])
    cand = in_path(np.zeros(2), 0.0, LW[0], xy, between) if filtered else None
    return float(time_to_collision(np.zeros(2), 0.0, ego_speed, LW, xy, np.array([h]), np.array([v]),
                                   np.array([LW]), cand)[0])


@pytest.mark.parametrize(
    ("ego_speed", "other", "between", "expected"),
    [
        # gap 25 m closing at 20 m/s: touching at 1.25 s, the first 0.1 s step with an overlap is 1.3 s
        (10.0, (30.0, 0.0, math.pi, 10.0), False, 1.3),
        # crossing from the right: boxes overlap for t in [2.16, 2.34] s -> 2.2 s, counted only while the
        # ego is in a junction (bearing 46 deg: not ahead, not behind)
        (10.0, (20.0, -25.0, math.pi / 2, 10.0), True, 2.2),
        (10.0, (20.0, -25.0, math.pi / 2, 10.0), False, math.inf),
        # faster car from behind, gap 7.5 m closing at 10 m/s: never counts, in a junction or not
        (5.0, (-12.5, 0.0, 0.0, 15.0), False, math.inf),
        (5.0, (-12.5, 0.0, 0.0, 15.0), True, math.inf),
        # stopped ego (at or below 5e-3 m/s), a car coming head-on: no TTC
        (0.0, (20.0, 0.0, math.pi, 10.0), False, math.inf),
        (0.004, (20.0, 0.0, math.pi, 10.0), False, math.inf),
        # barely moving ego: gap 15 m closing at 10.01 m/s -> 1.5 s
        (0.01, (20.0, 0.0, math.pi, 10.0), False, 1.5),
        # slower leader, gap 5 m closing at 4 m/s -> 1.3 s; a leader beyond 3 s of closing: none
        (10.0, (10.0, 0.0, 0.0, 6.0), False, 1.3),
        (10.0, (20.0, 0.0, 0.0, 6.0), False, math.inf),
        # same speed, parallel lane: never overlaps
        (10.0, (8.0, 3.5, 0.0, 10.0), True, math.inf),
    ],
    ids=["head-on", "crossing-in-junction", "crossing-in-lane", "from-behind", "from-behind-in-junction",
         "stopped-ego", "stopped-ego-noise", "creeping-ego", "slower-leader", "leader-beyond-horizon",
         "parallel-lane"],
)
def test_time_to_collision(ego_speed: float, other: tuple[float, float, float, float], between: bool,
                           expected: float) -> None:
    assert _ttc(ego_speed, other, between) == pytest.approx(expected)


def test_behind_rule_not_projection_excludes_the_car_from_behind() -> None:
    # the projection alone would collide at 0.8 s: the path rule is what leaves it out
    assert _ttc(5.0, (-12.5, 0.0, 0.0, 15.0), filtered=False) == pytest.approx(0.8)


def test_projection_steps_follow_nuplan() -> None:
    t = TTCConfig().times_s  # numpy.arange(0.1, 3.0, 0.1) in nuPlan
    assert t.shape == (29,) and t[0] == pytest.approx(0.1) and t[-1] == pytest.approx(2.9)
    with pytest.raises(ValueError, match="time_step_s"):
        TTCConfig(time_step_s=0.5, horizon_s=0.4)


def _snap(rows: list[tuple[str, float, float, float, float]]) -> AgentSnapshot:
    n = len(rows)
    return AgentSnapshot(
        time_s=0.0, ids=tuple(r[0] for r in rows), xy=np.array([[r[1], r[2]] for r in rows]).reshape(n, 2),
        heading=np.array([r[3] for r in rows]),
        velocity=np.array([[r[4] * math.cos(r[3]), r[4] * math.sin(r[3])] for r in rows]).reshape(n, 2),
        size_lw=np.tile(LW, (n, 1)),
    )


def _step(t: float, ego_x: float, ego_v: float, others: AgentSnapshot, lane: str = "e_0",
          overlap: tuple[str, ...] = ()) -> StepRecord:
    return StepRecord(time_s=t, ego=EgoState(ego_x, 0.0, 0.0, ego_v, 0.0), others=others, sumo_partners=(),
                      overlap_ids=overlap, ego_lane_id=lane, ego_lateral_m=0.0, lane_width_m=3.2, progress_m=ego_x)


@pytest.mark.parametrize(
    ("ego_v", "other", "lane", "near", "ttc"),
    [
        # stopped car 0.85 m ahead, ego creeping at 1 m/s: TTC 0.9 s (not < 0.5 s) but gap < 1 m, ego at fault
        (1.0, ("a", 5.85, 0.0, 0.0, 0.0), "e_0", True, 0.9),
        # the same car alongside in the next lane, 0.8 m away: not in the ego's path
        (1.0, ("a", 0.0, 2.6, 0.0, 0.0), "e_0", False, math.inf),
        # a car 0.5 m behind: never the ego's near-miss
        (1.0, ("a", -5.5, 0.0, 0.0, 3.0), "e_0", False, math.inf),
        # slower leader 1.8 m ahead closing at 5 m/s: TTC 0.4 s
        (10.0, ("a", 6.8, 0.0, 0.0, 5.0), "e_0", True, 0.4),
        # the same while the ego is stopped: nothing
        (0.0, ("a", 6.8, 0.0, 0.0, 5.0), "e_0", False, math.inf),
        # a crossing car 0.6 m off the ego's side that the ego passes before it arrives (no TTC), the ego
        # inside a junction: a lateral collision there would be the ego's fault
        (3.0, ("a", 0.0, -4.0, math.pi / 2, 0.5), ":j_0", True, math.inf),
    ],
    ids=["stopped-ahead-close", "alongside", "behind", "closing-leader", "stopped-ego", "side-in-junction"],
)
def test_step_near_miss(ego_v: float, other: tuple[str, float, float, float, float], lane: str, near: bool,
                        ttc: float) -> None:
    sf = step_safety(_step(0.1, 0.0, ego_v, _snap([other]), lane=lane), LW)
    assert sf.near_miss is near and sf.ttc_s == pytest.approx(ttc)
    assert sf.partner == ("a" if near else "")


def _cycle(t: float, top: tuple[int, ...], scene: tuple[int, ...]) -> CycleRecord:
    return CycleRecord(time_s=t, scene_agents=len(scene), top_agents=len(top), cheap_agents=0, rows_conditional=0,
                       rows_marginal=0, in_range=0, top_in_range=0, cheap_in_range=0, unaccounted=(), fallback="",
                       top_ids=top, scene_ids=scene)


def test_selection_stability_counts_flicker_not_departures() -> None:
    # 1 stays; 2 and 3 swap twice (4 changes); 5 leaves the scene and 4 appears already selected (no changes)
    cycles = [_cycle(0.0, (1, 2, 5), (1, 2, 3, 5)), _cycle(0.2, (1, 3), (1, 2, 3)), _cycle(0.4, (1, 2), (1, 2, 3)),
              _cycle(0.6, (1, 2, 4), (1, 2, 3, 4))]
    per_10s, dwell = selection_stability(cycles)
    assert per_10s == pytest.approx(10.0 * 4 / 0.6)
    # stays in cycles: 1 -> 4, 2 -> 1 then 2, 5 -> 1, 3 -> 1, 4 -> 1: mean 10 / 6 cycles of 0.2 s
    assert dwell == pytest.approx(0.2 * 10 / 6)
    assert selection_stability(cycles[:1]) == (None, None)


def test_measure_flags_the_first_near_miss() -> None:
    far, close = _snap([("a", 30.0, 0.0, 0.0, 5.0)]), _snap([("a", 6.8, 0.0, 0.0, 5.0)])
    steps = [_step(0.1, 0.0, 10.0, far), _step(0.2, 0.0, 10.0, close), _step(0.3, 0.0, 10.0, far)]
    trace = EpisodeTrace(scenario="s", seed=1, strategy="mi", budget=2, dt_s=0.1, ego_size_lw=LW,
                         route_length_m=100.0, steps=tuple(steps),
                         cycles=(_cycle(0.0, (1,), (1, 2)), _cycle(0.2, (2,), (1, 2))), cycle_times_ms=(1.0, 1.0),
                         counters={}, wall_time_s=0.1)
    m = measure(trace)
    assert m.near_miss is True and m.near_miss_s == pytest.approx(0.2) and m.min_ttc_s == pytest.approx(0.4)
    assert not m.collided and m.selection_changes_per_10s == pytest.approx(100.0)
    quiet = measure(EpisodeTrace(**{**trace.__dict__, "steps": (steps[0], steps[2])}))
    assert quiet.near_miss is False and quiet.near_miss_s is None and quiet.min_ttc_s == math.inf


def test_first_study_records_keep_their_ttc_and_stay_out_of_new_cells(tmp_path: Path) -> None:
    steps = (_step(0.1, 0.0, 10.0, _snap([("a", 6.8, 0.0, 0.0, 5.0)])),)
    trace = EpisodeTrace(scenario="merge", seed=1000, strategy="mi", budget=2, dt_s=0.1, ego_size_lw=LW,
                         route_length_m=100.0, steps=steps, cycles=(), cycle_times_ms=(), counters={},
                         wall_time_s=0.1)
    new = measure(trace).to_json()
    old = {k: v for k, v in new.items() if k in _FIRST_STUDY_KEYS}
    old["min_ttc_s"] = 0.11  # gap over closing speed, as the first study stored it
    back = EpisodeMetrics.from_json(old)
    assert back.metrics_version == 1 and back.min_closing_ttc_s == 0.11 and back.min_ttc_s == 0.11
    assert back.near_miss is None
    assert EpisodeMetrics.from_json(new).to_json() == new
    path = tmp_path / "mi-2.jsonl"
    path.write_text("".join(json.dumps({"episode": i, "provider_version": "v", "metrics": m}) + "\n"
                            for i, m in enumerate((old, new))))
    assert sorted(load_cell(path, "v")) == [0, 1]
    assert sorted(load_cell(path, "v", metrics_version=METRICS_VERSION)) == [1]
    assert sorted(load_cell(path, "v", metrics_version=1)) == [0]


_FIRST_STUDY_KEYS = frozenset({
    "scenario", "seed", "strategy", "budget", "collided", "sumo_collisions", "overlap_steps", "first_collision_s",
    "min_distance_m", "min_ttc_s", "progress_m", "route_completion", "mean_abs_jerk_mps3", "mean_speed_mps",
    "cycle_ms_p50", "cycle_ms_p99", "cycles", "fallbacks", "fallback_reasons", "ipopt_failures", "sim_time_s",
    "wall_time_s", "agents_mean", "predicted_mean", "at_fault", "collision_kind", "collision_type",
    "unaccounted_agents", "conditional_rows_mean", "marginal_rows_mean", "in_range_mean", "top_in_range_mean",
    "cheap_in_range_mean", "select_rows_mean"})
"""The keys of an episode record of the first study (reports/planner/runs)."""
