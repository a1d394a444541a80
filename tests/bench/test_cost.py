"""``cbp-prio bench-select --cost``: select + conditionals of the selected agents against predicting everyone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.bench.cost import break_even, candidate_plans, cost_cases, fit_cost_model
from cbp_prio.cli import main
from cbp_prio.runtime import Predictor
from cbp_prio.sources.synthetic import urban_scene


def test_candidate_plans_start_at_the_ego() -> None:
    scene = urban_scene(6, min_lane_pieces=50)
    plans = candidate_plans(scene, 5, 40)
    assert plans.shape == (5, 40, 2)
    step = plans[:, 0] - scene.current_xy[scene.ego_index]
    assert np.all(np.linalg.norm(step, axis=-1) < 10.0)  # one step of at most a few m/s from the ego
    np.testing.assert_array_equal(plans, candidate_plans(scene, 5, 40))


def test_cost_cases_time_both_sides_on_the_same_scene(tiny_model_dir: Path) -> None:
    pred = Predictor.load(tiny_model_dir)
    scenes = {f"urban-A{a}": urban_scene(a, min_lane_pieces=50, config=pred.feature_config) for a in (4, 12)}
    cases = cost_cases(pred, scenes, [1, 3], 2, ["distance"], repeats=2, warmup=1)
    assert len(cases) == 4
    for c in cases:
        assert c["select_and_conditionals_ms"] > c["select_ms"] > 0 and c["all_agents_ms"] > 0
        assert c["ratio"] == pytest.approx(c["select_and_conditionals_ms"] / c["all_agents_ms"])
        assert c["agents_kept"] == c["agents"]
    with pytest.raises(ValueError, match="strategies"):
        cost_cases(pred, scenes, [1], 2, [], repeats=1)


def test_break_even_interpolates_the_crossing() -> None:
    rows = [{"strategy": "fast", "plans": 8, "agents": a, "ratio": r} for a, r in ((8, 1.5), (16, 0.5), (32, 0.2))]
    rows += [{"strategy": "mi", "plans": 8, "agents": a, "ratio": r} for a, r in ((8, 0.9), (16, 0.5))]
    rows += [{"strategy": "all", "plans": 8, "agents": a, "ratio": r} for a, r in ((8, 1.9), (16, 1.5))]
    got = {b["strategy"]: b for b in break_even(rows)}
    assert got["fast"]["agents_break_even"] == pytest.approx(12.0) and not got["fast"]["pays_at_all_measured"]
    assert got["mi"]["agents_break_even"] is None and got["mi"]["pays_at_all_measured"]
    assert got["all"]["agents_break_even"] is None and not got["all"]["pays_at_all_measured"]
    assert got["fast"]["agents_measured"] == [8, 16, 32]


def test_bench_select_cost_writes_cases_and_break_even(tiny_model_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "cost.json"
    rc = main(["bench-select", "--models", str(tiny_model_dir), "--no-torch", "--cost", "--agents", "4", "10",
               "--lanes", "50", "--cost-plans", "2", "--budgets", "2", "--strategies", "distance", "--repeats", "2",
               "--av2", str(tmp_path / "missing"), "--json", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert {c["scene"] for c in doc["cases"]} == {"urban-A4", "urban-A10"}
    assert {c["strategy"] for c in doc["cases"]} >= {"distance"} and doc["budget"] == 2
    assert {(b["strategy"], b["plans"]) for b in doc["break_even"]} >= {("distance", 2)}
    assert "loadavg_after" in doc["machine"] and set(doc["cost_model_ms"]) == {"all_agents", "select", "conditionals"}


def test_fit_cost_model_recovers_a_linear_cost() -> None:
    rows = []
    for a in (8, 16, 32, 64):
        for p in (8, 32):
            every = 3.0 + 0.05 * a + 0.04 * (a - 1) * p
            sel = 6.0 + 0.03 * a
            rows.append({"strategy": "fast", "agents": a, "plans": p, "budget": 8, "select_ms": sel,
                         "select_and_conditionals_ms": sel + 1.0 + 0.02 * min(8, a - 1) * p, "all_agents_ms": every})
    m = fit_cost_model(rows)
    assert m["all_agents"]["base"] == pytest.approx(3.0) and m["all_agents"]["per_row"] == pytest.approx(0.04)
    assert m["all_agents"]["per_agent"] == pytest.approx(0.05) and m["all_agents"]["rms_ms"] < 1e-9
    assert m["select"]["fast"]["per_agent"] == pytest.approx(0.03)
    assert m["conditionals"]["per_row"] == pytest.approx(0.02) and m["conditionals"]["base"] == pytest.approx(1.0)
