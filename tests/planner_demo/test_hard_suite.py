"""The hard suite: driver populations, its families' files, scripted events in SUMO, the study's new
figures (near-miss rates, calibration, stability) and the stateful provider."""

from __future__ import annotations

import dataclasses
import json
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from planner_demo.closed_loop import EpisodeMetrics, EpisodeResult
from planner_demo.experiment import (
    calibration,
    cell_label,
    cell_summary,
    comparisons,
    expand_selector,
    grid,
    key_cells_markdown,
    paired_outcome,
    split_cell_label,
    stability,
)
from planner_demo.hard_suite import (
    _ATTRIBUTES,
    HARD_FAMILIES,
    HARD_KNOBS,
    DriverPopulation,
    active_knobs,
    knobs_digest,
    knobs_from_dict,
    use_knobs,
    write_population,
)
from planner_demo.outcomes import outcome_summary
from planner_demo.scenarios import SCENARIOS, SUITES, BrakeAhead, CloseGap, CutIn, ScenarioFiles


def test_suites_and_list(capsys: pytest.CaptureFixture[str]) -> None:
    from planner_demo.experiment import main

    assert len(HARD_FAMILIES) >= 6 and set(HARD_FAMILIES) <= set(SCENARIOS)
    assert SUITES["easy"] == ("merge", "left_turn", "roundabout", "car_following", "random")
    assert main(["--suite", "hard", "--list"]) == 0
    assert capsys.readouterr().out.split() == list(HARD_FAMILIES)


def test_population_is_seeded_and_drawn_from_its_classes(tmp_path: Path) -> None:
    pop = DriverPopulation(imperfect_share=(0.5, 0.5), types=40)
    a, b = tmp_path / "a.add.xml", tmp_path / "b.add.xml"
    flags = write_population(a, np.random.default_rng(7), pop)
    write_population(b, np.random.default_rng(7), pop)
    assert a.read_text() == b.read_text()
    types = ET.parse(a).getroot().findall("./vTypeDistribution/vType")
    assert len(types) == 40 and 5 < sum(flags) < 35
    for vt, bad in zip(types, flags, strict=True):
        cls = pop.imperfect if bad else pop.careful
        assert vt.get("id", "").startswith("imp" if bad else "drv")
        assert (vt.get("carFollowModel") == "Krauss") is bad
        for name, key, _ in _ATTRIBUTES:
            lo, hi = getattr(cls, key)
            slack = 0.051 if name == "actionStepLength" else 0.006  # rounding of the written value
            assert lo - slack <= float(vt.get(name, "nan")) <= hi + slack, (name, vt.get(name), lo, hi)
        step = float(vt.get("actionStepLength", "0")) * 10  # a multiple of SUMO's 0.1 s step
        assert step == pytest.approx(round(step))


def test_knobs_digest_follows_the_knobs() -> None:
    changed = {**HARD_KNOBS, "cut_in": dataclasses.replace(HARD_KNOBS["cut_in"], flow_vph=(1.0, 2.0))}
    assert knobs_digest() == knobs_digest(dict(HARD_KNOBS)) != knobs_digest(changed)


