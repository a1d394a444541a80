"""Held-out evaluation of a CBP model over (query, target) vehicle pairs (the paper's Table I).

For every scene, queries are vehicles whose whole future is known (nearest the ego first, at most
``max_queries``), targets every vehicle with a valid future step; for each pair (q, t != q) the
target's conditional prediction given q's ground-truth future and its marginal prediction are
scored with wADE^6, minADE^6, minFDE^6 and miss rate (`cbp_prio.metrics`), as is a
constant-velocity baseline.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cbp_prio import metrics
from cbp_prio.config import TOP_MODES, AgentType
from cbp_prio.features import ENCODER_INPUTS, SceneFeatures, build_features, stack_features
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.model.network import CBPModel, GMMTensors
from cbp_prio.scene import Scene

METRIC_NAMES = ("wade6", "minade6", "minfde6", "miss")


def gmm_to_numpy(g: GMMTensors, batch: int = 0) -> TrajectoryGMM:
    """One batch element of raw GMM tensors as a `TrajectoryGMM` of batch shape (Q, N)."""
    return TrajectoryGMM(
        logits=g.logits[batch].detach().double().numpy(),
        means=g.means[batch].detach().double().numpy(),
        log_sigmas=g.log_sigmas[batch].detach().double().numpy(),
        rho=g.rho[batch].detach().double().numpy(),
    )


def predict_queries(
    model: CBPModel, feats: SceneFeatures, query_agents: np.ndarray, query_xy: np.ndarray, predict: np.ndarray
) -> TrajectoryGMM:
    """Torch predictions for one scene (ego frame).

    Args:
        model: the network.
        feats: scene features.
        query_agents: (Q,) agent indices, -1 for marginal.
        query_xy: (Q, F, 2) query trajectories (ego frame).
        predict: (N,) agent indices to predict.

    Returns:
        GMM of batch shape (Q, N).
    """
    x = stack_features([feats])
    t = {k: torch.from_numpy(v) for k, v in x.items()}
    with torch.no_grad():
        emb = model.encode(*(t[k] for k in ENCODER_INPUTS))
        refined, _ = model.query_head(
            emb,
            t["agent_xy"],
            t["agent_heading"],
            t["agent_speed"],
            torch.from_numpy(query_xy[None].astype(np.float32)),
            torch.from_numpy(query_agents[None].astype(np.int64)),
            torch.from_numpy(predict[None].astype(np.int64)),
            torch.ones(1, predict.shape[0]),
            with_first=False,
        )
    return gmm_to_numpy(refined)


@dataclass(frozen=True)
class PairScores:
    """Per-(query, target) metrics of one evaluation.

    Attributes:
        values: mapping ``"<predictor>/<metric>"`` → (M,) per-pair values, predictor in
            ``marginal``, ``conditional``, ``constant_velocity``.
        scene: (M,) scene number of each pair.
    """

    values: dict[str, np.ndarray]
    scene: np.ndarray


def _score(gmm: TrajectoryGMM, truth: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    top = gmm.top_k(min(TOP_MODES, gmm.num_modes))
    return {
        "wade6": metrics.weighted_ade(top, truth, valid),
        "minade6": metrics.min_ade(top, truth, valid),
        "minfde6": metrics.min_fde(top, truth, valid),
        "miss": metrics.miss_rate(top, truth, valid),
    }


def score_pairs(model: CBPModel, scenes: Iterable[Scene], max_queries: int = 8, progress: bool = True) -> PairScores:
    """Score every (query, target) vehicle pair of the scenes.

    Args:
        model: the network (eval mode).
        scenes: scenes with ground-truth futures.
        max_queries: query agents per scene (nearest the ego first).
        progress: show a progress bar.

    Returns:
        Per-pair scores.
    """
    from tqdm import tqdm

    cfg = model.features
    out: dict[str, list[np.ndarray]] = {}
    scene_of: list[np.ndarray] = []
    for s_idx, scene in enumerate(tqdm(scenes, desc="evaluate", disable=not progress)):
        if scene.future_xy is None:
            continue
        f = build_features(scene, cfg)
        assert f.future_xy is not None and f.future_valid is not None
        vehicle = f.agent_type == AgentType.VEHICLE
        targets = np.flatnonzero(vehicle & f.future_valid.any(axis=1))
        queries = np.flatnonzero(vehicle & f.future_valid.all(axis=1))[:max_queries]
        if targets.size < 2 or queries.size == 0:
            continue
        q_agents = np.concatenate([[-1], queries])
        q_xy = np.concatenate([np.zeros((1, cfg.future_steps, 2)), f.future_xy[queries]])
        gmm = predict_queries(model, f, q_agents, q_xy, targets)
        truth, valid = f.future_xy[targets], f.future_valid[targets]
        pair_q, pair_t = np.nonzero(queries[:, None] != targets[None, :])  # indices into queries, targets
        cond = gmm[1:][pair_q, pair_t]
        marg = gmm[0][pair_t]
        cv = metrics.constant_velocity_gmm(
            f.agent_xy[targets][pair_t].astype(np.float64),
            _velocity(f, cfg.velocity_scale_mps)[targets][pair_t],
            cfg.future_steps,
            cfg.dt_s,
        )
        for name, g in (("conditional", cond), ("marginal", marg), ("constant_velocity", cv)):
            for metric, v in _score(g, truth[pair_t], valid[pair_t]).items():
                out.setdefault(f"{name}/{metric}", []).append(v)
        scene_of.append(np.full(pair_t.shape[0], s_idx))
    if not scene_of:
        raise ValueError("no scene with at least one query vehicle and another target vehicle")
    return PairScores({k: np.concatenate(v) for k, v in out.items()}, np.concatenate(scene_of))


def _velocity(f: SceneFeatures, velocity_scale_mps: float) -> np.ndarray:
    return f.agent_history[:, -1, 2:4].astype(np.float64) * velocity_scale_mps


def summarise(scores: PairScores) -> dict[str, Any]:
    """The JSON of ``cbp-prio evaluate``: per predictor wade6, minade6, minfde6, miss_rate, SEs, pairs.

    Args:
        scores: per-pair scores.

    Returns:
        ``{"marginal": {...}, "conditional": {...}, "constant_velocity": {...}, "conditional_vs_marginal_wade6": r}``.
    """
    out: dict[str, Any] = {}
    for name in ("marginal", "conditional", "constant_velocity"):
        row: dict[str, float | int] = {}
        for metric in METRIC_NAMES:
            mean, se = metrics.mean_and_se(scores.values[f"{name}/{metric}"])
            key = "miss_rate" if metric == "miss" else metric
            row[key] = float(mean)
            row[f"{key}_se"] = float(se)
        row["pairs"] = int(np.isfinite(scores.values[f"{name}/wade6"]).sum())
        out[name] = row
    out["conditional_wade6_reduction"] = 1.0 - out["conditional"]["wade6"] / out["marginal"]["wade6"]
    out["minade6_reduction_vs_cv"] = 1.0 - out["conditional"]["minade6"] / out["constant_velocity"]["minade6"]
    out["scenes"] = int(np.unique(scores.scene).size)
    return out


def evaluate(
    model_path: str | os.PathLike[str],
    data_dir: str | os.PathLike[str],
    max_scenes: int | None = None,
    max_queries: int = 8,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate a trained model on a held-out data folder.

    Args:
        model_path: ``model.pt`` or a folder holding it.
        data_dir: generated scenes never used in training.
        max_scenes: evaluate only the first scenes.
        max_queries: query agents per scene.
        progress: show a progress bar.

    Returns:
        The summary of `summarise`, plus ``model`` and ``data``.
    """
    from itertools import islice

    from cbp_prio.model.train import data_summary, load_model
    from cbp_prio.sources.shards import iter_scenes

    model, _, _ = load_model(model_path)
    scenes = iter_scenes(data_dir)
    if max_scenes is not None:
        scenes = islice(scenes, max_scenes)
    summary = summarise(score_pairs(model, scenes, max_queries=max_queries, progress=progress))
    summary["model"] = str(model_path)
    summary["data"] = data_summary(data_dir)
    return summary
