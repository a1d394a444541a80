"""``causal-bench``: score the model's interactivity against counterfactual ground truth (onnxruntime only).

Inputs: a counterfactual folder (`cbp_prio.sources.sumo.counterfactual`) and a models folder. Per
scene, with the labels of `cbp_prio.causal.labels` on the *labelled pairs* (ego, j) (the agents with a
removal branch, that the model keeps):

- ``ranking`` (and ``ranking_by_network_kind``, the same per network kind): each strategy orders
  the labelled agents: ``default`` (what ``select(scene, budget)`` ranks by without options),
  ``combined``, ``fast``, ``mi``, ``reacts``, ``affects``, ``affects_plan``, ``distance``, ``hybrid`` (the
  orders of `cbp_prio.select` with a budget covering every agent) and ``influence`` (the KL of
  `cbp_prio.influence` of each agent, averaged over the scene's simulated ego plans, ties broken by
  distance). Against each label (``reacts_to_ego``, ``affects_ego``, ``either``): AUROC and average
  precision per scene (scenes with both classes / with a positive), precision@N and recall@N for
  N in 1, 2, 4, 8 per scene (recall over scenes with a positive), each averaged over scenes with
  its standard error.
- ``interventional``: for every (ego plan, agent) where the plan moved the agent by more than the
  reacts threshold: wADE^6 and minADE^6 against the agent's *counterfactual* future of (a) the
  marginal, (b) the prediction conditioned on the ego plan as simulated, (c) the prediction
  conditioned on the *factual* ego future (a wrong-query control); and the endpoint shift: predicted
  = distance between the mixture means of (b) and (c) at the last step valid in both futures,
  simulated = distance between the counterfactual and factual positions at that step;
  ``endpoint_shift_ratio`` = mean predicted / mean simulated. Also per intervention kind.
- ``interventional_agent_plans`` (`agent_plan_accuracy`; only with a folder made with ``--agent-plans``): the
  other direction: for every branch in which an agent j follows a plan that moved the ego, the ego's
  wADE^6 / minADE^6 against its counterfactual future of its marginal, of its prediction given j's plan
  as simulated and given j's factual future, with the endpoint shifts.
- ``non_causal_invariance`` (the CausalAgents test): the labelled agents that neither react nor
  affect (non-causal) are removed from the scene; the ego and the reacting agents are predicted
  again (marginals) and the mean absolute change of their minADE^6 against the factual future is
  reported (``remove_non_causal_m``), against removing the same number of causal agents (chosen at
  random among the causal ones; ``remove_causal_m``; the evaluated agents then exclude those removed)
  and against removing that same (matched) number of non-causal agents (``remove_non_causal_matched_m``).
- ``mi_nats_by_label``: the MI score of ``select`` (nats) of the labelled agents, median and quartiles
  per causal label and for ``neither`` (an agent no ego plan moves and whose removal does not move the
  ego: its MI should be near 0); ``mi_nats_by_label_query_mixture`` the same for the ``mi_mixture``
  score (the conditionals compared with their average over the ego's modes instead of the marginal
  head: `cbp_prio.interactivity.query_mixture`). ``mi_mixture`` is also ranked like the others.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio import metrics
from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from cbp_prio.causal.labels import LabelThresholds, SceneLabels, iter_labels, label_stats
from cbp_prio.config import TOP_MODES
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.runtime import EncodedScene, Predictor
from cbp_prio.scene import Scene
from cbp_prio.selection import SelectionConfig, available_strategies, default_strategy, influence, select
from cbp_prio.sources.sumo.counterfactual import (
    AGENT_PLANS,
    EGO_PLANS,
    CounterfactualRecord,
    Intervention,
    index_has_agent_plans,
    iter_counterfactuals,
)

STRATEGIES: Final = ("default", "combined", "fast", "mi", "mi_mixture", "reacts", "affects", "affects_plan",
                     "distance", "hybrid", "influence")
"""Strategies ranked; ``default`` is whatever ``select(scene, budget)`` ranks by without options (``combined``
with a models folder that has a combiner: then both entries hold the same ranking), ``combined`` is absent
without a combiner, ``fast`` without a fast scorer."""
LABELS: Final = ("reacts_to_ego", "affects_ego", "either")
ORACLE: Final = "oracle_either"
"""`oracle_either_order`: reported under ``label_stats.oracle_either`` (overall and by network kind), not ranked."""
# The budget at which strategies are compared with the default's ranking (scenes with more agents only).
OVERLAP_K: Final = 8
AT_N: Final = (1, 2, 4, 8)


def auroc(scores: NDArrayFloat, positive: NDArrayBool) -> float:
    """Area under the ROC curve (Mann-Whitney, ties counted half).

    Args:
        scores: (n,) higher = more likely positive.
        positive: (n,) labels.

    Returns:
        AUROC; NaN unless both classes occur.
    """
    s, y = np.asarray(scores, dtype=np.float64), np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    order = np.argsort(s, kind="stable")
    ranks = np.empty(s.shape[0])
    sorted_s = s[order]
    i = 0
    while i < s.shape[0]:  # average ranks over ties
        j = i
        while j + 1 < s.shape[0] and sorted_s[j + 1] == sorted_s[i]:
            j += 1
        ranks[order[i : j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def average_precision(order: NDArrayInt, positive: NDArrayBool) -> float:
    """Average precision of a ranking.

    Args:
        order: (n,) item indices, best first.
        positive: (n,) labels of the items.

    Returns:
        Mean over the positives of the precision at their rank; NaN without positives.
    """
    hits = np.asarray(positive, dtype=bool)[order]
    if not hits.any():
        return math.nan
    prec = np.cumsum(hits) / np.arange(1, hits.shape[0] + 1)
    return float(prec[hits].mean())


def _ranks_to_scores(order: NDArrayInt) -> NDArrayFloat:
    """Best first order -> scores in (0, 1] (1 = best), comparable across scenes."""
    n = order.shape[0]
    s = np.empty(n)
    s[order] = 1.0 - np.arange(n) / max(n, 1)
    return s


@dataclass
class _Acc:
    """Per-scene metric values and pooled ROC points, accumulated over scenes."""

    auroc: list[float] = field(default_factory=list)
    ap: list[float] = field(default_factory=list)
    p_at: dict[int, list[float]] = field(default_factory=lambda: {n: [] for n in AT_N})
    r_at: dict[int, list[float]] = field(default_factory=lambda: {n: [] for n in AT_N})
    pooled_scores: list[float] = field(default_factory=list)
    pooled_labels: list[bool] = field(default_factory=list)

    def add(self, order: NDArrayInt, positive: NDArrayBool) -> None:
        scores = _ranks_to_scores(order)
        self.auroc.append(auroc(scores, positive))
        self.ap.append(average_precision(order, positive))
        n_pos = int(positive.sum())
        for n in AT_N:
            top = positive[order[:n]]
            self.p_at[n].append(float(top.mean()) if top.size else math.nan)
            self.r_at[n].append(float(top.sum() / n_pos) if n_pos else math.nan)
        self.pooled_scores += scores.tolist()
        self.pooled_labels += positive.tolist()

    def summary(self) -> dict[str, Any]:
        def ms(v: list[float]) -> tuple[float, float]:
            return metrics.mean_and_se(np.asarray(v, dtype=np.float64))

        out: dict[str, Any] = {}
        out["auroc"], out["auroc_se"] = ms(self.auroc)
        out["average_precision"], out["average_precision_se"] = ms(self.ap)
        for key, src in (("precision_at", self.p_at), ("recall_at", self.r_at)):
            out[key] = {str(n): ms(src[n])[0] for n in AT_N}
            out[key + "_se"] = {str(n): ms(src[n])[1] for n in AT_N}
        out["scenes_auroc"] = int(np.isfinite(self.auroc).sum())
        out["pooled_auroc"] = auroc(np.asarray(self.pooled_scores), np.asarray(self.pooled_labels, dtype=bool))
        return out


@dataclass
class _Pair:
    kind: str
    wade: tuple[float, float, float]  # marginal, conditional intervened, conditional factual
    minade: tuple[float, float, float]
    predicted_shift_m: float
    simulated_shift_m: float

    @classmethod
    def scored(cls, kind: int, predictions: Sequence[TrajectoryGMM], truth: NDArrayFloat, valid: NDArrayBool,
               predicted_shift_m: float, simulated_shift_m: float) -> _Pair:
        """A pair whose three predictions (marginal, given the intervened query, given the factual one; each
        a single mixture) are scored against the counterfactual ``truth`` (F, 2) at its ``valid`` (F,) steps."""
        return cls(
            kind=Intervention(int(kind)).name.lower(),
            wade=tuple(float(metrics.weighted_ade(g, truth, valid, TOP_MODES)) for g in predictions),  # type: ignore[arg-type]
            minade=tuple(float(metrics.min_ade(g, truth, valid, TOP_MODES)) for g in predictions),  # type: ignore[arg-type]
            predicted_shift_m=predicted_shift_m,
            simulated_shift_m=simulated_shift_m,
        )


def _plan_xy(record: CounterfactualRecord, b: int, dt_s: float, agent: int = 0) -> NDArrayFloat:
    """(F, 2) an agent's future in branch b (default the ego), continued at constant velocity after it ends."""
    return _full_future(record.future_xy[b, agent], record.future_valid[b, agent], dt_s)