def test_knobs_from_a_file_reproduce_the_digest_and_refuse_mistakes() -> None:
    shipped = knobs_digest()
    report_block = {"cut_in": dataclasses.asdict(HARD_KNOBS["cut_in"]), "digest": shipped}
    assert knobs_from_dict(json.loads(json.dumps(report_block))) == HARD_KNOBS  # a report's block round-trips
    harsher = knobs_from_dict({"chain_braking": {"flow_vph": [1800, 2300],
                                                 "population": {"imperfect_share": [0.6, 0.9],
                                                                "imperfect": {"tau_s": [0.3, 0.5]}}}})
    cb = harsher["chain_braking"]
    assert cb.flow_vph == (1800.0, 2300.0) and cb.population.imperfect_share == (0.6, 0.9)
    assert cb.population.imperfect.tau_s == (0.3, 0.5)
    assert cb.population.imperfect.sigma == HARD_KNOBS["chain_braking"].population.imperfect.sigma  # untouched
    assert {k: v for k, v in harsher.items() if k != "chain_braking"} == {
        k: v for k, v in HARD_KNOBS.items() if k != "chain_braking"}
    assert knobs_digest(harsher) != shipped
    # the same values written as ints or floats are the same knobs
    again = knobs_from_dict({"chain_braking": {"flow_vph": [1800.0, 2300.0], "population": {
        "imperfect_share": [0.6, 0.9], "imperfect": {"tau_s": [0.3, 0.5]}}}})
    assert knobs_digest(again) == knobs_digest(harsher)
    with use_knobs(harsher):
        assert knobs_digest() == knobs_digest(harsher) and active_knobs() == harsher
    assert knobs_digest() == shipped and active_knobs() == HARD_KNOBS
    for bad, match in (({"merge": {}}, "unknown family"), ({"cut_in": {"flow": [1, 2]}}, "no field 'flow'"),
                       ({"cut_in": {"flow_vph": [2, 1]}}, "low <= high"), ({"cut_in": {"flow_vph": 3}}, "range"),
                       ({"cut_in": {"warmup_s": "long"}}, "number"), ({"cut_in": {"population": {"types": 0}}},
                                                                      "positive integer"),
                       ({"cut_in": {"population": 3}}, "object"), ({"digest": "00000000"}, "digest")):
        with pytest.raises(ValueError, match=match):
            knobs_from_dict(bad)
    with pytest.raises(ValueError, match="families"), use_knobs({"cut_in": HARD_KNOBS["cut_in"]}):
        pass


def test_experiment_knobs_option_tags_the_study(tmp_path: Path, workdir: Path) -> None:
    pytest.importorskip("libsumo")
    from planner_demo.experiment import main

    knobs_file = tmp_path / "knobs.json"
    knobs_file.write_text(json.dumps({"cut_in": {"flow_vph": [1000, 1200]}}))
    expected = knobs_digest(knobs_from_dict({"cut_in": {"flow_vph": [1000, 1200]}}))
    out = tmp_path / "study"
    assert main(["--suite", "hard", "--scenarios", "cut_in", "--strategies", "cv", "--budgets", "0",
                 "--episodes", "1", "--duration-s", "1", "--knobs", str(knobs_file), "--out", str(out),
                 "--workdir", str(workdir)]) == 0
    report = json.loads((out / "planner_experiment.json").read_text())
    assert report["knobs"]["digest"] == expected and report["knobs"]["cut_in"]["flow_vph"] == [1000.0, 1200.0]
    record = json.loads((out / "runs" / "cv-0.jsonl").read_text().splitlines()[0])
    assert record["provider_version"].endswith(f"/hard={expected}")
    assert any(workdir.rglob(f"cut_in-{expected}*"))  # the episode was built with the file's knobs
    assert f"`{expected}` from" in (out / "planner_experiment.md").read_text()
    assert knobs_digest() != expected  # restored after the study
    knobs_file.write_text('{"cut_in": {"flow_vph": [1200, 1000]}}')
    with pytest.raises(SystemExit, match="low <= high"):
        main(["--suite", "hard", "--knobs", str(knobs_file), "--out", str(out)])


@pytest.mark.parametrize("name", ["zipper_merge", "cut_in", "chain_braking", "roundabout_entry"])
def test_family_files(name: str, workdir: Path) -> None:
    from planner_demo.scenarios import build_scenario

    files = build_scenario(name, 0, workdir)
    again = build_scenario(name, 0, workdir)
    assert files == again and files.name == name and files.ego_route
    assert knobs_digest() in str(files.additional_files[0])
    assert ET.parse(files.additional_files[0]).getroot().find("vTypeDistribution") is not None
    kinds = {type(e) for e in files.events}
    assert kinds == {"zipper_merge": {CloseGap}, "cut_in": {CutIn}, "chain_braking": {BrakeAhead},
                     "roundabout_entry": set()}[name]


