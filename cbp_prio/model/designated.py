"""Leaderboard-style evaluation: marginal predictions of each scenario's designated tracks, scored once each.

``cbp-prio evaluate --targets designated`` on a folder written by ``cbp-prio convert``: per scene,
the tracks the benchmark scores (from the index, `cbp_prio.sources.convert`) are predicted
marginally (the model's marginal query) and scored once each in the chosen convention:

- ``av2``: the focal track (``focal_id``, the single-agent challenge) with `metrics.av2_metrics`;
- ``womd``: ``tracks_to_predict`` with `metrics.womd_metrics`, averaged per object type and then
  over the types present (WOMD reports the mean over vehicle, pedestrian and cyclist).

A constant-velocity baseline is scored on the same tracks. Designated tracks that the features
drop (not observed now, beyond the agent cap) cannot be predicted and are counted, not scored.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from itertools import islice
from typing import Any

import numpy as np

from cbp_prio import metrics
from cbp_prio.config import AgentType
from cbp_prio.features import build_features
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.model.evaluate import predict_queries
from cbp_prio.model.network import CBPModel
from cbp_prio.scene import Scene

DESIGNATED_CONVENTIONS = ("av2", "womd")


def designated_ids(meta: dict[str, Any], convention: str) -> list[int]:
    """Agent ids a benchmark scores in one scene, from its index metadata.

    Args:
        meta: the scene's entry of an index shard's ``scenarios`` list.
        convention: ``"av2"`` (focal track) or ``"womd"`` (tracks to predict).

    Returns:
        The ids (possibly empty).

    Raises:
        KeyError: the metadata lacks the field (not converted from that dataset).
    """
    if convention == "av2":
        focal = meta["focal_id"]
        return [] if focal is None else [int(focal)]
    if convention == "womd":
        return [int(i) for i in meta["tracks_to_predict"]]
    raise ValueError(f"convention: expected one of {DESIGNATED_CONVENTIONS}, got {convention!r}")


def iter_designated(data_dir: str | os.PathLike[str], convention: str) -> Iterator[tuple[Scene, list[int]]]:
    """Scenes of a converted folder with the agent ids the benchmark scores in each.

    Args:
        data_dir: a folder written by ``cbp-prio convert``.
        convention: ``"av2"`` or ``"womd"``.

    Yields:
        ``(scene, designated ids)`` in index order.

    Raises:
        ValueError: a shard lacks per-scene metadata or the metadata lacks the convention's field.
    """
    from pathlib import Path

    from cbp_prio.sources.shards import load_index, read_shard

    root = Path(data_dir)
    for rec in load_index(root)["shards"]:
        metas = rec.get("scenarios")
        if metas is None:
            raise ValueError(f"{root}: shard {rec['file']} has no per-scene metadata (not from `cbp-prio convert`)")
        scenes = read_shard(root / str(rec["file"]))
        if len(metas) != len(scenes):
            raise ValueError(f"{root}: shard {rec['file']}: {len(metas)} metadata entries for {len(scenes)} scenes")
        for scene, meta in zip(scenes, metas, strict=True):
            try:
                yield scene, designated_ids(meta, convention)
            except KeyError as e:
                raise ValueError(f"{root}: shard {rec['file']}: no {e} in the scene metadata for {convention}") from e


def score_designated(
    model: CBPModel,
    items: Iterable[tuple[Scene, list[int]]],
    convention: str,
    progress: bool = True,
) -> dict[str, dict[str, np.ndarray]]:
    """Per designated track: convention metrics of the model's marginal and of constant velocity.

    Args:
        model: the network (eval mode).
        items: iterable of ``(scene, designated ids)``.
        convention: ``"av2"`` or ``"womd"``.
        progress: show a progress bar.

    Returns:
        ``{"marginal": {metric: (M,)}, "constant_velocity": {...}, "meta": {"type": (M,), "scene": (M,),
        "missing": (1,) designated tracks not in the features}}``.
    """
    from tqdm import tqdm

    cfg = model.features
    rows: dict[str, dict[str, list[np.ndarray]]] = {"marginal": {}, "constant_velocity": {}}
    types: list[np.ndarray] = []
    scene_of: list[np.ndarray] = []
    missing = 0
    for s_idx, (scene, ids) in enumerate(tqdm(items, desc="designated", disable=not progress)):
        if scene.future_xy is None or not ids:
            continue
        f = build_features(scene, cfg)
        assert f.future_xy is not None and f.future_valid is not None
        kept = {int(scene.ids[i]): k for k, i in enumerate(f.agent_index.tolist())}
        idx = np.array([kept[i] for i in ids if i in kept], dtype=np.int64)
        missing += len(ids) - idx.size
        if idx.size == 0:
            continue
        marg = predict_queries(model, f, np.array([-1]), np.zeros((1, cfg.future_steps, 2)), idx)[0]
        cv = metrics.constant_velocity_gmm(
            f.agent_xy[idx].astype(np.float64),
            f.agent_history[idx, -1, 2:4].astype(np.float64) * cfg.velocity_scale_mps,
            cfg.future_steps,
            cfg.dt_s,
        )
        truth, valid = f.future_xy[idx].astype(np.float64), f.future_valid[idx]
        for name, g in (("marginal", marg), ("constant_velocity", cv)):
            for k, v in _convention(convention, g, truth, valid, f, idx, cfg.dt_s).items():
                rows[name].setdefault(k, []).append(v)
        types.append(f.agent_type[idx])
        scene_of.append(np.full(idx.size, s_idx))
    if not types:
        raise ValueError(f"no designated track could be scored ({missing} not in the features)")
    out: dict[str, dict[str, np.ndarray]] = {
        name: {k: np.concatenate(v) for k, v in r.items()} for name, r in rows.items()
    }
    out["meta"] = {"type": np.concatenate(types), "scene": np.concatenate(scene_of), "missing": np.array([missing])}
    return out


def _convention(
    convention: str, g: TrajectoryGMM, truth: np.ndarray, valid: np.ndarray, f: Any, idx: np.ndarray, dt_s: float
) -> dict[str, np.ndarray]:
    if convention == "av2":
        return metrics.av2_metrics(g, truth, valid, dt_s=dt_s)
    heading = metrics.heading_from_path(truth, valid, f.agent_heading[idx].astype(np.float64))
    return metrics.womd_metrics(g, truth, valid, heading, f.agent_speed_mps[idx].astype(np.float64), dt_s=dt_s)


def summarise_designated(scores: dict[str, dict[str, np.ndarray]], convention: str) -> dict[str, Any]:
    """Means (and SEs, rows) per predictor; for WOMD also per object type and the mean over types.

    Args:
        scores: the output of `score_designated`.
        convention: ``"av2"`` or ``"womd"``.

    Returns:
        ``{"marginal": {...}, "constant_velocity": {...}, "tracks", "scenes", "not_in_features"}``.
    """
    meta = scores["meta"]
    out: dict[str, Any] = {}
    for name in ("marginal", "constant_velocity"):
        row: dict[str, Any] = {}
        for k, v in scores[name].items():
            mean, se = metrics.mean_and_se(v)
            row[k], row[f"{k}_se"], row[f"{k}_rows"] = mean, se, int(np.isfinite(v).sum())
        if convention == "womd":
            by_type: dict[str, dict[str, float]] = {}
            for t in (AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.CYCLIST):
                sel = meta["type"] == int(t)
                if sel.any():
                    by_type[t.name.lower()] = {k: metrics.mean_and_se(v[sel])[0] for k, v in scores[name].items()}
            row["by_type"] = by_type
            row["mean_over_types"] = {
                k: float(np.nanmean([b[k] for b in by_type.values()])) if by_type else float("nan")
                for k in scores[name]
            }
        out[name] = row
    out["tracks"] = int(meta["type"].size)
    out["scenes"] = int(np.unique(meta["scene"]).size)
    out["not_in_features"] = int(meta["missing"][0])
    return out


def evaluate_designated(
    model_path: str | os.PathLike[str],
    data_dir: str | os.PathLike[str],
    convention: str,
    max_scenes: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate a model on the designated tracks of a converted folder (see the module docstring).

    Args:
        model_path: ``model.pt`` or a folder holding it.
        data_dir: a folder written by ``cbp-prio convert``.
        convention: ``"av2"`` or ``"womd"``.
        max_scenes: only the first scenes.
        progress: show a progress bar.

    Returns:
        The summary of `summarise_designated` plus ``model``, ``data``, ``convention``, ``targets``.
    """
    from cbp_prio.model.checkpoint import data_summary, load_model

    if convention not in DESIGNATED_CONVENTIONS:
        raise ValueError(f"--targets designated needs --convention av2 or womd, got {convention!r}")
    model, _, _ = load_model(model_path)
    items: Iterator[tuple[Scene, list[int]]] = iter_designated(data_dir, convention)
    if max_scenes is not None:
        items = islice(items, max_scenes)
    summary = summarise_designated(score_designated(model, items, convention, progress), convention)
    summary.update(model=str(model_path), data=data_summary(data_dir), convention=convention, targets="designated")
    return summary