def _full_future(xy: NDArrayFloat, valid: NDArrayBool, dt_s: float) -> NDArrayFloat:
    """(F, 2) a future valid up to its first invalid step, continued at constant velocity from there."""
    n = int(np.argmin(valid)) if not valid.all() else valid.shape[0]
    return metrics.extend_constant_velocity(xy.astype(np.float64), max(n, 1), dt_s)


def _mean_xy(gmm: TrajectoryGMM) -> NDArrayFloat:
    """(..., F, 2) mixture mean."""
    return np.einsum("...k,...kfd->...fd", gmm.mode_probs().astype(np.float64), gmm.means.astype(np.float64))


def _strategy_orders(
    scene: Scene, lab_idx: NDArrayInt, predictor: Predictor, record: CounterfactualRecord, labels: SceneLabels,
    seed: int,
) -> tuple[dict[str, NDArrayInt], dict[str, NDArrayFloat], dict[str, NDArrayInt]]:
    """Order (best first) of the labelled agents (positions into ``lab_idx``) per strategy, their MI [nats]
    per reference (``"mi"``: the model's marginal head, ``"mi_mixture"``: the query mixture), and each
    ``select`` strategy's full ranking of the scene's agents (ids, best first; labelled or not).

    ``mi`` and ``mi_mixture`` are ``select``'s ``mi`` with ``SelectionConfig(mi_reference="marginal")`` and
    ``"query_mixture"`` over the whole horizon (``kl_stride=1``: the MI values are the full-horizon MI that
    the 0.1-nat floor for agents that neither react nor matter is about; the deployed stride ranks within
    0.004 AUROC of it, docs/interactivity.md), all other knobs the default's; ``distance`` and ``hybrid`` run
    the default config. The MI is NaN for a labelled agent that ``select`` did not score (beyond the model's
    agent cap).
    """
    ids = scene.ids[lab_idx]
    orders: dict[str, NDArrayInt] = {}
    mi: dict[str, NDArrayFloat] = {}
    rankings: dict[str, NDArrayInt] = {}
    default = SelectionConfig()
    paper = replace(default, mi_reference="marginal", kl_stride=1)
    mixture = replace(default, mi_reference="query_mixture", kl_stride=1)
    runs: list[tuple[str, str, SelectionConfig]] = [
        ("mi", "mi", paper), ("mi_mixture", "mi", mixture), ("reacts", "reacts", default),
        ("affects", "affects", default), ("affects_plan", "affects_plan", default), ("distance", "distance", default),
        ("hybrid", "hybrid", default)]
    runs += [(s, s, default) for s in ("combined", "fast") if s in available_strategies(predictor)]
    default_name = default_strategy(predictor)
    if default_name not in ("combined", "fast"):  # the named mi runs use other configs than the default
        runs.insert(0, ("default", default_name, default))
    for name, strategy, config in runs:
        sel = select(scene, scene.num_agents, strategy=strategy, predictor=predictor, seed=seed, config=config)
        rankings[name] = np.asarray(sel.selected_ids, dtype=np.int64)
        pos = {int(i): k for k, i in enumerate(sel.selected_ids)}
        rank = np.asarray([pos.get(int(i), len(pos)) for i in ids], dtype=np.float64)
        orders[name] = np.lexsort((labels.distance_m[lab_idx], rank)).astype(np.int64)
        if name.startswith("mi"):
            scores: Mapping[int, float] = sel.scores
            mi[name] = np.asarray([scores.get(int(i), np.nan) for i in ids], dtype=np.float64)
    if "default" not in orders:
        orders["default"], rankings["default"] = orders[default_name], rankings[default_name]
    plans = np.flatnonzero(np.isin(record.kind, [int(k) for k in EGO_PLANS]))
    xy = np.stack([_plan_xy(record, int(b), scene.dt_s) for b in plans])
    kl, kl_ids = influence(scene, xy, predictor, agent_ids=ids, seed=seed)
    score = dict(zip(kl_ids.tolist(), kl.mean(axis=0).tolist(), strict=True))
    s = np.asarray([score[int(i)] for i in ids])
    orders["influence"] = np.lexsort((labels.distance_m[lab_idx], -s)).astype(np.int64)
    return orders, mi, rankings


