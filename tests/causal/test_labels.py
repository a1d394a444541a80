"""Causal labels on the hand-built scenario (follower behind a braking ego reacts; an unrelated car does not)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")

from cbp_prio.causal.labels import LabelThresholds, max_displacement_m, scene_labels  # noqa: E402
from cbp_prio.scene import Scene  # noqa: E402
from cbp_prio.sources.sumo.counterfactual import CounterfactualRecord  # noqa: E402


def test_max_displacement_uses_only_steps_valid_in_both() -> None:
    fact = np.zeros((2, 3, 2))
    branch = np.zeros((1, 2, 3, 2))
    branch[0, 0, 2] = [30.0, 40.0]  # 50 m at a step the factual future lacks
    branch[0, 0, 1] = [3.0, 4.0]  # 5 m
    fv = np.array([[True, True, False], [False, False, False]])
    bv = np.ones((1, 2, 3), dtype=bool)
    d = max_displacement_m(fact, fv, branch, bv)
    assert d[0, 0] == pytest.approx(5.0) and np.isnan(d[0, 1])
    with pytest.raises(ValueError, match="shapes"):
        max_displacement_m(fact, fv, branch[:, :1], bv[:, :1])


def test_follower_reacts_and_unrelated_car_does_not(scenario: dict[int, tuple[Scene, CounterfactualRecord]]) -> None:
    scene, rec = scenario[1]
    lab = scene_labels(scene, rec)
    ids = scene.ids.tolist()
    follower, side = ids.index(2), ids.index(3)
    assert lab.labelled[follower] and lab.labelled[side] and not lab.labelled[0]
    assert lab.reacts_to_ego[follower] and lab.reacts_displacement_m[follower] > 10.0
    assert not lab.reacts_to_ego[side] and lab.reacts_displacement_m[side] == 0.0
    # the ego drives a free road: neither removal moves it
    assert not lab.affects_ego.any() and np.nanmax(lab.affects_displacement_m) == 0.0
    assert lab.either[follower] and not lab.either[side]
    # the probe 400 m away on another road never moves; no dawdling, so the placebo moves nobody
    assert not lab.probe_reacts.any()
    assert np.nanmax(lab.placebo_displacement_m) == 0.0


def test_the_leader_affects_the_follower_as_ego(scenario: dict[int, tuple[Scene, CounterfactualRecord]]) -> None:
    scene, rec = scenario[2]  # ego = the follower: removing its leader frees it
    lab = scene_labels(scene, rec)
    leader = scene.ids.tolist().index(1)
    assert lab.affects_ego[leader] and lab.affects_displacement_m[leader] > 1.0


def test_thresholds_are_applied(scenario: dict[int, tuple[Scene, CounterfactualRecord]]) -> None:
    scene, rec = scenario[1]
    follower = scene.ids.tolist().index(2)
    d = scene_labels(scene, rec).reacts_displacement_m[follower]
    assert not scene_labels(scene, rec, LabelThresholds(reacts_m=float(d) + 1.0)).reacts_to_ego[follower]
    with pytest.raises(ValueError):
        LabelThresholds(reacts_m=0.0)


def test_stats_of_a_folder_without_removals_say_why_there_are_no_labels() -> None:
    """A folder made with --removals 0 has no labelled pairs: the text says so instead of printing NaNs."""
    from cbp_prio.causal.labels import format_label_stats

    nan = float("nan")
    stats = {
        "scenes": 3, "pairs": 0, "reacts_to_ego_fraction": nan, "affects_ego_fraction": nan, "either_fraction": nan,
        "by_distance_band": {}, "by_network_kind": {}, "by_ego_plan": {"brake": {"pairs": 0, "moved_fraction": nan}},
        "sanity": {"follower_brake_react_fraction": 0.9, "follower_cases": 10, "far_probe_react_fraction": 0.0,
                   "far_probe_cases": 4, "placebo_moved_fraction": nan, "placebo_cases": 0},
        "thresholds": {"reacts_m": 1.0, "affects_m": 1.0}, "rate_scenes_per_min": 34.0,
    }
    text = format_label_stats(stats)
    assert "--removals 0" in text and "nan" not in text
    assert "0.900 of 10" in text


def test_passes_over_a_folder_still_being_written_read_one_index_snapshot(cf_folder: Path, tmp_path: Path) -> None:
    """A generator that lists another shard mid-run does not change what a reader with a snapshot sees."""
    import json
    import shutil

    from cbp_prio.causal.labels import label_stats
    from cbp_prio.sources.shards import load_index
    from cbp_prio.sources.sumo.counterfactual import iter_counterfactuals

    folder = tmp_path / "cf"
    shutil.copytree(cf_folder, folder)
    snapshot = load_index(folder)
    n = sum(r["num_scenes"] for r in snapshot["shards"])
    grown = json.loads((folder / "index.json").read_text())
    copies = []
    for rec in grown["shards"]:  # the same complete shards again under new names: the folder "grew"
        copy = dict(rec)
        for key in ("file", "counterfactual_file"):
            copy[key] = f"grown-{rec[key]}"
            shutil.copyfile(folder / rec[key], folder / copy[key])
        copies.append(copy)
    grown["shards"] += copies
    grown["summary"]["num_scenes"] = 2 * n
    grown["runs"] = [*grown.get("runs", []), {"scenes": 999, "seconds": 1.0}]
    (folder / "index.json").write_text(json.dumps(grown))

    assert sum(1 for _ in iter_counterfactuals(folder)) == 2 * n  # without a snapshot: the folder as it is now
    assert sum(1 for _ in iter_counterfactuals(folder, snapshot)) == n
    stats = label_stats(folder, index=snapshot)
    assert stats["scenes"] == n
    assert stats["rate_scenes_per_min"] == pytest.approx(label_stats(cf_folder)["rate_scenes_per_min"])
