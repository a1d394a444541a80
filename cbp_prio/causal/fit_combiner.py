"""``cbp-prio fit-combiner``: fit the learned combiner on training-network counterfactual labels and ship it.

Builds the pair table of a *training* counterfactual folder (`cbp_prio.causal.pair_table`; a held-out
folder, seed >= 1000, is refused: the held-out benchmark must never teach the ranking), reports the
combiner's per-scene AUROC in a scene-grouped k-fold cross-validation next to each single score and
to ablations without the removal, the maneuver and the agent-plan inputs (the controls of the gain),
and to the same combiner with the removal inputs (which the default ``combined`` does not compute:
`cbp_prio.selection.SelectionConfig.combined_removals`; it is then fitted with them at 0) and with the
MI (which it does not take: the MI's conditional decoding of 7 x C rows adds nothing to the cross-validated
AUROC, ``ablations_auroc.with_mi``), fits the
final combiner on every row, writes ``combiner.json`` into the models folder and lists it in
the manifest as ``graphs.combiner`` with its sha256 (`cbp_prio.runtime.Predictor` loads it;
`cbp_prio.select`'s default strategy then ranks by it). The fit report goes to ``--report``.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt

if TYPE_CHECKING:
    from cbp_prio.combiner import Combiner

HELP: Final = "fit the learned ranking combiner on training-network counterfactual labels, add it to a models folder"
LABELS: Final = ("reacts_to_ego", "affects_ego", "either")
_REMOVAL_INPUTS: Final = ("log_affects", "log_affects_shift")
_MANEUVER_INPUTS: Final = ("log_reacts", "log_kl_keep", "log_kl_brake", "log_kl_accelerate", "log_kl_lane_change",
                           "log_kl_stop")
_AGENT_PLAN_INPUTS: Final = ("log_affects_plan", "log_kl_agent_keep", "log_kl_agent_brake", "log_kl_agent_accelerate")
ABLATIONS: Final[Mapping[str, tuple[str, ...]]] = {
    "without_removal": _REMOVAL_INPUTS,
    "without_maneuvers": _MANEUVER_INPUTS,
    "without_agent_plans": _AGENT_PLAN_INPUTS,
    "geometry_only": (*_MANEUVER_INPUTS, *_REMOVAL_INPUTS, *_AGENT_PLAN_INPUTS),
}
"""Input groups zeroed (after standardisation: set to their mean) for the ablation controls."""
RULES: Final[Mapping[str, tuple[str, ...]]] = {"union": ("reacts_to_ego", "affects_ego"), "either": ("either",)}
"""The heads each combination rule fits (`cbp_prio.combiner.Combiner`)."""


def per_scene_auroc(score: NDArrayFloat, positive: NDArrayBool, scene: NDArrayInt) -> float:
    """Mean over scenes (with both classes) of the within-scene AUROC.

    Args:
        score: (R,) higher = more likely positive.
        positive: (R,) labels.
        scene: (R,) scene of each row.

    Returns:
        The mean (NaN without a scene having both classes).
    """
    from cbp_prio.causal.bench import auroc

    values = [auroc(score[scene == s], positive[scene == s]) for s in np.unique(scene)]
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def fit_heads(x: NDArrayFloat, labels: Mapping[str, NDArrayBool], rule: str, hidden: int, l2: float,
              steps: int, fitted_on: Mapping[str, Any] | None = None) -> Combiner:
    """Fit the heads a rule needs.

    Args:
        x: (R, D) design matrix.
        labels: label -> (R,) bool.
        rule: ``"union"`` (a head per direction, ranked by P(reacts or affects)) or ``"either"`` (one head).
        hidden: hidden units.
        l2: weight decay.
        steps: optimiser steps.
        fitted_on: stored with the combiner.

    Returns:
        The combiner.
    """
    from cbp_prio.combiner import Combiner, fit_combiner

    names = RULES[rule]
    return Combiner({n: fit_combiner(x, labels[n], hidden=hidden, l2=l2, steps=steps) for n in names}, fitted_on)


def cross_validate(x: NDArrayFloat, labels: Mapping[str, NDArrayBool], scene: NDArrayInt, folds: int, rule: str,
                   hidden: int, l2: float, steps: int, drop: tuple[str, ...] = ()) -> dict[str, float]:
    """Scene-grouped k-fold cross-validated per-scene AUROC of the combiner's ranking score.

    Args:
        x: (R, D) design matrix.
        labels: label -> (R,) bool.
        scene: (R,) scene of each row.
        folds: k.
        rule: see `fit_heads`.
        hidden: hidden units.
        l2: weight decay.
        steps: optimiser steps.
        drop: inputs replaced by their training mean (ablation).

    Returns:
        Label -> AUROC of the ranking score.
    """
    from cbp_prio.combiner import INPUTS

    cols = [INPUTS.index(name) for name in drop]
    scenes = np.random.default_rng(0).permutation(np.unique(scene))
    pred = np.zeros(x.shape[0])
    for part in np.array_split(scenes, folds):
        test = np.isin(scene, part)
        xt = x.copy()
        if cols:
            xt[:, cols] = x[~test][:, cols].mean(axis=0)
        train_labels = {k: v[~test] for k, v in labels.items()}
        single = [k for k in RULES[rule] if train_labels[k].min() == train_labels[k].max()]
        if single:
            raise ValueError(f"cross-validation: a training fold has a single class of {single}; use fewer "
                             "--folds or more scenes")
        pred[test] = fit_heads(xt[~test], train_labels, rule, hidden, l2, steps).logit_of(xt[test])
    return {name: per_scene_auroc(pred, labels[name], scene) for name in LABELS}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the subcommand's options.

    Args:
        parser: the subcommand parser.
    """
    parser.add_argument("--data", type=Path, required=True,
                        help="training-network counterfactual folder (cbp-prio counterfactuals --seed < 1000)")
    parser.add_argument("--model", type=Path, required=True, help="models folder the combiner is added to")
    parser.add_argument("--report", type=Path, required=True, help="fit report JSON (cross-validation, ablations)")
    parser.add_argument("--table", type=Path, default=None,
                        help="cache of the pair table (.npz): read when present, else written")
    parser.add_argument("--rule", choices=sorted(RULES), default="union",
                        help="union: a head per direction ranked by P(reacts or affects); either: one head")
    parser.add_argument("--hidden", type=int, default=8, help="hidden units (0: logistic regression)")
    parser.add_argument("--l2", type=float, default=1e-2, help="weight decay")
    parser.add_argument("--steps", type=int, default=1500, help="optimiser steps")
    parser.add_argument("--folds", type=int, default=5, help="cross-validation folds (grouped by scene)")
    parser.add_argument("--max-scenes", type=int, default=None, help="use the first scenes only")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    """Fit, cross-validate and ship the combiner.

    Args:
        args: parsed options.

    Returns:
        Exit code.
    """
    from cbp_prio.causal.pair_table import PairTable, build_pair_table
    from cbp_prio.combiner import COMBINER_FILE, COMBINER_KEY, INPUTS, design_matrix
    from cbp_prio.io_utils import json_safe, write_json_atomic
    from cbp_prio.manifest import add_json_part
    from cbp_prio.runtime import Predictor
    from cbp_prio.selection import SelectionConfig
    from cbp_prio.sources.shards import load_index
    from cbp_prio.sources.sumo.generate import TEST_SEED_MIN

    index = load_index(args.data)
    seed = int(index.get("arguments", {}).get("base", {}).get("seed", -1))
    if not 0 <= seed < TEST_SEED_MIN:
        raise SystemExit(f"{args.data}: seed {seed} is not a training seed (< {TEST_SEED_MIN}); the combiner is "
                         "fitted on training networks only, never on the held-out benchmark")
    predictor = Predictor.load(args.model, combiner=False)  # the combiner is what is fitted here
    if args.table is not None and args.table.exists():
        table = PairTable.load(args.table)
    else:
        table = build_pair_table(args.data, predictor, max_scenes=args.max_scenes, progress=not args.no_progress)
        if args.table is not None:
            table.save(args.table)
    columns = {c: table.column(c) for c in table.columns}
    x_with_removal = design_matrix(columns)
    removals = SelectionConfig().combined_removals
    if not removals:  # the default `combined` computes no removal effect: fit with it at 0, as it runs
        columns["affects"] = np.zeros_like(columns["affects"])
        columns["affects_shift_m"] = np.zeros_like(columns["affects_shift_m"])
    x = design_matrix(columns)
    labels = table.labels
    knobs = (args.rule, args.hidden, args.l2, args.steps)
    for name in RULES[args.rule]:
        if labels[name].min() == labels[name].max():
            raise SystemExit(f"{args.data}: every labelled pair has the same {name} label; more scenes are needed")
    try:
        cv = cross_validate(x, labels, table.scene, args.folds, *knobs)
    except ValueError as e:
        raise SystemExit(f"{args.data}: {e}") from e
    ablations = {name: cross_validate(x_with_removal, labels, table.scene, args.folds, *knobs, drop=drop)
                 for name, drop in ABLATIONS.items()}
    ablations["with_removal"] = cross_validate(x_with_removal, labels, table.scene, args.folds, *knobs)
    x_with_mi = np.concatenate([x, np.log1p(np.maximum(columns["mi"], 0.0))[:, None]], axis=1)
    ablations["with_mi"] = cross_validate(x_with_mi, labels, table.scene, args.folds, *knobs)
    singles: dict[str, dict[str, float]] = {}
    for name, col, sign in (("mi", "mi", 1.0), ("reacts", "reacts", 1.0), ("affects", "affects", 1.0),
                            ("affects_plan", "affects_plan", 1.0), ("distance", "distance_m", -1.0)):
        singles[name] = {lab: per_scene_auroc(sign * table.column(col), labels[lab], table.scene) for lab in LABELS}
    fitted_on = {"data": str(args.data), "seed": seed, "rows": int(x.shape[0]),
                 "scenes": int(np.unique(table.scene).size), "rule": args.rule, "hidden": args.hidden,
                 "removal_inputs": removals,
                 "shards": [int(r["shard"]) for r in index["shards"]], "folder_complete": bool(index.get("complete")),
                 "l2": args.l2, "steps": args.steps, "model_version": predictor.model_version}
    combiner = fit_heads(x, labels, *knobs, fitted_on=fitted_on)
    root = Path(args.model)
    add_json_part(root, COMBINER_KEY, COMBINER_FILE, combiner.to_json())
    Predictor.load(root)  # the folder loads with the new combiner (sha256, shapes)
    report: dict[str, Any] = {"fitted_on": fitted_on, "inputs": list(INPUTS),
                              "label_rates": {k: float(v.mean()) for k, v in labels.items()},
                              "cross_validated_auroc": cv, "ablations_auroc": ablations,
                              "single_scores_auroc": singles}
    write_json_atomic(args.report, json_safe(report))
    print(f"combiner fitted on {x.shape[0]} pairs of {fitted_on['scenes']} training scenes; written to "
          f"{root / COMBINER_FILE}")
    for name, res in (("combiner (cv)", cv), *ablations.items(), *singles.items()):
        print(f"  {name:18s} " + "  ".join(f"{lab} {res[lab]:.3f}" for lab in LABELS))
    return 0
