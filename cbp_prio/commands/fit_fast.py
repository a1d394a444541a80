"""``cbp-prio fit-fast``: distil a models folder's exact ranking into its fast scorer (`cbp_prio.fast_scorer`).

The teacher is the folder's exact scorer (`cbp_prio.selection.exact_strategy`: ``combined``; never an
existing fast scorer, so a refit distils the same teacher) on every candidate of every scene of one
or more *training-network* data folders (any shard folder: ``cbp-prio generate`` or ``counterfactuals``
output; held-out seeds are refused). A scene-grouped split holds out ``--val-fraction`` of the scenes:
the report gives their top-N overlap with the teacher, the per-scene Spearman correlation and the same
for ``distance`` (the control: what a ranking that needs no model reaches). The final scorer is fitted
on every scene and listed in the manifest as ``graphs.fast_scorer``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayInt
from cbp_prio.metrics import top_k_overlap

HELP: Final = "distil the exact ranking (combined) into the fast scorer (strategy 'fast') of a models folder"
TOP_N: Final = (4, 8)


def top_overlap(pred: NDArrayFloat, teacher: NDArrayFloat, scene: NDArrayInt, n: int) -> tuple[float, int]:
    """Mean over scenes with more than ``n`` candidates of |top-n(pred) ∩ top-n(teacher)| / n.

    Args:
        pred: (R,) scores.
        teacher: (R,) reference scores.
        scene: (R,) scene of each row.
        n: N.

    Returns:
        The mean overlap and the number of scenes it averages.
    """
    values = []
    for s in np.unique(scene):
        m = scene == s
        if m.sum() > n:
            values.append(top_k_overlap(np.argsort(-pred[m], kind="stable"), np.argsort(-teacher[m], kind="stable"), n))
    return (float(np.mean(values)) if values else float("nan")), len(values)


def spearman_per_scene(pred: NDArrayFloat, teacher: NDArrayFloat, scene: NDArrayInt) -> float:
    """Mean over scenes with at least 3 candidates of the rank correlation of ``pred`` with ``teacher``."""
    values = []
    for s in np.unique(scene):
        m = scene == s
        if m.sum() >= 3:
            ra = np.argsort(np.argsort(pred[m], kind="stable"), kind="stable").astype(float)
            rb = np.argsort(np.argsort(teacher[m], kind="stable"), kind="stable").astype(float)
            if ra.std() > 0 and rb.std() > 0:
                values.append(float(np.corrcoef(ra, rb)[0, 1]))
    return float(np.mean(values)) if values else float("nan")


def teacher_rows(data_dirs: Sequence[Path], predictor: Any, max_scenes: int | None,
                 progress: bool, teacher: str) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayInt, NDArrayFloat]:
    """Inputs, teacher scores, scene numbers and distances of every candidate of the folders' scenes.

    Args:
        data_dirs: shard folders.
        predictor: the models folder's predictor.
        max_scenes: at most this many scenes in all.
        progress: show a progress bar.
        teacher: the strategy whose scores are distilled.

    Returns:
        (R, I) inputs, (R,) teacher scores, (R,) scene numbers, (R,) current distances [m].
    """
    from tqdm import tqdm

    from cbp_prio.fast_scorer import fast_inputs
    from cbp_prio.pair_scores import pair_geometry
    from cbp_prio.selection import select
    from cbp_prio.sources.shards import iter_scenes

    xs, ys, ss, ds = [], [], [], []
    n = 0
    bar = tqdm(total=max_scenes, unit="scene", disable=not progress)
    for folder in data_dirs:
        for scene in iter_scenes(folder):
            if max_scenes is not None and n >= max_scenes:
                break
            sel = select(scene, scene.num_agents, strategy=teacher, predictor=predictor)
            enc = sel.encoded
            n += 1
            bar.update(1)
            if enc is None or enc.num_agents < 2:
                continue
            geo = pair_geometry(enc, np.arange(1, enc.num_agents))
            xs.append(fast_inputs(enc.agent_emb[0], geo))
            ys.append(np.asarray([sel.scores[int(i)] for i in enc.ids[1:]], dtype=np.float64))
            ss.append(np.full(enc.num_agents - 1, n, np.int64))
            ds.append(geo["distance_m"])
    bar.close()
    if not xs:
        raise SystemExit("fit-fast: no scene with an agent besides the ego")
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(ss), np.concatenate(ds)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the subcommand's options.

    Args:
        parser: the subcommand parser.
    """
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="training-network shard folders")
    parser.add_argument("--model", type=Path, required=True, help="models folder (teacher, and where it is added)")
    parser.add_argument("--report", type=Path, required=True, help="fit report JSON")
    parser.add_argument("--max-scenes", type=int, default=None, help="at most this many scenes in all")
    parser.add_argument("--hidden", type=int, nargs=2, default=(64, 32), help="hidden units of the two layers")
    parser.add_argument("--l2", type=float, default=1e-2, help="weight decay")
    parser.add_argument("--steps", type=int, default=1500, help="optimiser steps")
    parser.add_argument("--val-fraction", type=float, default=0.2, help="scenes held out for the report")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    """Distil, report and ship the fast scorer.

    Args:
        args: parsed options.

    Returns:
        Exit code.
    """
    from cbp_prio.fast_scorer import FAST_FILE, FAST_KEY, fit_fast_scorer
    from cbp_prio.io_utils import json_safe, write_json_atomic
    from cbp_prio.manifest import add_json_part
    from cbp_prio.runtime import Predictor
    from cbp_prio.selection import exact_strategy
    from cbp_prio.sources.shards import load_index
    from cbp_prio.sources.sumo.generate import TEST_SEED_MIN

    if not 0.0 < args.val_fraction < 1.0:
        raise SystemExit("--val-fraction must lie in (0, 1)")
    seeds = []
    for folder in args.data:
        arguments = load_index(folder).get("arguments", {})
        seed = int(arguments.get("base", arguments).get("seed", -1))  # counterfactual folders nest it in base
        if not 0 <= seed < TEST_SEED_MIN:
            raise SystemExit(f"{folder}: seed {seed} is not a training seed (< {TEST_SEED_MIN}); the fast scorer is "
                             "distilled on training networks only")
        seeds.append(seed)
    predictor = Predictor.load(args.model)
    teacher = exact_strategy(predictor)
    x, y, scene, dist = teacher_rows(args.data, predictor, args.max_scenes, not args.no_progress, teacher)
    scenes = np.unique(scene)
    held = np.random.default_rng(0).choice(scenes, max(1, int(round(args.val_fraction * scenes.size))), replace=False)
    val = np.isin(scene, held)
    knobs = {"hidden": tuple(args.hidden), "l2": args.l2, "steps": args.steps}
    probe = fit_fast_scorer(x[~val], y[~val], **knobs)
    pred = probe.score_of(x[val])
    validation: dict[str, Any] = {"scenes": int(held.size), "rows": int(val.sum()),
                                  "spearman": spearman_per_scene(pred, y[val], scene[val]),
                                  "spearman_distance": spearman_per_scene(-dist[val], y[val], scene[val])}
    for n in TOP_N:
        validation[f"top{n}_overlap"], validation[f"top{n}_scenes"] = top_overlap(pred, y[val], scene[val], n)
        validation[f"top{n}_overlap_distance"] = top_overlap(-dist[val], y[val], scene[val], n)[0]
    fitted_on = {"data": [str(d) for d in args.data], "seeds": seeds, "scenes": int(scenes.size),
                 "rows": int(x.shape[0]), "teacher": teacher, "model_version": predictor.model_version, **knobs}
    final = fit_fast_scorer(x, y, **knobs)
    scorer = type(final)(final.mean, final.scale, final.w1, final.b1, final.w2, final.b2, final.w3, final.b3,
                         fitted_on)
    add_json_part(args.model, FAST_KEY, FAST_FILE, scorer.to_json())
    Predictor.load(args.model)  # the folder loads with it (sha256, shapes)
    write_json_atomic(args.report, json_safe({"fitted_on": fitted_on, "validation": validation}))
    print(f"fast scorer distilled from {teacher!r} on {x.shape[0]} pairs of {scenes.size} training scenes; "
          f"held-out scenes: top-8 overlap {validation['top8_overlap']:.3f} (distance "
          f"{validation['top8_overlap_distance']:.3f}), Spearman {validation['spearman']:.3f} "
          f"(distance {validation['spearman_distance']:.3f})")
    return 0