def test_leader_brake_is_a_brake_ahead_event() -> None:
    base = ScenarioFiles(name="s", seed=0, net_file=Path("n"), route_files=(), additional_files=(), ego_route=("e",),
                         ego_depart_lane=0, ego_depart_pos_m=0.0)
    assert base.all_events == ()
    cut = CutIn(at_s=1.0)
    assert dataclasses.replace(base, leader_brake_at_s=5.0, events=(cut,)).all_events == (BrakeAhead(at_s=5.0), cut)


def test_scripted_events_fire_in_sumo(workdir: Path) -> None:
    """One short episode on the highway's rightmost lane: the vehicle two ahead brakes, a neighbour cuts
    in, the follower on the left closes the gap; each starts once and is counted, and a gap closing on
    the right (no lane there) never starts."""
    pytest.importorskip("libsumo")
    from planner_demo.closed_loop import run_episode
    from planner_demo.config import LoopConfig
    from planner_demo.scenarios import build_scenario

    files = dataclasses.replace(
        build_scenario("chain_braking", 0, workdir), warmup_s=15.0, ego_depart_lane=0,
        events=(BrakeAhead(at_s=0.0, rank=2, speed_mps=1.0, slow_down_s=1.0, hold_s=1.0, hard=True),
                CutIn(at_s=0.0, min_gap_m=0.0, max_gap_m=150.0, window_s=3.0),
                CloseGap(at_s=0.0, side="right", max_gap_m=150.0, window_s=3.0),
                CloseGap(at_s=0.0, side="left", max_gap_m=150.0, window_s=3.0)),
    )
    m = run_episode(files, 0, "cv", 2, workdir, LoopConfig(duration_s=3.0)).metrics
    assert m.events_fired == {"brake_ahead": 1, "cut_in": 1, "close_gap_left": 1}
    assert m.near_miss is not None and m.metrics_version == 2


def _rec(scenario: str, at_fault: bool = False, near: bool | None = False, changes: float | None = None,
         rows: tuple[int, ...] = (4, 8)) -> dict[str, Any]:
    m = EpisodeMetrics(scenario=scenario, seed=0, strategy="x", budget=2, collided=at_fault, sumo_collisions=0,
                       overlap_steps=0, first_collision_s=float("nan"), min_distance_m=5.0, min_ttc_s=float("inf"),
                       progress_m=10.0, route_completion=0.1, mean_abs_jerk_mps3=0.0, mean_speed_mps=5.0,
                       cycle_ms_p50=1.0, cycle_ms_p99=1.0, cycles=len(rows), fallbacks=0, at_fault=at_fault,
                       near_miss=near, selection_changes_per_10s=changes, events_fired={"cut_in": 1})
    return {"scenario": scenario, "metrics": m.to_json(), "cycle_times_ms": [1.0] * len(rows),
            "cycle_rows": list(rows), "cycle_prediction_ms": [2.0] * len(rows)}


def test_calibration_is_mcnemar_on_at_fault_or_near_miss() -> None:
    # cheap: 5 near-misses and 1 at-fault collision where all has none; all: nothing
    cheap = {i: _rec("a" if i < 6 else "b", at_fault=i == 0, near=0 < i < 6) for i in range(10)}
    full = {i: _rec("a" if i < 6 else "b") for i in range(10)}
    c = calibration({"cheap-0": cheap, "all-all": full})
    assert c["cheap_vs_all_p"] == pytest.approx(2 * 0.5**6) and c["holds"] is True
    assert (c["only_cheap"], c["only_all"], c["episodes"]) == (6, 0, 10)
    assert c["cheap_rate"] == pytest.approx(0.6) and c["all_rate"] == 0.0
    assert c["by_scenario"]["a"]["only_cheap"] == 6 and c["by_scenario"]["b"]["cheap_vs_all_p"] == 1.0
    reverse = calibration({"cheap-0": full, "all-all": cheap})
    assert reverse["holds"] is False and reverse["cheap_vs_all_p"] == c["cheap_vs_all_p"]
    assert calibration({"cheap-0": cheap})["cheap_vs_all_p"] is None
    # the at-fault-only test sees one discordant episode
    assert paired_outcome(cheap, full, "at_fault")["only_a"] == 1
    fault = c["at_fault"]
    assert (fault["only_cheap"], fault["only_all"], fault["p_value"]) == (1, 0, 1.0)
    assert fault["cheap_rate"] == pytest.approx(0.1) and fault["difference"] == pytest.approx(0.1)
    assert c["by_scenario"]["b"]["at_fault"]["difference"] == 0.0