def oracle_either_order(labels: SceneLabels, lab_idx: NDArrayInt) -> NDArrayInt:
    """The order (best first) a perfect "either" ranking gives the labelled agents: agents that react to and
    affect the ego, then those that do one of them, then the rest; ties by distance.

    Its per-label AUROC and precision@N are the best a single ranking that is perfect on "either" reaches on
    "reacts" and "affects" (the agents that react and those that affect are mostly different ones) and the
    best precision@N any ranking reaches where a scene has fewer than N positives.
    """
    both = labels.reacts_to_ego[lab_idx] & labels.affects_ego[lab_idx]
    key = 2.0 * labels.either[lab_idx] + both
    return np.lexsort((labels.distance_m[lab_idx], -key)).astype(np.int64)


def _overlap_summary(overlaps: dict[str, list[float]], k: int) -> dict[str, dict[str, float | int]]:
    """Per strategy: mean ± s.e. over scenes of its top-k overlap with the exact scorer's ranking."""
    out: dict[str, dict[str, float | int]] = {}
    for s, v in overlaps.items():
        mean, se = metrics.mean_and_se(np.asarray(v, dtype=np.float64))
        out[s] = {"k": k, "mean": float(mean), "se": float(se), "scenes": len(v)}
    return out


def _mi_by_label(mi: list[float], label_rows: list[tuple[bool, bool]]) -> dict[str, dict[str, float | int]]:
    """Median and quartiles of the MI [nats] of the labelled agents, split by their causal label.

    ``neither`` (no ego plan moves the agent and removing it does not move the ego) is where MI should be
    near 0 (the bar: median below 0.1 nats).
    """
    v = np.asarray(mi, dtype=np.float64)
    rows = np.asarray(label_rows, dtype=bool).reshape(-1, 2)
    groups = {
        "neither": ~rows[:, 0] & ~rows[:, 1],
        "reacts_to_ego": rows[:, 0],
        "affects_ego": rows[:, 1],
        "either": rows[:, 0] | rows[:, 1],
    }
    out: dict[str, dict[str, float | int]] = {}
    for name, m in groups.items():
        x = v[m & np.isfinite(v)]
        q = np.percentile(x, [25, 50, 75]) if x.size else np.full(3, np.nan)
        out[name] = {"pairs": int(x.size), "median": float(q[1]), "p25": float(q[0]), "p75": float(q[2])}
    return out


