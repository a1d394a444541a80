"""Held-out evaluation of a CBP model over (query, target) vehicle pairs (the paper's Table I).

For every scene, queries are vehicles whose whole future is known (nearest the ego first, at most
``max_queries``), targets every vehicle with a valid future step; for each pair (q, t != q) the
target's conditional prediction given q's ground-truth future and its marginal prediction are
scored with wADE^6, minADE^6, minFDE^6 and miss rate (`cbp_prio.metrics`), as is a
constant-velocity baseline.

Controls: ``conditional_shuffled`` gives the same query agent another vehicle's true
motion (a model that reads the query's content gets worse, one that only reads which agent is the
query does not); ``by_pair_type`` splits the pairs into in-lane leader/follower, crossing paths and
other (`cbp_prio.model.pairs`); ``brake_test`` replaces an in-lane leader's future with a 4 m/s²
stop and measures how far its follower's predicted endpoint moves, next to the least shift that
keeps the follower behind the stopped leader. Scenes are read interleaved across network kinds
(`iter_stratified`), so ``--max-scenes`` takes a stratified subset.

Conventions (``convention``): ``paper`` scores as above; ``av2`` and ``womd`` add, per predictor,
the leaderboards' own definitions (`cbp_prio.metrics.av2_metrics`, `cbp_prio.metrics.womd_metrics`)
under ``"av2"`` / ``"womd"``. Real data whose futures end before the model's horizon (Argoverse 2:
6 s of 8 s) takes as queries the vehicles known over the data's whole horizon; their query
trajectories are extended past it at constant velocity (`metrics.extend_constant_velocity`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cbp_prio import metrics
from cbp_prio.config import TOP_MODES, AgentType
from cbp_prio.features import ENCODER_INPUTS, SceneFeatures, build_features, stack_features
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.model.network import CBPModel, GMMTensors
from cbp_prio.model.pairs import PAIR_TYPES, braking_plan, leader_matrix, pair_types, transplant_motion
from cbp_prio.scene import Scene
from cbp_prio.sources.shards import iter_stratified

METRIC_NAMES = ("wade6", "minade6", "minfde6", "miss")
CONVENTIONS = ("paper", "av2", "womd")
"""Metric conventions of ``cbp-prio evaluate --convention``."""


def convention_scores(
    convention: str,
    gmm: TrajectoryGMM,
    truth: np.ndarray,
    valid: np.ndarray,
    heading_now: np.ndarray,
    speed_now_mps: np.ndarray,
    dt_s: float,
) -> dict[str, np.ndarray]:
    """Per-row metrics of a leaderboard convention, keyed ``"<convention>/<metric>"`` (empty for ``paper``).

    Args:
        convention: one of `CONVENTIONS`.
        gmm: predictions, batch shape (M,).
        truth: (M, F, 2) ground truth; ``valid`` (M, F) its mask.
        valid: (M, F) validity of ``truth``.
        heading_now: (M,) current headings (start of the ground-truth heading estimate).
        speed_now_mps: (M,) current speeds (WOMD threshold scaling).
        dt_s: step length.

    Returns:
        Mapping of metric name to (M,) values.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"convention: expected one of {CONVENTIONS}, got {convention!r}")
    if convention == "paper":
        return {}
    if convention == "av2":
        found = metrics.av2_metrics(gmm, truth, valid, dt_s=dt_s)
    else:
        heading = metrics.heading_from_path(truth, valid, heading_now)
        found = metrics.womd_metrics(gmm, truth, valid, heading, speed_now_mps, dt_s=dt_s)
    return {f"{convention}/{k}": v for k, v in found.items()}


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
            ``marginal``, ``conditional``, ``conditional_shuffled`` (the query agent given another
            agent's true motion; NaN where the scene has no donor), ``constant_velocity``.
        scene: (M,) scene number of each pair.
        pair_type: (M,) index into `PAIR_TYPES` of each pair.
        query_surprise_m: (M,) the marginal wADE^6 of each pair's query agent on its own true future
            [m]: how far the query departs from what the model expects of it without a query (a
            query the scene already predicts has little to add).
        brake: per brake-test pair (leader query braking, follower target): ``predicted_shift_m``
            (B,) shift of the follower's predicted mean endpoint, ``required_shift_m`` (B,) the
            least shift that keeps the follower 5 m behind the leader's stop point.
    """

    values: dict[str, np.ndarray]
    scene: np.ndarray
    pair_type: np.ndarray
    query_surprise_m: np.ndarray
    brake: dict[str, np.ndarray]


def _score(gmm: TrajectoryGMM, truth: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    top = gmm.top_k(min(TOP_MODES, gmm.num_modes))
    return {
        "wade6": metrics.weighted_ade(top, truth, valid),
        "minade6": metrics.min_ade(top, truth, valid),
        "minfde6": metrics.min_fde(top, truth, valid),
        "miss": metrics.miss_rate(top, truth, valid),
    }


def mean_endpoint(gmm: TrajectoryGMM) -> np.ndarray:
    """(..., 2) mixture-mean final position of a GMM of batch shape (...)."""
    p = np.exp(gmm.logits - gmm.logits.max(-1, keepdims=True))
    p = p / p.sum(-1, keepdims=True)
    return np.asarray((p[..., None] * gmm.means[..., -1, :]).sum(-2))


def _arc_length_at(path: np.ndarray, point: np.ndarray) -> float:
    """Arc length along ``path`` (T, 2) of its vertex nearest ``point`` (2,)."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=-1))])
    return float(cum[int(np.argmin(np.linalg.norm(path - point, axis=-1)))])


@dataclass(frozen=True)
class BrakeTestConfig:
    """The brake test: an in-lane leader's future replaced by a constant-deceleration stop.

    Attributes:
        decel_mps2: the leader's deceleration [m/s²].
        max_gap_m: followers at most this far behind the leader (centre to centre) [m].
        min_leader_speed_mps: leaders at least this fast now [m/s].
        standstill_gap_m: a follower stops at least this far behind the leader's stop point [m].
    """

    decel_mps2: float = 4.0
    max_gap_m: float = 30.0
    min_leader_speed_mps: float = 3.0
    standstill_gap_m: float = 5.0


def score_pairs(
    model: CBPModel,
    scenes: Iterable[Scene],
    max_queries: int = 8,
    progress: bool = True,
    brake: BrakeTestConfig | None = None,
    convention: str = "paper",
) -> PairScores:
    """Score every (query, target) vehicle pair of the scenes, with the wrong-query control and the brake test.

    Per scene one batched query head call holds: the marginal query, each query vehicle with its
    true future, each query vehicle with a donor's motion (the next vehicle with a full future,
    cyclically: its displacements rotated to start at the query's pose), and each in-lane leader
    query braking to a stop along its true path (`pairs.braking_plan`).

    Args:
        model: the network (eval mode).
        scenes: scenes with ground-truth futures.
        max_queries: query agents per scene (nearest the ego first).
        progress: show a progress bar.
        brake: brake-test settings (default `BrakeTestConfig()`).
        convention: also score in this leaderboard convention (`convention_scores`).

    Returns:
        Per-pair scores.
    """
    from tqdm import tqdm

    bcfg = BrakeTestConfig() if brake is None else brake
    cfg = model.features
    out: dict[str, list[np.ndarray]] = {}
    scene_of: list[np.ndarray] = []
    type_of: list[np.ndarray] = []
    surprise_of: list[np.ndarray] = []
    shifts: dict[str, list[float]] = {"predicted_shift_m": [], "required_shift_m": []}
    for s_idx, scene in enumerate(tqdm(scenes, desc="evaluate", disable=not progress)):
        if scene.future_xy is None:
            continue
        f = build_features(scene, cfg)
        assert f.future_xy is not None and f.future_valid is not None
        vehicle = f.agent_type == AgentType.VEHICLE
        targets = np.flatnonzero(vehicle & f.future_valid.any(axis=1))
        horizon = min(scene.future_xy.shape[1], cfg.future_steps)  # AV2 data ends at 6 s
        full = np.flatnonzero(vehicle & f.future_valid[:, :horizon].all(axis=1))
        queries = full[:max_queries]
        if targets.size < 2 or queries.size == 0:
            continue
        fut = metrics.extend_constant_velocity(f.future_xy, horizon, cfg.dt_s)  # unchanged when horizon = F
        xy = f.agent_xy.astype(np.float64)
        heading = f.agent_heading.astype(np.float64)
        types = pair_types(xy, heading, fut, f.future_valid)
        leads = leader_matrix(xy, heading, fut, f.future_valid)
        nq = queries.size
        # wrong-query control: the next full-future vehicle's motion, moved to the query's pose
        shuffled = np.full((nq, cfg.future_steps, 2), np.nan)
        if full.size >= 2:
            pos = {int(a): i for i, a in enumerate(full)}
            for i, q in enumerate(queries):
                donor = int(full[(pos[int(q)] + 1) % full.size])
                shuffled[i] = transplant_motion(fut[donor], xy[donor], heading[donor], xy[q], heading[q])
        # brake test: leader queries with followers among the targets
        brake_rows: list[tuple[int, np.ndarray, np.ndarray]] = []  # (query, followers, braked plan)
        for q in queries:
            gap = np.linalg.norm(xy[targets] - xy[q], axis=-1)
            followers = targets[leads[targets, q] & (gap <= bcfg.max_gap_m) & f.future_valid[targets, -1]]
            if followers.size and f.agent_speed_mps[q] >= bcfg.min_leader_speed_mps:
                path = np.concatenate([xy[q][None], fut[q]])
                plan = braking_plan(path, float(f.agent_speed_mps[q]), bcfg.decel_mps2, cfg.dt_s)
                brake_rows.append((int(q), followers, plan))
        q_agents = np.concatenate([[-1], queries, queries, [r[0] for r in brake_rows]]).astype(np.int64)
        q_xy = np.concatenate(
            [
                np.zeros((1, cfg.future_steps, 2)),
                fut[queries],
                np.nan_to_num(shuffled),
                np.zeros((0, cfg.future_steps, 2)) if not brake_rows else np.stack([r[2] for r in brake_rows]),
            ]
        )
        gmm = predict_queries(model, f, q_agents, q_xy, targets)
        truth, valid = f.future_xy[targets], f.future_valid[targets]
        pair_q, pair_t = np.nonzero(queries[:, None] != targets[None, :])  # indices into queries, targets
        cond = gmm[1 : 1 + nq][pair_q, pair_t]
        shuf = gmm[1 + nq : 1 + 2 * nq][pair_q, pair_t]
        marg = gmm[0][pair_t]
        cv = metrics.constant_velocity_gmm(
            f.agent_xy[targets][pair_t].astype(np.float64),
            _velocity(f, cfg.velocity_scale_mps)[targets][pair_t],
            cfg.future_steps,
            cfg.dt_s,
        )
        no_donor = np.isnan(shuffled[pair_q, 0, 0])
        q_col = np.searchsorted(targets, queries)  # the queries are targets (full-future vehicles)
        q_surprise = _score(gmm[0][q_col], truth[q_col], valid[q_col])["wade6"]  # (nq,)
        for name, g in (
            ("conditional", cond),
            ("conditional_shuffled", shuf),
            ("marginal", marg),
            ("constant_velocity", cv),
        ):
            scored = _score(g, truth[pair_t], valid[pair_t]) | convention_scores(
                convention,
                g,
                truth[pair_t],
                valid[pair_t],
                heading[targets][pair_t],
                f.agent_speed_mps[targets][pair_t].astype(np.float64),
                cfg.dt_s,
            )
            for metric, v in scored.items():
                if name == "conditional_shuffled":
                    v = np.where(no_donor, np.nan, v)
                out.setdefault(f"{name}/{metric}", []).append(v)
        scene_of.append(np.full(pair_t.shape[0], s_idx))
        type_of.append(types[queries[pair_q], targets[pair_t]])
        surprise_of.append(q_surprise[pair_q])
        if brake_rows:
            ends = mean_endpoint(gmm)  # (Q, N, 2)
            col = {int(t): j for j, t in enumerate(targets)}
            qrow = {int(q): 1 + i for i, q in enumerate(queries)}
            for r, (q, followers, plan) in enumerate(brake_rows):
                path = np.concatenate([xy[q][None], fut[q]])
                stop_s = _arc_length_at(path, plan[-1])
                for t in followers:
                    j = col[int(t)]
                    moved = ends[1 + 2 * nq + r, j] - ends[qrow[q], j]
                    shifts["predicted_shift_m"].append(float(np.linalg.norm(moved)))
                    end_s = _arc_length_at(path, fut[t, -1])
                    shifts["required_shift_m"].append(max(0.0, end_s - (stop_s - bcfg.standstill_gap_m)))
    if not scene_of:
        raise ValueError("no scene with at least one query vehicle and another target vehicle")
    return PairScores(
        {k: np.concatenate(v) for k, v in out.items()},
        np.concatenate(scene_of),
        np.concatenate(type_of),
        np.concatenate(surprise_of),
        {k: np.asarray(v, np.float64) for k, v in shifts.items()},
    )


def _velocity(f: SceneFeatures, velocity_scale_mps: float) -> np.ndarray:
    return f.agent_history[:, -1, 2:4].astype(np.float64) * velocity_scale_mps


def _brake_summary(brake: dict[str, np.ndarray]) -> dict[str, float | int]:
    pred, req = brake["predicted_shift_m"], brake["required_shift_m"]
    if pred.size == 0:
        return {"pairs": 0}
    needs = req > 1.0
    return {
        "pairs": int(pred.size),
        "predicted_shift_m_median": float(np.median(pred)),
        "predicted_shift_m_mean": float(pred.mean()),
        "required_shift_m_median": float(np.median(req)),
        "required_shift_m_mean": float(req.mean()),
        "pairs_needing_shift": int(needs.sum()),
        "share_predicted_ge_half_required": float((pred[needs] >= 0.5 * req[needs]).mean())
        if needs.any()
        else math.nan,
        "predicted_over_required_median": float(np.median(pred[needs] / req[needs])) if needs.any() else math.nan,
    }


QUERY_SURPRISE_BINS_M = (1.0, 3.0)
"""Edges of the ``by_query_surprise`` bins of `summarise` (the query agent's own marginal wADE^6) [m]."""


def _bin_name(lo: float, hi: float) -> str:
    """``"<1m"``, ``"1-3m"``, ``">=3m"`` style names of a bin [lo, hi) in metres."""
    if not np.isfinite(lo):
        return f"<{hi:g}m"
    if not np.isfinite(hi):
        return f">={lo:g}m"
    return f"{lo:g}-{hi:g}m"


def _group_row(scores: PairScores, sel: np.ndarray) -> dict[str, float | int]:
    """Pair count, wADE^6 of every predictor and the conditional reduction over the pairs ``sel`` (M,) bool."""
    row: dict[str, float | int] = {"pairs": int(sel.sum())}
    for pred in ("marginal", "conditional", "conditional_shuffled", "constant_velocity"):
        row[f"{pred}_wade6"] = metrics.mean_and_se(scores.values[f"{pred}/wade6"][sel])[0]
    row["conditional_wade6_reduction"] = (
        1.0 - row["conditional_wade6"] / row["marginal_wade6"] if sel.any() else math.nan
    )
    return row


def summarise(scores: PairScores) -> dict[str, Any]:
    """The JSON of ``cbp-prio evaluate``: per predictor wade6, minade6, minfde6, miss_rate, SEs, pairs; controls.

    Args:
        scores: per-pair scores.

    Returns:
        ``{"marginal": {...}, "conditional": {...}, "conditional_shuffled": {...},
        "constant_velocity": {...}, "conditional_wade6_reduction": r,
        "conditional_shuffled_wade6_reduction": r, "wrong_query_gain_ratio": r,
        "by_pair_type": {type: {"pairs", "marginal_wade6", "conditional_wade6",
        "conditional_shuffled_wade6", "conditional_wade6_reduction"}},
        "by_query_surprise": {"bins_m": [1, 3], "all": {"<1m": row, "1-3m": row, ">=3m": row},
        "leader_follower+crossing": {...}} (rows as ``by_pair_type``'s, the pairs binned by the
        query agent's own marginal wADE^6), "brake_test": {...}, ...}``.
    """
    out: dict[str, Any] = {}
    for name in ("marginal", "conditional", "conditional_shuffled", "constant_velocity"):
        row: dict[str, float | int] = {}
        for metric in METRIC_NAMES:
            mean, se = metrics.mean_and_se(scores.values[f"{name}/{metric}"])
            key = "miss_rate" if metric == "miss" else metric
            row[key] = float(mean)
            row[f"{key}_se"] = float(se)
        row["pairs"] = int(np.isfinite(scores.values[f"{name}/wade6"]).sum())
        out[name] = row
        for conv in CONVENTIONS[1:]:
            prefix = f"{name}/{conv}/"
            found = {k.removeprefix(prefix): v for k, v in scores.values.items() if k.startswith(prefix)}
            if found:
                out[name][conv] = {
                    **{k: metrics.mean_and_se(v)[0] for k, v in found.items()},
                    **{f"{k}_se": metrics.mean_and_se(v)[1] for k, v in found.items()},
                    **{f"{k}_rows": int(np.isfinite(v).sum()) for k, v in found.items()},
                }
    out["conditional_wade6_reduction"] = 1.0 - out["conditional"]["wade6"] / out["marginal"]["wade6"]
    # the control compared on the same pairs (those with a donor)
    has = np.isfinite(scores.values["conditional_shuffled/wade6"])
    m_has = float(np.nanmean(scores.values["marginal/wade6"][has])) if has.any() else math.nan
    true_gain = m_has - float(np.nanmean(scores.values["conditional/wade6"][has])) if has.any() else math.nan
    wrong_gain = m_has - float(np.nanmean(scores.values["conditional_shuffled/wade6"][has])) if has.any() else math.nan
    out["conditional_shuffled_wade6_reduction"] = wrong_gain / m_has if has.any() else math.nan
    out["wrong_query_gain_ratio"] = wrong_gain / true_gain if has.any() and true_gain != 0 else math.nan
    out["minade6_reduction_vs_cv"] = 1.0 - out["conditional"]["minade6"] / out["constant_velocity"]["minade6"]
    groups = {name: scores.pair_type == i for i, name in enumerate(PAIR_TYPES)}
    groups["leader_follower+crossing"] = scores.pair_type <= 1
    out["by_pair_type"] = {name: _group_row(scores, sel) for name, sel in groups.items()}
    edges = np.concatenate([[-np.inf], QUERY_SURPRISE_BINS_M, [np.inf]])
    bins = {
        _bin_name(lo, hi): (scores.query_surprise_m >= lo) & (scores.query_surprise_m < hi)
        for lo, hi in zip(edges[:-1], edges[1:], strict=True)
    }
    out["by_query_surprise"] = {
        "bins_m": [float(b) for b in QUERY_SURPRISE_BINS_M],
        "all": {name: _group_row(scores, sel) for name, sel in bins.items()},
        "leader_follower+crossing": {
            name: _group_row(scores, sel & groups["leader_follower+crossing"]) for name, sel in bins.items()
        },
    }
    out["brake_test"] = _brake_summary(scores.brake)
    out["scenes"] = int(np.unique(scores.scene).size)
    return out


def interventional_scores(
    model: CBPModel, cf_dir: str | os.PathLike[str], max_scenes: int | None = None, reacts_m: float = 1.0
) -> dict[str, Any]:
    """Predictions under the ego's executed counterfactual plans against SUMO's reacting drivers.

    Per scene of a counterfactual folder (`cbp_prio.sources.sumo.counterfactual`) and per ego-plan
    branch: the query head is run with the ego's factual future and with its executed plan; for
    every other vehicle with a valid final step in both, the predicted shift (mixture-mean endpoint
    under the plan minus under the factual future) is compared with the simulated shift; pairs whose
    simulated shift exceeds ``reacts_m`` are the reacting ones.

    Args:
        model: the network (eval mode).
        cf_dir: a counterfactual folder (held out).
        max_scenes: only the first scenes.
        reacts_m: simulated endpoint shift above which an agent reacts [m].

    Returns:
        ``{"branches", "reacting_pairs", "endpoint_shift_ratio"`` (median predicted / simulated shift
        over reacting pairs), ``"predicted_shift_m_median"``, ``"simulated_shift_m_median"``,
        ``"wade6_marginal"``, ``"wade6_conditional_plan"``, ``"wade6_conditional_factual"`` (wADE^6 on
        the reacting pairs against their counterfactual futures), ``"conditional_plan_reduction"``,
        ``"non_reacting_shift_m_median"``}.
    """
    from itertools import islice

    from cbp_prio.sources.sumo.counterfactual import EGO_PLANS, iter_counterfactuals, record_branches

    cfg = model.features
    pred_shift: list[np.ndarray] = []
    sim_shift: list[np.ndarray] = []
    scores: dict[str, list[np.ndarray]] = {"marginal": [], "plan": [], "factual": []}
    n_branches = 0
    pairs = iter_counterfactuals(cf_dir)
    for scene, record in pairs if max_scenes is None else islice(pairs, max_scenes):
        branches = [b for b in record_branches(record) if b.kind in EGO_PLANS]
        if scene.future_xy is None or not branches:
            continue
        f = build_features(scene, cfg)
        assert f.future_xy is not None and f.future_valid is not None
        if not f.future_valid[0].all():
            continue
        keep = f.agent_index  # feature agent a is scene agent keep[a]
        vehicle = f.agent_type == AgentType.VEHICLE
        vehicle[0] = False
        plans, truths, valids = [], [], []
        for br in branches:
            if not br.query_future_valid.all():
                continue
            plans.append(f.frame.to_ego(br.query_future_xy))
            truths.append(f.frame.to_ego(br.future_xy[keep]))
            valids.append(br.future_valid[keep])
        if not plans:
            continue
        ok = vehicle & f.future_valid[:, -1] & np.all([v[:, -1] for v in valids], axis=0)
        targets = np.flatnonzero(ok)
        if targets.size == 0:
            continue
        q_agents = np.array([-1, 0] + [0] * len(plans), np.int64)
        q_xy = np.concatenate([np.zeros((1, cfg.future_steps, 2)), f.future_xy[:1], np.stack(plans)])
        gmm = predict_queries(model, f, q_agents, q_xy, targets)
        ends = mean_endpoint(gmm)  # (Q, N, 2)
        for i in range(len(plans)):
            n_branches += 1
            truth, valid = truths[i][targets], valids[i][targets]
            pred_shift.append(np.linalg.norm(ends[2 + i] - ends[1], axis=-1))
            sim_shift.append(np.linalg.norm(truth[:, -1] - f.future_xy[targets, -1], axis=-1))
            for name, row in (("marginal", 0), ("factual", 1), ("plan", 2 + i)):
                scores[name].append(_score(gmm[row], truth, valid)["wade6"])
    if not pred_shift:
        raise ValueError(f"{cf_dir}: no scene with an ego plan and another vehicle")
    pred, sim = np.concatenate(pred_shift), np.concatenate(sim_shift)
    react = sim > reacts_m
    wade = {k: np.concatenate(v)[react] for k, v in scores.items()}
    out: dict[str, Any] = {"branches": n_branches, "pairs": int(pred.size), "reacting_pairs": int(react.sum())}
    if react.any():
        m, c, fa = (float(np.nanmean(wade[k])) for k in ("marginal", "plan", "factual"))
        out.update(
            {
                "endpoint_shift_ratio": float(np.median(pred[react]) / np.median(sim[react])),
                "predicted_shift_m_median": float(np.median(pred[react])),
                "simulated_shift_m_median": float(np.median(sim[react])),
                "wade6_marginal": m,
                "wade6_conditional_plan": c,
                "wade6_conditional_factual": fa,
                "conditional_plan_reduction": 1.0 - c / m,
            }
        )
    if (~react).any():
        out["non_reacting_shift_m_median"] = float(np.median(pred[~react]))
    return out


def evaluate(
    model_path: str | os.PathLike[str],
    data_dir: str | os.PathLike[str],
    max_scenes: int | None = None,
    max_queries: int = 8,
    progress: bool = True,
    convention: str = "paper",
    counterfactuals: str | os.PathLike[str] | None = None,
    max_counterfactual_scenes: int | None = None,
) -> dict[str, Any]:
    """Evaluate a trained model on a held-out data folder.

    Args:
        model_path: ``model.pt`` or a folder holding it.
        data_dir: generated scenes never used in training.
        max_scenes: evaluate only the first scenes.
        max_queries: query agents per scene.
        progress: show a progress bar.
        convention: also score in this leaderboard convention (``paper``, ``av2``, ``womd``).
        counterfactuals: a held-out counterfactual folder: adds ``"interventional"``
            (`interventional_scores`).
        max_counterfactual_scenes: only its first scenes.

    Returns:
        The summary of `summarise`, plus ``model``, ``data`` and ``convention`` (and ``interventional``).
    """
    from itertools import islice

    from cbp_prio.model.checkpoint import data_summary, load_model

    model, _, _ = load_model(model_path)
    scenes: Iterator[Scene] = iter_stratified(data_dir)
    if max_scenes is not None:
        scenes = islice(scenes, max_scenes)
    if convention not in CONVENTIONS:
        raise ValueError(f"convention: expected one of {CONVENTIONS}, got {convention!r}")
    scores = score_pairs(model, scenes, max_queries=max_queries, progress=progress, convention=convention)
    summary = summarise(scores)
    summary["convention"] = convention
    summary["model"] = str(model_path)
    summary["data"] = data_summary(data_dir)
    if counterfactuals is not None:
        summary["interventional"] = interventional_scores(model, counterfactuals, max_counterfactual_scenes)
        summary["interventional"]["data"] = str(counterfactuals)
    return summary
