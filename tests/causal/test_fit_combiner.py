"""`cbp-prio fit-combiner` and the pair table on real (tiny) SUMO counterfactual folders, tiny model."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import cbp_prio
from cbp_prio.causal.labels import iter_labels
from cbp_prio.causal.pair_table import PairTable, build_pair_table, score_columns
from cbp_prio.cli import main as cli_main
from cbp_prio.combiner import COMBINER_FILE, COMBINER_KEY, FORMAT_VERSION, INPUTS
from cbp_prio.errors import ModelFileError
from cbp_prio.manifest import add_json_part
from cbp_prio.runtime import Predictor


def test_pair_table_rows_are_the_labelled_pairs(cf_training_folder: Path, tiny_model_dir: Path, tmp_path: Path) -> None:
    pred = Predictor.load(tiny_model_dir)
    table = build_pair_table(cf_training_folder, pred, progress=False)
    labelled = [(n, lab) for n, (_, _, lab) in enumerate(iter_labels(cf_training_folder))]
    assert table.values.shape == (sum(int(lab.labelled.sum()) for _, lab in labelled), len(score_columns()))
    assert np.isfinite(table.values).all()
    first = np.flatnonzero(table.scene == 0)
    np.testing.assert_array_equal(table.labels["either"][first], labelled[0][1].either[labelled[0][1].labelled])
    table.save(tmp_path / "t.npz")
    back = PairTable.load(tmp_path / "t.npz")
    np.testing.assert_array_equal(back.values, table.values) and back.columns == table.columns


def test_fit_combiner_ships_a_combiner(cf_training_folder: Path, cf_folder: Path, tiny_model_dir: Path,
                                      tmp_path: Path) -> None:
    models = tmp_path / "models"
    shutil.copytree(tiny_model_dir, models)
    # a combiner of an older runtime (other inputs): the folder no longer loads, and fit-combiner replaces it
    older = [i for i in INPUTS if "agent" not in i]
    stale = {"format_version": FORMAT_VERSION, "inputs": older, "heads": {}, "fitted_on": {}}
    add_json_part(models, COMBINER_KEY, COMBINER_FILE, stale)
    with pytest.raises(ModelFileError, match="fit-combiner"):
        Predictor.load(models)
    report = tmp_path / "fit.json"
    args = ["fit-combiner", "--data", str(cf_training_folder), "--model", str(models), "--report", str(report),
            "--folds", "2", "--steps", "200", "--no-progress"]
    assert cli_main(args) == 0
    pred = Predictor.load(models)
    assert pred.combiner is not None and set(pred.combiner.heads) == {"reacts_to_ego", "affects_ego"}
    fit = json.loads(report.read_text())
    assert set(fit["ablations_auroc"]) == {"without_removal", "without_maneuvers", "without_agent_plans",
                                           "geometry_only", "with_removal", "with_mi"}
    assert fit["fitted_on"]["seed"] == 8 and fit["fitted_on"]["removal_inputs"] is False
    scene = next(iter(iter_labels(cf_training_folder)))[0]
    sel = cbp_prio.select(scene, 2, predictor=pred)
    assert sel.strategy == "combined" and sel.query_rows["removals"] == 0
    # never on held-out networks
    with pytest.raises(SystemExit, match="not a training seed"):
        cli_main([*args[:2], str(cf_folder), *args[3:]])


def test_fit_fast_distils_the_default(cf_training_folder: Path, cf_folder: Path, tiny_model_dir: Path,
                                      tmp_path: Path) -> None:
    models = tmp_path / "models"
    shutil.copytree(tiny_model_dir, models)
    assert cli_main(["fit-combiner", "--data", str(cf_training_folder), "--model", str(models), "--report",
                     str(tmp_path / "c.json"), "--folds", "2", "--steps", "100", "--no-progress"]) == 0
    args = ["fit-fast", "--data", str(cf_training_folder), "--model", str(models), "--report",
            str(tmp_path / "f.json"), "--hidden", "8", "4", "--steps", "100", "--val-fraction", "0.34",
            "--no-progress"]
    assert cli_main(args) == 0
    report = json.loads((tmp_path / "f.json").read_text())
    assert report["fitted_on"]["teacher"] == "combined" and report["validation"]["scenes"] == 2
    assert -1.0 <= report["validation"]["spearman"] <= 1.0
    pred = Predictor.load(models)
    assert pred.fast_scorer is not None
    scene = next(iter(iter_labels(cf_training_folder)))[0]
    assert cbp_prio.select(scene, 2, strategy="fast", predictor=pred).strategy == "fast"
    assert cbp_prio.select(scene, 2, predictor=pred).strategy == "fast"  # the default once a folder has both
    assert cli_main(args) == 0  # a refit distils the exact scorer again, never the fast scorer it replaces
    assert json.loads((tmp_path / "f.json").read_text())["fitted_on"]["teacher"] == "combined"
    with pytest.raises(SystemExit, match="not a training seed"):
        cli_main([*args[:2], str(cf_folder), *args[3:]])