def _interventional(scene: Scene, enc: EncodedScene, predictor: Predictor, record: CounterfactualRecord,
                    labels: SceneLabels, thresholds: LabelThresholds) -> list[_Pair]:
    assert scene.future_xy is not None and scene.future_valid is not None
    reacting = np.flatnonzero(labels.reacts_to_ego & np.isin(scene.ids, enc.ids))
    plans = np.flatnonzero(np.isin(record.kind, [int(k) for k in EGO_PLANS]))
    if reacting.size == 0 or plans.size == 0:
        return []
    fact_ego = metrics.extend_constant_velocity(scene.future_xy[scene.ego_index].astype(np.float64),
                                                scene.future_xy.shape[1], scene.dt_s)
    queries = np.stack([fact_ego] + [_plan_xy(record, int(b), scene.dt_s) for b in plans])
    index = enc.indices_of(scene.ids[reacting])
    out = predictor.conditional_and_marginal(enc, 0, enc.frame.to_ego(queries), index)
    cond = Predictor.to_world(enc, out.conditional)  # (1 + P, N)
    marg = Predictor.to_world(enc, out.marginal)  # (N,)
    cond_mean = _mean_xy(cond)  # (1 + P, N, F, 2)
    pairs = []
    for p, b in enumerate(plans):
        moved = np.nan_to_num(labels.plan_displacement_m[p, reacting], nan=0.0) > thresholds.reacts_m
        for n in np.flatnonzero(moved):
            j = int(reacting[n])
            truth, valid = record.future_xy[b, j].astype(np.float64), record.future_valid[b, j]
            both = valid & scene.future_valid[j]
            if not both.any():
                continue
            t = int(np.flatnonzero(both)[-1])
            pairs.append(_Pair.scored(
                record.kind[b], [marg[n], cond[1 + p, n], cond[0, n]], truth, valid,
                predicted_shift_m=float(np.linalg.norm(cond_mean[1 + p, n, t] - cond_mean[0, n, t])),
                simulated_shift_m=float(np.linalg.norm(truth[t] - scene.future_xy[j, t])),
            ))
    return pairs


def _agent_plan_pairs(scene: Scene, enc: EncodedScene, predictor: Predictor, record: CounterfactualRecord,
                      thresholds: LabelThresholds) -> list[_Pair]:
    """The ego's accuracy given an agent's executed plan, for each agent-plan branch that moved the ego.

    A branch counts where agent j (kept by the model) follows a plan and the ego's counterfactual
    future moves by more than ``thresholds.affects_m`` from its factual one at some step valid in both.
    Roles as in `_interventional`, with j the query agent and the ego the predicted one.
    """
    assert scene.future_xy is not None and scene.future_valid is not None
    ego = scene.ego_index
    branches: dict[int, list[int]] = {}
    for branch in np.flatnonzero(np.isin(record.kind, [int(k) for k in AGENT_PLANS])).tolist():
        j = int(record.agent[branch])
        both = record.future_valid[branch, ego] & scene.future_valid[ego]
        if not both.any() or not np.isin(scene.ids[j], enc.ids):
            continue
        moved = np.linalg.norm(record.future_xy[branch, ego][both] - scene.future_xy[ego][both], axis=-1).max()
        if moved > thresholds.affects_m:
            branches.setdefault(j, []).append(branch)
    pairs = []
    for j, bs in branches.items():
        fact_j = _full_future(scene.future_xy[j], scene.future_valid[j], scene.dt_s)
        queries = np.stack([fact_j] + [_plan_xy(record, b, scene.dt_s, agent=j) for b in bs])
        q = int(enc.indices_of(scene.ids[[j]])[0])
        out = predictor.conditional_and_marginal(enc, q, enc.frame.to_ego(queries), enc.indices_of(scene.ids[[ego]]))
        cond = Predictor.to_world(enc, out.conditional)  # (1 + P, 1)
        marg = Predictor.to_world(enc, out.marginal)  # (1,)
        cond_mean = _mean_xy(cond)
        for p, b in enumerate(bs):
            truth, valid = record.future_xy[b, ego].astype(np.float64), record.future_valid[b, ego]
            t = int(np.flatnonzero(valid & scene.future_valid[ego])[-1])
            pairs.append(_Pair.scored(
                record.kind[b], [marg[0], cond[1 + p, 0], cond[0, 0]], truth, valid,
                predicted_shift_m=float(np.linalg.norm(cond_mean[1 + p, 0, t] - cond_mean[0, 0, t])),
                simulated_shift_m=float(np.linalg.norm(truth[t] - scene.future_xy[ego, t])),
            ))
    return pairs