def test_key_cells_pair_each_selection_cell_with_distance_at_its_budget_and_all() -> None:
    # fast-4 has 1 event, distance-4 has 7 of 10 (6 only there), all-all 1 (shared with fast-4)
    fast = {i: _rec("a", near=i == 0, rows=(8, 8)) for i in range(10)}
    dist = {i: _rec("a", near=i < 7, rows=(8, 8)) for i in range(10)}
    full = {i: _rec("a", near=i == 0, rows=(40, 40)) for i in range(10)}
    mi2 = {i: _rec("a", rows=(4, 4)) for i in range(10)}
    records = {"fast-4": fast, "distance-4": dist, "all-all": full, "mi-2": mi2, "cheap-0": mi2}
    summaries = {k: cell_summary(v) for k, v in records.items()}
    cells = comparisons(summaries, records)["key_cells"]
    assert set(cells) == {"fast-4", "mi-2"}  # distance, cheap and all are the references
    f4 = cells["fast-4"]
    assert (f4["vs_distance"]["only_a"], f4["vs_distance"]["only_b"]) == (0, 6)
    assert f4["vs_distance"]["p_value"] == pytest.approx(2 * 0.5**6)
    assert (f4["vs_all"]["both"], f4["vs_all"]["only_a"], f4["vs_all"]["only_b"]) == (1, 0, 0)
    assert f4["rate"] == pytest.approx(0.1) and f4["rate_ratio_to_all"] == pytest.approx(1.0)
    assert f4["rows_share_of_all"] == pytest.approx(0.2)
    assert cells["mi-2"]["vs_distance"] is None and cells["mi-2"]["rate_ratio_to_all"] == 0.0
    text = key_cells_markdown(cells)
    assert "| fast-4 | 0.100 | 0 / 6 of 10 (p = 0.0312) | 0 / 0 of 10 (p = 1) | 1.00 | 0.20 |" in text
    assert key_cells_markdown({}) == ""


def test_outcome_summary_and_stability() -> None:
    stateless = {i: _rec("a", near=i < 2, changes=20.0) for i in range(4)}
    stateful = {i: _rec("a", near=i < 1, changes=8.0, rows=(4, 4)) for i in range(4)}
    results = [EpisodeResult(metrics=EpisodeMetrics.from_json(r["metrics"]), cycle_rows=tuple(r["cycle_rows"]),
                             cycle_prediction_ms=tuple(r["cycle_prediction_ms"])) for r in stateless.values()]
    s = outcome_summary(results)
    assert s["near_miss_rate"] == 0.5 and s["at_fault_or_near_miss_rate"] == 0.5
    assert s["near_miss_ci95"][0] < 0.5 < s["near_miss_ci95"][1]
    assert s["rows_per_cycle_mean"] == 6.0 and s["prediction_ms_p50"] == 2.0 and s["events_fired"] == {"cut_in": 4}
    legacy = EpisodeResult(metrics=dataclasses.replace(results[0].metrics, near_miss=None))
    assert outcome_summary([legacy])["near_miss_rate"] is None
    summaries = {"mi-2": {**s}, "mi_stateful-2": {"selection_changes_per_10s_mean": 8.0}}
    st = stability({"mi-2": stateless, "mi_stateful-2": stateful}, summaries)
    assert set(st) == {"mi_stateful-2"} and st["mi_stateful-2"]["changes_ratio"] == pytest.approx(0.4)
    assert (st["mi_stateful-2"]["paired"]["only_a"], st["mi_stateful-2"]["paired"]["only_b"]) == (1, 0)


