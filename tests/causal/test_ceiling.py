"""The ceiling of the labels: labels against branch 0, a folder relabelled under perturbed random streams."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")

from cbp_prio.causal.ceiling import ceiling_from_labels, cohen_kappa, label_ceiling, label_score  # noqa: E402
from cbp_prio.causal.labels import LabelThresholds, iter_labels, max_displacement_m, scene_labels  # noqa: E402
from cbp_prio.sources.shards import load_index  # noqa: E402
from cbp_prio.sources.sumo.counterfactual import Intervention, iter_counterfactuals  # noqa: E402


@pytest.mark.parametrize(
    ("first", "second", "want"),
    [
        ([1, 1, 0, 0], [1, 1, 0, 0], 1.0),
        ([1, 1, 0, 0], [0, 0, 1, 1], -1.0),
        ([1, 0, 1, 0], [1, 1, 0, 0], 0.0),  # agreement 0.5 = chance
        ([1, 1, 1, 0], [1, 1, 0, 0], 0.5),  # p_o 0.75, p_e 0.5
        ([1, 1], [1, 1], math.nan),  # chance agreement 1
        ([], [], math.nan),
    ],
    ids=["equal", "opposite", "chance", "half", "constant", "empty"],
)
def test_cohen_kappa(first: list[int], second: list[int], want: float) -> None:
    got = cohen_kappa(np.asarray(first, dtype=bool), np.asarray(second, dtype=bool))
    assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(want)


def test_labels_of_an_ordinary_folder_equal_labels_against_the_factual_future(cf_folder: Path) -> None:
    """Branch 0 reproduces the factual future, so measuring against it changes no label."""
    t = LabelThresholds()
    for scene, rec, lab in iter_labels(cf_folder):
        assert scene.future_xy is not None and scene.future_valid is not None
        disp = max_displacement_m(scene.future_xy, scene.future_valid, rec.future_xy, rec.future_valid)
        removal = np.flatnonzero(rec.kind == int(Intervention.REMOVE))
        np.testing.assert_array_equal(lab.affects_displacement_m[rec.agent[removal]], disp[removal, scene.ego_index])
        agents = np.flatnonzero(lab.labelled)
        moved = np.nan_to_num(disp[np.isin(rec.kind, lab.plan_kind)], nan=0.0) > t.reacts_m
        np.testing.assert_array_equal(lab.reacts_to_ego[agents], moved[:, agents].any(axis=0))
        np.testing.assert_array_equal(lab.plan_displacement_m, disp[np.isin(rec.kind, lab.plan_kind)])


def test_labels_follow_branch_0_not_the_recorded_future(cf_folder: Path) -> None:
    """Every branch shifted by 5 m (branch 0 no longer the recorded future) gives the same labels."""
    scene, rec = next(iter_counterfactuals(cf_folder))
    shifted = replace(rec, future_xy=(rec.future_xy + np.float32(5.0)).astype(np.float32),
                      probe_xy=(rec.probe_xy + np.float32(5.0)).astype(np.float32))
    a, b = scene_labels(scene, rec), scene_labels(scene, shifted)
    for name in ("labelled", "reacts_to_ego", "affects_ego", "either", "probe_reacts"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_allclose(b.reacts_displacement_m, a.reacts_displacement_m, atol=1e-5)
    np.testing.assert_allclose(b.affects_displacement_m, a.affects_displacement_m, atol=1e-5)


def test_a_folder_is_its_own_perfect_ceiling(cf_folder: Path) -> None:
    c = label_ceiling(cf_folder, cf_folder)
    assert c["scenes"] == 4 and c["scenes_without_probes"] == 0 and c["pairs"] > 0
    assert not c["second_reseeded"] and c["second_dir"] == str(cf_folder)
    for name in ("reacts_to_ego", "affects_ego", "either"):
        assert c["agreement"][name] == 1.0
        assert math.isnan(c["kappa"][name]) or c["kappa"][name] == pytest.approx(1.0)
        # a label is its displacement over a threshold: the displacement ranks it perfectly
        assert math.isnan(c["ceiling_auroc"][name]) or c["ceiling_auroc"][name] == 1.0


def test_either_is_scored_by_the_larger_displacement(cf_folder: Path) -> None:
    _, _, lab = next(iter_labels(cf_folder))
    want = np.maximum(np.nan_to_num(lab.reacts_displacement_m), np.nan_to_num(lab.affects_displacement_m))
    np.testing.assert_array_equal(label_score(lab, "either"), want)
    with pytest.raises(ValueError, match="label"):
        label_score(lab, "neither")


def test_other_scenes_at_the_same_position_are_refused(cf_folder: Path) -> None:
    labelled = list(iter_labels(cf_folder))
    with pytest.raises(ValueError, match="scene 0 .*--seed"):
        ceiling_from_labels(labelled, labelled[::-1])


def test_reseeded_folder_relabels_the_same_scenes(cf_folder: Path, cf_folder_reseeded: Path) -> None:
    assert load_index(cf_folder_reseeded)["arguments"]["interventions"]["reseed_streams"] is True
    assert "reseed_streams" not in load_index(cf_folder)["arguments"]["interventions"]  # resumable as before
    moved = 0
    for (s1, r1), (s2, r2) in zip(iter_counterfactuals(cf_folder), iter_counterfactuals(cf_folder_reseeded),
                                  strict=True):
        np.testing.assert_array_equal(s1.ids, s2.ids)
        np.testing.assert_array_equal(s2.future_xy, s1.future_xy)  # the recorded future is the factual one
        assert int(Intervention.PLACEBO_REMOVE) not in r2.kind.tolist()
        np.testing.assert_array_equal(r2.probe_ids, r1.probe_ids)  # the probes are listed, and removed
        assert not r2.probe_valid.any()
        assert s2.future_valid is not None and s2.future_xy is not None
        both = s2.future_valid & r2.future_valid[0]
        moved += int((np.linalg.norm(r2.future_xy[0] - s2.future_xy, axis=-1)[both] > 0.0).any())
    assert moved > 0  # the perturbed factual differs from the recorded one somewhere
    c = label_ceiling(cf_folder, cf_folder_reseeded)
    assert c["second_reseeded"] and c["scenes"] + c["scenes_without_probes"] == 4 and c["scenes"] > 0
    for name in ("reacts_to_ego", "affects_ego", "either"):
        assert 0.0 <= c["agreement"][name] <= 1.0
        auc = c["ceiling_auroc"][name]
        assert math.isnan(auc) or 0.0 <= auc <= 1.0
