"""The ceiling of the causal labels: how well one labelling predicts another drawn under other random streams.

SUMO's drivers share random-number streams, so the labels of `cbp_prio.causal.labels` carry noise:
an intervention moves an agent partly by cause and partly because it changed who draws which
random number. A score cannot predict the labels better than the simulation predicts itself. To
measure that, the same scenes are labelled twice: the ordinary folder (*first*) and a folder made
with ``cbp-prio counterfactuals --reseed-streams`` (*second*: the same seed and first shards, every
branch run under perturbed streams, `cbp_prio.sources.sumo.counterfactual`). Per label, the first
run's displacement is used as a score of the second run's label:

- ``reacts_to_ego``: ``reacts_displacement_m``; ``affects_ego``: ``affects_displacement_m``;
  ``either``: the larger of the two (NaN counted as 0).
- ``ceiling_auroc``: per-scene AUROC (`bench.auroc`, scenes with both classes), averaged over scenes
  with its standard error: the number a strategy's per-scene AUROC is read against.
- ``agreement`` and ``kappa``: the fraction of labelled pairs where the two labellings agree, and
  Cohen's kappa (agreement beyond what the two label rates give by chance), pooled over pairs.

The pairs are those labelled in both runs. Scenes are matched in index order, and a pair of scenes
with other agent ids or current positions stops the computation (the folders are not the same
scenes). A scene of a reseeded folder without probes was not perturbed (its labels equal the
ordinary run's): it is skipped and counted. The perturbation reaches only the streams the probes
drew from, so the ceiling is an optimistic upper bound on label agreement.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from typing import Any, Final

import numpy as np

from cbp_prio import metrics
from cbp_prio.array_types import NDArrayBool, NDArrayFloat
from cbp_prio.causal.bench import auroc
from cbp_prio.causal.labels import LabelThresholds, SceneLabels, iter_labels
from cbp_prio.scene import Scene
from cbp_prio.sources.sumo.counterfactual import CounterfactualRecord

CEILING_LABELS: Final = ("reacts_to_ego", "affects_ego", "either")

Labelled = tuple[Scene, CounterfactualRecord, SceneLabels]


def label_score(labels: SceneLabels, label: str) -> NDArrayFloat:
    """The displacement that scores a label.

    Args:
        labels: a scene's labels.
        label: one of `CEILING_LABELS`.

    Returns:
        (A,) float64 displacement [m], NaN counted as 0.
    """
    reacts = np.nan_to_num(labels.reacts_displacement_m, nan=0.0)
    affects = np.nan_to_num(labels.affects_displacement_m, nan=0.0)
    by_label = {"reacts_to_ego": reacts, "affects_ego": affects, "either": np.maximum(reacts, affects)}
    if label not in by_label:
        raise ValueError(f"label: want one of {CEILING_LABELS}, got {label!r}")
    return np.asarray(by_label[label], dtype=np.float64)


def cohen_kappa(first: NDArrayBool, second: NDArrayBool) -> float:
    """Cohen's kappa of two binary labellings of the same items.

    Args:
        first: (n,) bool.
        second: (n,) bool.

    Returns:
        ``(p_o - p_e) / (1 - p_e)`` with observed agreement p_o and chance agreement p_e; NaN
        without items or when chance agreement is 1 (both labellings constant and equal).
    """
    a, b = np.asarray(first, dtype=bool), np.asarray(second, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape}, {b.shape}")
    if a.size == 0:
        return math.nan
    p_o = float((a == b).mean())
    pa, pb = float(a.mean()), float(b.mean())
    p_e = pa * pb + (1.0 - pa) * (1.0 - pb)
    return (p_o - p_e) / (1.0 - p_e) if p_e < 1.0 else math.nan


def _check_same_scene(k: int, first: Scene, second: Scene) -> None:
    if not (np.array_equal(first.ids, second.ids) and first.ego_index == second.ego_index
            and np.array_equal(first.current_xy, second.current_xy)):
        raise ValueError(
            f"scene {k} (index order; ego id {int(first.ids[first.ego_index])} vs "
            f"{int(second.ids[second.ego_index])}): the folders hold other scenes here (agent ids or current "
            "positions differ); the relabelled folder must be made with the same --seed and --shard-size")


def ceiling_from_labels(first: Iterable[Labelled], second: Iterable[Labelled],
                        skip_without_probes: bool = True) -> dict[str, Any]:
    """The ceiling of labels given as two labelled scene sequences, matched by position.

    Args:
        first: (scene, record, labels) of the first run, in index order; its displacements score.
        second: the same scenes labelled again; its labels are the truth. The shorter sequence sets
            the number of scenes.
        skip_without_probes: skip the scenes whose second record has no probes (not perturbed).

    Returns:
        JSON-ready dict (module docstring): ``ceiling_auroc``, ``ceiling_auroc_se``, ``scenes_auroc``
        (scenes with both classes, by label), ``agreement``, ``kappa``, ``positive_fraction_first``,
        ``positive_fraction_second`` (by label), ``scenes``, ``pairs``, ``scenes_without_probes``.

    Raises:
        ValueError: the k-th scenes of the two sequences are not the same scene.
    """
    aucs: dict[str, list[float]] = {name: [] for name in CEILING_LABELS}
    got: dict[str, list[NDArrayBool]] = {name: [] for name in CEILING_LABELS}
    want: dict[str, list[NDArrayBool]] = {name: [] for name in CEILING_LABELS}
    scenes = skipped = 0
    for k, ((s1, _, lab1), (s2, rec2, lab2)) in enumerate(zip(first, second, strict=False)):
        _check_same_scene(k, s1, s2)
        if skip_without_probes and rec2.probe_ids.shape[0] == 0:
            skipped += 1
            continue
        scenes += 1
        pairs = np.flatnonzero(lab1.labelled & lab2.labelled)
        for name in CEILING_LABELS:
            truth = np.asarray(getattr(lab2, name)[pairs], dtype=bool)
            aucs[name].append(auroc(label_score(lab1, name)[pairs], truth))
            got[name].append(np.asarray(getattr(lab1, name)[pairs], dtype=bool))
            want[name].append(truth)
    out: dict[str, Any] = {"ceiling_auroc": {}, "ceiling_auroc_se": {}, "scenes_auroc": {}, "agreement": {},
                           "kappa": {}, "positive_fraction_first": {}, "positive_fraction_second": {}}
    n_pairs = 0
    for name in CEILING_LABELS:
        m, se = metrics.mean_and_se(np.asarray(aucs[name], dtype=np.float64))
        a = np.concatenate(got[name]) if got[name] else np.zeros(0, dtype=bool)
        b = np.concatenate(want[name]) if want[name] else np.zeros(0, dtype=bool)
        n_pairs = int(a.size)
        out["ceiling_auroc"][name], out["ceiling_auroc_se"][name] = m, se
        out["scenes_auroc"][name] = int(np.isfinite(aucs[name]).sum())
        out["agreement"][name] = float((a == b).mean()) if a.size else math.nan
        out["kappa"][name] = cohen_kappa(a, b)
        out["positive_fraction_first"][name] = float(a.mean()) if a.size else math.nan
        out["positive_fraction_second"][name] = float(b.mean()) if b.size else math.nan
    out.update({"scenes": scenes, "pairs": n_pairs, "scenes_without_probes": skipped})
    return out


def label_ceiling(first_dir: str | os.PathLike[str], second_dir: str | os.PathLike[str],
                  thresholds: LabelThresholds = LabelThresholds()) -> dict[str, Any]:  # noqa: B008 - frozen
    """The ceiling of the labels of ``first_dir`` measured against a relabelled ``second_dir``.

    Args:
        first_dir: a counterfactual folder (e.g. the benchmark's).
        second_dir: the same scenes (same seed and first shards, any number of them) labelled again,
            normally made with ``--reseed-streams``; its scenes without probes are skipped only then.
        thresholds: label thresholds of both labellings.

    Returns:
        `ceiling_from_labels` output, plus ``first_dir``, ``second_dir``, ``second_reseeded`` (the
        second folder was made with ``--reseed-streams``) and ``thresholds``.

    Raises:
        ValueError: the folders do not hold the same scenes in the same order (the message names
            the first scene that differs).
    """
    from cbp_prio.sources.shards import load_index

    first_index, second_index = load_index(first_dir), load_index(second_dir)
    reseeded = bool(second_index.get("arguments", {}).get("interventions", {}).get("reseed_streams", False))
    out = ceiling_from_labels(iter_labels(first_dir, thresholds, first_index),
                              iter_labels(second_dir, thresholds, second_index), skip_without_probes=reseeded)
    out.update({"first_dir": str(first_dir), "second_dir": str(second_dir), "second_reseeded": reseeded,
                "thresholds": {"reacts_m": thresholds.reacts_m, "affects_m": thresholds.affects_m}})
    return out