def test_selector_option_expands_the_strategies() -> None:
    assert expand_selector(["cheap", "mi", "all"], "stateful") == ["cheap", "mi_stateful", "all"]
    assert expand_selector(["mi", "distance"], "both") == ["mi", "mi_stateful", "distance", "distance_stateful"]
    assert expand_selector(["mi"], "stateless") == ["mi"]
    assert expand_selector(["fast"], "both") == ["fast", "fast_stateful"]  # the default strategy has one
    cells = grid(["cheap", "all", "mi_stateful"], [0, 4, None])
    assert [cell_label(s, b) for s, b in cells] == ["cheap-0", "all-all", "mi_stateful-4"]
    assert [split_cell_label(cell_label(s, b)) for s, b in cells] == [("cheap", "0"), ("all", "all"),
                                                                       ("mi_stateful", "4")]
    assert split_cell_label("combined-plans-8") == ("combined-plans", "8")  # a strategy name with a hyphen


def test_stateful_provider_holds_its_selection_and_resets() -> None:
    from cbp_prio.sources.synthetic import synthetic_scene
    from planner_demo.predictions import ProviderUnavailableError, make_provider
    from planner_demo.stateful import StatefulCbpProvider, reset_provider

    try:
        provider = make_provider("distance_stateful")
    except ProviderUnavailableError as exc:
        pytest.skip(f"no model: {exc}")
    assert isinstance(provider, StatefulCbpProvider) and "+stateful(" in provider.version
    scene = synthetic_scene(8, seed=2)
    ego = scene.history_xy[scene.ego_index, -1]
    plans = np.broadcast_to(ego + np.linspace(1.0, 40.0, 40)[:, None] * np.array([1.0, 0.0]), (2, 40, 2)).copy()
    first = provider.predict(scene, 2, plans)
    assert first.top.num_agents == 2 and first.rows_conditional == 4
    assert provider.selected == tuple(int(i) for i in first.top.ids)
    reset_provider(provider)
    assert provider.selected == ()


def test_cli_runs_a_hard_episode(workdir: Path, tmp_path: Path) -> None:
    pytest.importorskip("libsumo")
    from planner_demo.cli import main

    out = tmp_path / "ep.json"
    assert main(["--suite", "hard", "--scenario", "cut_in", "--seed", "0", "--episodes", "1", "--strategy", "cv",
                 "--budget", "2", "--duration-s", "1", "--json", str(out), "--workdir", str(workdir)]) == 0
    data = json.loads(out.read_text())
    ep = data["episodes"][0]
    assert data["suite"] == "hard" and ep["scenario"] == "cut_in"
    assert {"near_miss", "min_ttc_s", "selection_changes_per_10s"} <= set(ep)
    assert {"near_miss_rate", "at_fault_or_near_miss_rate", "rows_per_cycle_mean"} <= set(data["summary"])
    assert main(["--suite", "hard", "--scenario", "merge", "--strategy", "cv"]) == 2  # not a hard scenario
    assert data["hard_knobs_digest"] == knobs_digest()
    knobs_file = tmp_path / "knobs.json"
    knobs_file.write_text(json.dumps({"cut_in": {"flow_vph": [900, 1000]}}))
    assert main(["--suite", "hard", "--scenario", "cut_in", "--seed", "0", "--strategy", "cv", "--duration-s", "1",
                 "--json", str(out), "--workdir", str(workdir), "--knobs", str(knobs_file)]) == 0
    assert json.loads(out.read_text())["hard_knobs_digest"] == knobs_digest(
        knobs_from_dict({"cut_in": {"flow_vph": [900, 1000]}})) != knobs_digest()
    knobs_file.write_text("{not json")
    assert main(["--suite", "hard", "--scenario", "cut_in", "--knobs", str(knobs_file)]) == 2