def agent_plan_accuracy(
    data_dir: str | os.PathLike[str],
    predictor: Predictor,
    thresholds: LabelThresholds = LabelThresholds(),  # noqa: B008 - frozen
    max_scenes: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """The ego's prediction given another agent's executed plan (the direction in which an agent affects the ego).

    For every agent-plan branch (`cbp_prio.sources.sumo.counterfactual.AGENT_PLANS`: agent j brakes,
    accelerates or changes lane while the ego and the others are SUMO-driven) that moved the ego by more
    than ``thresholds.affects_m``: wADE^6 / minADE^6 of the ego against its counterfactual future of the
    marginal, of the prediction conditioned on j's plan as simulated, and of the one conditioned on
    j's *factual* future (the wrong-query control), and the endpoint shifts, as ``interventional``.

    Args:
        data_dir: a counterfactual folder made with ``--agent-plans``.
        predictor: the model.
        thresholds: label thresholds (``affects_m`` decides which branches moved the ego).
        max_scenes: use at most this many scenes (index order).
        progress: show a progress bar.

    Returns:
        The block (`_interventional_summary`'s keys) with ``scenes`` and ``data``.

    Raises:
        ValueError: the folder has no agent-plan branches.
    """
    from tqdm import tqdm

    from cbp_prio.sources.shards import load_index

    index = load_index(data_dir)
    if not index_has_agent_plans(index):
        raise ValueError(f"{data_dir}: made without --agent-plans (no agent-plan branches)")
    total = int(sum(r["num_scenes"] for r in index["shards"]))
    total = min(total, max_scenes) if max_scenes is not None else total
    pairs: list[_Pair] = []
    scenes = 0
    with tqdm(total=total, unit="scene", disable=not progress) as bar:
        for scene, record in iter_counterfactuals(data_dir, index):
            if scenes >= total:
                break
            scenes += 1
            bar.update(1)
            pairs += _agent_plan_pairs(scene, predictor.encode(scene), predictor, record, thresholds)
    return {"data": str(data_dir), "scenes": scenes, **_interventional_summary(pairs)}


def has_agent_plans(data_dir: str | os.PathLike[str]) -> bool:
    """Whether ``data_dir`` is a counterfactual folder made with ``--agent-plans`` (False for any other folder).

    Args:
        data_dir: a folder.

    Returns:
        Whether its index says so.
    """
    from cbp_prio.sources.shards import ShardError, load_index

    try:
        return index_has_agent_plans(load_index(data_dir))
    except (ShardError, OSError, ValueError):
        return False


def _marginal_minade(predictor: Predictor, scene: Scene, ids: NDArrayInt) -> NDArrayFloat:
    """(N,) minADE^6 of the marginals of ``ids`` (ego first) against the scene's factual future."""
    assert scene.future_xy is not None and scene.future_valid is not None
    enc = predictor.encode(scene)
    gmm = Predictor.to_world(enc, predictor.marginal(enc, enc.indices_of(ids)))
    rows = np.asarray([scene.index_of(int(i)) for i in ids], dtype=np.int64)
    return metrics.min_ade(gmm, scene.future_xy[rows].astype(np.float64), scene.future_valid[rows], TOP_MODES)


def _invariance(scene: Scene, enc: EncodedScene, predictor: Predictor, labels: SceneLabels,
                rng: np.random.Generator) -> dict[str, list[float]] | None:
    from cbp_prio.report.pruning import subset_scene

    kept = np.isin(scene.ids, enc.ids)
    evaluated = np.flatnonzero(kept & labels.reacts_to_ego)
    non_causal = np.flatnonzero(labels.labelled & ~labels.either)
    causal = np.flatnonzero(labels.labelled & labels.either)
    if non_causal.size == 0:
        return None
    ego_id = scene.ego_id
    eval_ids = np.concatenate([[ego_id], scene.ids[evaluated]]).astype(np.int64)
    base = dict(zip(eval_ids.tolist(), _marginal_minade(predictor, scene, eval_ids).tolist(), strict=True))

    def change(removed: NDArrayInt) -> list[float]:
        gone = set(scene.ids[removed].tolist())
        keep = [int(i) for i in scene.ids if int(i) not in gone and int(i) != ego_id]
        ids = np.asarray([i for i in eval_ids.tolist() if i not in gone], dtype=np.int64)
        after = _marginal_minade(predictor, subset_scene(scene, keep), ids)
        return [float(a - base[int(i)]) for i, a in zip(ids.tolist(), after.tolist(), strict=True)]

    out = {"non_causal": change(non_causal)}
    n = min(non_causal.size, causal.size)
    if n:
        out["causal"] = change(rng.choice(causal, size=n, replace=False))
        out["non_causal_matched"] = change(rng.choice(non_causal, size=n, replace=False))
    return out


@dataclass(frozen=True)
class BenchResult:
    """What `run_bench` returns.

    Attributes:
        summary: the JSON object (top-level keys of the issue).
        roc: strategy -> label -> (pooled within-scene rank scores, labels) for the ROC figure.
        shifts: (M, 2) predicted and simulated endpoint shifts of the interventional pairs [m].
    """

    summary: dict[str, Any]
    roc: dict[str, dict[str, tuple[NDArrayFloat, NDArrayBool]]]
    shifts: NDArrayFloat


def run_bench(
    data_dir: str | os.PathLike[str],
    predictor: Predictor,
    thresholds: LabelThresholds = LabelThresholds(),  # noqa: B008 - frozen
    max_scenes: int | None = None,
    seed: int = 0,
    progress: bool = True,
    ceiling: Mapping[str, Any] | None = None,
) -> BenchResult:
    """Run the benchmark.

    Args:
        data_dir: a counterfactual folder.
        predictor: the model.
        thresholds: label thresholds.
        max_scenes: use at most this many scenes (index order).
        seed: seed of the MI/KL estimates and of the random removals.
        progress: show a progress bar.
        ceiling: the ceiling of the labels (`cbp_prio.causal.ceiling.label_ceiling` of ``data_dir``
            against a relabelled folder), reported as ``label_stats.ceiling`` and, by label,
            ``label_stats.ceiling_auroc``; None reports none.

    Returns:
        The result.
    """
    from tqdm import tqdm

    from cbp_prio.sources.shards import load_index

    index = load_index(data_dir)  # one snapshot for every pass: a generator may still be adding shards
    total = int(sum(r["num_scenes"] for r in index["shards"]))
    total = min(total, max_scenes) if max_scenes is not None else total
    acc: dict[str, dict[str, _Acc]] = {}
    by_kind: dict[str, dict[str, dict[str, _Acc]]] = {}
    pairs: list[_Pair] = []
    inv: dict[str, list[float]] = {"non_causal": [], "causal": [], "non_causal_matched": []}
    inv_scenes = 0
    num_pairs = scenes = 0
    mi_values: dict[str, list[float]] = {"mi": [], "mi_mixture": []}
    mi_labels: list[tuple[bool, bool]] = []
    overlaps: dict[str, list[float]] = {}
    exact = "combined" if "combined" in available_strategies(predictor) else "mi_mixture"
    rng = np.random.default_rng(seed)
    bar = tqdm(total=total, unit="scene", disable=not progress)
    for scene, record, lab in iter_labels(data_dir, thresholds, index):
        if scenes >= total:
            break
        scenes += 1
        bar.update(1)
        enc = predictor.encode(scene)
        lab_idx = np.flatnonzero(lab.labelled & np.isin(scene.ids, enc.ids))
        num_pairs += int(lab_idx.size)
        if lab_idx.size:
            orders, mi, rankings = _strategy_orders(scene, lab_idx, predictor, record, lab, seed)
            ref = rankings[exact]
            if ref.size > OVERLAP_K:  # a scene of at most k agents agrees trivially
                for s, r in rankings.items():
                    if s != exact:
                        overlaps.setdefault(s, []).append(metrics.top_k_overlap(r, ref, OVERLAP_K))
            for key, values in mi.items():
                mi_values[key] += values.tolist()
            mi_labels += list(zip(lab.reacts_to_ego[lab_idx].tolist(), lab.affects_ego[lab_idx].tolist(), strict=True))
            kind_acc = by_kind.setdefault(lab.network_kind, {})
            orders[ORACLE] = oracle_either_order(lab, lab_idx)
            for s, order in orders.items():
                for name in LABELS:
                    for a in (acc, kind_acc):
                        a.setdefault(s, {n: _Acc() for n in LABELS})[name].add(order, getattr(lab, name)[lab_idx])
        pairs += _interventional(scene, enc, predictor, record, lab, thresholds)
        ch = _invariance(scene, enc, predictor, lab, rng)
        if ch is not None:
            inv_scenes += 1
            for k, v in ch.items():
                inv[k] += v
    bar.close()
    oracle = {"all": acc.pop(ORACLE, {}), **{kind: a.pop(ORACLE, {}) for kind, a in sorted(by_kind.items())}}
    summary = {
        "ranking": {s: {name: acc[s][name].summary() for name in LABELS} for s in STRATEGIES if s in acc},
        "ranking_by_network_kind": {
            kind: {s: {name: a[s][name].summary() for name in LABELS} for s in STRATEGIES if s in a}
            for kind, a in sorted(by_kind.items())
        },
        "default_strategy": default_strategy(predictor),
        "top_k_overlap_with_exact": {"reference": exact, **_overlap_summary(overlaps, OVERLAP_K)},
        "interventional": _interventional_summary(pairs),
        "non_causal_invariance": _invariance_summary(inv, inv_scenes),
        "mi_nats_by_label": _mi_by_label(mi_values["mi"], mi_labels),
        "mi_nats_by_label_query_mixture": _mi_by_label(mi_values["mi_mixture"], mi_labels),
        "pairs": num_pairs,
        "scenes": scenes,
        "label_stats": label_stats(data_dir, thresholds, max_scenes=scenes, index=index),
        "model_version": predictor.model_version,
        "thresholds": {"reacts_m": thresholds.reacts_m, "affects_m": thresholds.affects_m},
    }
    stats = summary["label_stats"]
    assert isinstance(stats, dict)
    stats["oracle_either"] = {
        part: {name: {k: m[name].summary()[k] for k in ("auroc", "auroc_se", "precision_at")} for name in m}
        for part, m in oracle.items() if m}
    if ceiling is not None:
        stats["ceiling_auroc"], stats["ceiling"] = dict(ceiling["ceiling_auroc"]), dict(ceiling)
    roc: dict[str, dict[str, tuple[NDArrayFloat, NDArrayBool]]] = {
        s: {name: (np.asarray(acc[s][name].pooled_scores, dtype=np.float64),
                   np.asarray(acc[s][name].pooled_labels, dtype=bool)) for name in LABELS}
        for s in STRATEGIES if s in acc}
    shifts = np.asarray([[p.predicted_shift_m, p.simulated_shift_m] for p in pairs]).reshape(-1, 2)
    return BenchResult(summary=summary, roc=roc, shifts=shifts)


_ROLES: Final = ("marginal", "conditional_intervened", "conditional_factual")


def _pair_block(pairs: list[_Pair]) -> dict[str, Any]:
    def ms(values: Iterable[float]) -> tuple[float, float]:
        return metrics.mean_and_se(np.asarray(list(values), dtype=np.float64))

    out: dict[str, Any] = {"pairs": len(pairs)}
    for key, get in (("wade6", lambda p: p.wade), ("minade6", lambda p: p.minade)):
        g: Callable[[_Pair], tuple[float, float, float]] = get
        out[key] = {role: ms(g(p)[i] for p in pairs)[0] for i, role in enumerate(_ROLES)}
        out[key + "_se"] = {role: ms(g(p)[i] for p in pairs)[1] for i, role in enumerate(_ROLES)}
    pred = np.asarray([p.predicted_shift_m for p in pairs], dtype=np.float64)
    sim = np.asarray([p.simulated_shift_m for p in pairs], dtype=np.float64)
    out["predicted_endpoint_shift_m"] = float(pred.mean()) if pred.size else math.nan
    out["simulated_endpoint_shift_m"] = float(sim.mean()) if sim.size else math.nan
    out["endpoint_shift_ratio"] = float(pred.mean() / sim.mean()) if sim.size and sim.mean() > 0 else math.nan
    return out


def _interventional_summary(pairs: list[_Pair]) -> dict[str, Any]:
    out = _pair_block(pairs)
    kinds = sorted({p.kind for p in pairs})
    out["by_kind"] = {k: _pair_block([p for p in pairs if p.kind == k]) for k in kinds}
    return out


def _invariance_summary(inv: dict[str, list[float]], scenes: int) -> dict[str, Any]:
    out: dict[str, Any] = {"scenes": scenes}
    for key, name in (("non_causal", "remove_non_causal"), ("causal", "remove_causal"),
                      ("non_causal_matched", "remove_non_causal_matched")):
        v = np.asarray(inv[key], dtype=np.float64)
        m, se = metrics.mean_and_se(np.abs(v))
        out[f"{name}_m"], out[f"{name}_se"] = m, se
        out[f"{name}_signed_m"] = metrics.mean_and_se(v)[0]
        out[f"{name}_agents"] = int(v.size)
    return out


# ------------------------------------------------------------------------------- report page


def write_figures(result: BenchResult, out_dir: Path, stem: str) -> list[Path]:
    """ROC curves per strategy (one panel per label) and the endpoint-shift scatter.

    Args:
        result: from `run_bench`.
        out_dir: folder of the page.
        stem: file name prefix.

    Returns:
        The PNG paths.
    """
    from cbp_prio.report.figures import new_figure, save_figure

    fig, axes = new_figure(12.0, 4.0, ncols=len(LABELS))
    for ax, name in zip(axes, LABELS, strict=True):
        for s in result.roc:
            scores, y = result.roc[s][name]
            fpr, tpr = _roc_curve(scores, y)
            auc = result.summary["ranking"][s][name]["pooled_auroc"]
            ax.plot(fpr, tpr, label=f"{s} (pooled AUROC {auc:.3f})")
        ax.plot([0, 1], [0, 1], color="0.7", lw=0.8, ls=":")
        ax.set_title(name)
        ax.set_xlabel("false positive rate")
        ax.set_ylabel("true positive rate")
        ax.legend(fontsize=7, loc="lower right")
    roc_path = save_figure(fig, out_dir / f"{stem}_roc.png")
    fig, axes = new_figure(5.0, 4.5)
    ax = axes[0]
    sh = result.shifts
    if sh.size:
        ax.scatter(sh[:, 1], sh[:, 0], s=6, alpha=0.4)
        hi = float(max(sh.max(), 1.0))
        ax.plot([0, hi], [0, hi], color="0.5", lw=0.8, ls=":", label="predicted = simulated")
        ax.legend(fontsize=8)
    ax.set_xlabel("simulated endpoint shift [m]")
    ax.set_ylabel("predicted endpoint shift [m]")
    ratio = result.summary["interventional"]["endpoint_shift_ratio"]
    ax.set_title(f"ego interventions, reacting pairs (ratio of means {ratio:.3f})")
    shift_path = save_figure(fig, out_dir / f"{stem}_endpoint_shift.png")
    return [roc_path, shift_path]


def _roc_curve(scores: NDArrayFloat, positive: NDArrayBool) -> tuple[NDArrayFloat, NDArrayFloat]:
    if scores.size == 0 or positive.all() or not positive.any():
        return np.asarray([0.0, 1.0]), np.asarray([0.0, 1.0])
    order = np.argsort(-scores, kind="stable")
    y = positive[order]
    tpr = np.concatenate([[0.0], np.cumsum(y) / y.sum()])
    fpr = np.concatenate([[0.0], np.cumsum(~y) / (~y).sum()])
    return fpr, tpr


def _f(x: Any, digits: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _interventional_lines(block: dict[str, Any], heading: str, prediction: str, shift: str, kind: str) -> list[str]:
    """Markdown of an `_interventional_summary` block: accuracy by role, the endpoint shift, the table by kind."""
    lines = ["", heading, "", f"| {prediction} | wADE⁶ [m] | minADE⁶ [m] |", "|---|---|---|"]
    for role in _ROLES:
        lines.append(f"| {role} | {_f(block['wade6'][role])} ± {_f(block['wade6_se'][role])} | "
                     f"{_f(block['minade6'][role])} ± {_f(block['minade6_se'][role])} |")
    lines += [
        "",
        f"{shift}: predicted {_f(block['predicted_endpoint_shift_m'], 2)} m vs simulated "
        f"{_f(block['simulated_endpoint_shift_m'], 2)} m (ratio {_f(block['endpoint_shift_ratio'])}).",
        "",
        f"| {kind} | pairs | wADE⁶ marginal | cond. intervened | cond. factual | shift ratio |",
        "|---|---|---|---|---|---|",
    ]
    for name, b in block["by_kind"].items():
        lines.append(f"| {name} | {b['pairs']} | {_f(b['wade6']['marginal'])} | "
                     f"{_f(b['wade6']['conditional_intervened'])} | {_f(b['wade6']['conditional_factual'])} | "
                     f"{_f(b['endpoint_shift_ratio'])} |")
    return lines


def markdown_page(summary: dict[str, Any], figures: list[Path], command: str) -> str:
    """The benchmark's markdown page.

    Args:
        summary: `BenchResult.summary`.
        figures: the figure files (linked by name).
        command: the command that produced it (quoted on the page).

    Returns:
        Markdown text.
    """
    ls = summary["label_stats"]
    lines = [
        f"# Causal benchmark: model `{summary['model_version']}`",
        "",
        f"Produced by `{command}`. {summary['scenes']} scenes, {summary['pairs']} labelled (ego, agent) pairs; "
        f"thresholds reacts {summary['thresholds']['reacts_m']:g} m, affects {summary['thresholds']['affects_m']:g} m. "
        "Definitions: `cbp_prio/causal/labels.py`, `cbp_prio/causal/bench.py` module docstrings.",
        "",
        f"Labels: reacts to ego {_f(ls['reacts_to_ego_fraction'])}, affects ego {_f(ls['affects_ego_fraction'])}, "
        f"either {_f(ls['either_fraction'])} of the pairs. Sanity: the in-lane follower within 30 m reacts to a hard "
        f"brake in {_f(ls['sanity']['follower_brake_react_fraction'])} of {ls['sanity']['follower_cases']} cases; "
        f"far probes (> 150 m, diverging route) react in {_f(ls['sanity']['far_probe_react_fraction'])} of "
        f"{ls['sanity']['far_probe_cases']}; the placebo removal moves {_f(ls['sanity']['placebo_moved_fraction'])} "
        f"of {ls['sanity']['placebo_cases']} labelled agents by more than the threshold (the labels' noise floor). "
        f"Labelling rate of the run that made the folder: {_f(ls['rate_scenes_per_min'], 1)} scenes/min.",
        "",
    ]
    if "ceiling" in ls:
        c = ls["ceiling"]
        lines += [
            f"Ceiling of the labels (`cbp_prio/causal/ceiling.py`; {c['scenes']} scenes, {c['pairs']} pairs relabelled "
            f"in `{c['second_dir']}`): per-scene AUROC of this folder's displacements against the labels drawn again "
            "under perturbed random streams, the AUROC to read the strategies' against (optimistic: the perturbation "
            "reaches only the streams of the far probes): " + ", ".join(
                f"{name} {_f(c['ceiling_auroc'][name])} ± {_f(c['ceiling_auroc_se'][name])} "
                f"(kappa {_f(c['kappa'][name])})" for name in c["ceiling_auroc"]) + ".",
            "",
        ]
    orc = ls.get("oracle_either", {}).get("all")
    if orc:
        lines += [
            "One ranking, perfect on \"either\" (`oracle_either_order`: react and affect, then one of them, then "
            "neither): " + ", ".join(f"{name} AUROC {_f(m['auroc'])}, P@4 {_f(m['precision_at']['4'])}"
                                       for name, m in orc.items())
            + " — the best one ranking reaches on each label (reactors and affecters are mostly different agents; "
            "P@4 is capped where a scene has fewer than 4 positives). By network kind (AUROC reacts / affects): "
            + ", ".join(f"{kind} {_f(m['reacts_to_ego']['auroc'])} / {_f(m['affects_ego']['auroc'])}"
                        for kind, m in ls["oracle_either"].items() if kind != "all") + ".",
            "",
        ]
    lines += [
        "## Ranking (per scene, mean ± s.e.)",
        "",
        "| strategy | label | AUROC | AP | P@1 | P@4 | R@4 | R@8 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s, per in summary["ranking"].items():
        for name, m in per.items():
            lines.append(
                f"| {s} | {name} | {_f(m['auroc'])} ± {_f(m['auroc_se'])} | {_f(m['average_precision'])} ± "
                f"{_f(m['average_precision_se'])} | {_f(m['precision_at']['1'])} | {_f(m['precision_at']['4'])} | "
                f"{_f(m['recall_at']['4'])} | {_f(m['recall_at']['8'])} |")
    shown = [s for s in STRATEGIES if s in summary["ranking"]]
    lines += ["", "AUROC by network kind (per scene, mean ± s.e.; scenes with both classes):", "",
              "| network | label | " + " | ".join(shown) + " |", "|---|---|" + "---|" * len(shown)]
    for kind, per_s in summary.get("ranking_by_network_kind", {}).items():
        for name in LABELS:
            cells = [f"{_f(per_s[s][name]['auroc'])} ± {_f(per_s[s][name]['auroc_se'])}" if s in per_s else "n/a"
                     for s in shown]
            n = per_s["mi"][name]["scenes_auroc"]
            lines.append(f"| {kind} ({n} scenes) | {name} | " + " | ".join(cells) + " |")
    ov = dict(summary.get("top_k_overlap_with_exact", {}))
    reference = ov.pop("reference", None)
    if ov:
        k = next(iter(ov.values()))["k"]
        lines += ["", f"`default` is `{summary['default_strategy']}`. Top-{k} overlap with the exact scorer's ranking "
                  f"(`{reference}`; all of a scene's agents, scenes with more than {k}; mean ± s.e.): " + ", ".join(
                      f"{s} {_f(m['mean'])} ± {_f(m['se'])} ({m['scenes']} scenes)" for s, m in ov.items()) + "."]
    iv = summary["interventional"]
    lines += _interventional_lines(
        iv, f"## Interventional accuracy ({iv['pairs']} (plan, reacting agent) pairs; truth = the counterfactual "
        "future)",
        "prediction", "Endpoint shift", "intervention")
    ap = summary.get("interventional_agent_plans")
    if ap:
        lines += _interventional_lines(
            ap, f"## The ego given an agent's plan ({ap['pairs']} (agent plan, ego) pairs of {ap['scenes']} scenes in "
            f"`{ap['data']}` that moved the ego by more than {summary['thresholds']['affects_m']:g} m; truth = the "
            "ego's counterfactual future)", "prediction of the ego", "Endpoint shift of the ego", "agent plan")
    nc = summary["non_causal_invariance"]
    lines += [
        "",
        f"## Non-causal invariance (CausalAgents test; {nc['scenes']} scenes)",
        "",
        "| removed | agents evaluated | mean abs. change of minADE⁶ [m] | signed |",
        "|---|---|---|---|",
    ]
    for name in ("remove_non_causal", "remove_non_causal_matched", "remove_causal"):
        lines.append(f"| {name.replace('remove_', '')} | {nc[name + '_agents']} | {_f(nc[name + '_m'])} ± "
                     f"{_f(nc[name + '_se'])} | {_f(nc[name + '_signed_m'])} |")
    for key, what in (("mi_nats_by_label", "reference: the marginal head (paper Eq. 3)"),
                      ("mi_nats_by_label_query_mixture", "reference: the query mixture (`mi_mixture`)")):
        mi = summary.get(key)
        if mi:
            lines += ["", f"## MI of the labelled agents by causal label [nats]; {what}", "",
                      "| label | agents | median | p25 | p75 |", "|---|---|---|---|---|"]
            for name, m in mi.items():
                lines.append(f"| {name} | {m['pairs']} | {_f(m['median'])} | {_f(m['p25'])} | {_f(m['p75'])} |")
    lines += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figures] + [""]
    return "\n".join(lines)
