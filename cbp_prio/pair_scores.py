"""Per-candidate interaction scores of the ego with every other agent: both directions and the pair geometry.

Three families, all from one encoded scene (`cbp_prio.runtime.EncodedScene`; candidates are the
agent-axis positions 1..A-1):

- **the agent reacts to the ego** (`plan_kl`): for each ego plan q (the maneuvers of
  `cbp_prio.maneuvers`, or the planner's own candidates), ``KL[p(S^n | ego follows q) || p(S^n)]``,
  with the marginal p(S^n) from the same query-head call (row 0: same predicted set); the score is
  the largest KL over the plans (``reacts``): an agent matters if *some* option of the ego moves it.
  Averaging over the plans dilutes it (measured: docs/interactivity.md);
- **the agent affects the ego** (`removal_effect`): how far the ego's marginal moves when the agent is
  removed from the scene (`cbp_prio.runtime.Predictor.ego_marginal_without`): the KL of the ego's
  marginal with the agent from the one without it (``affects``) and the largest distance between
  their mixture means over the horizon (``affects_shift_m``), for the ``removal_limit`` nearest
  candidates (0 for the others: far agents rarely affect the ego within 8 s);
- **the agent's options move the ego** (`agent_plan_kl`, the mirror of ``plan_kl``): for each candidate n and
  each of its maneuvers q (`cbp_prio.maneuvers.agent_maneuvers`: keep, hard brake, accelerate, straight
  along its heading), ``KL[p(S^ego | n follows q) || p(S^ego)]``, all in one query-head call that predicts
  the ego only; ``affects_plan`` is the largest over the maneuvers. On the held-out ``causal-bench``
  (1,000 scenes) its "affects the ego" AUROC is 0.771 against the removal effect's 0.742 and the
  distance's 0.638 (reports/causal/causal_bench.json), at the cost of one call instead of one encoder run
  per removed agent;
- **pair geometry** (`pair_geometry`): current distance, position in the ego frame, heading
  difference, speeds and the closest approach of both under constant velocity.

The KLs are the closed-form variational estimate over every ``kl_stride``-th future step (the fast
MI's estimator, `cbp_prio.interactivity`). `cbp_prio.combiner` turns these into one ranking.

Shapes: A agents (ego first), C = A - 1 candidates, P plans, F future steps.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayInt
from cbp_prio.config import FAST_KL_STRIDE
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.interactivity import kl_divergence, kl_matrix, kl_step_indices
from cbp_prio.maneuvers import ManeuverConfig
from cbp_prio.runtime import MARGINAL, EncodedScene, Predictor

KL_ESTIMATOR: Final = "variational"
"""The closed-form KL every score here uses (deterministic, no samples)."""
GEOMETRY_FEATURES: Final = (
    "distance_m", "longitudinal_m", "lateral_m", "heading_cos", "heading_sin", "speed_mps", "ego_speed_mps",
    "closing_speed_mps", "cv_min_distance_m", "cv_time_to_min_s", "corridor_rank_ahead", "corridor_rank_behind",
)
"""Keys of `pair_geometry` (ego frame: +x the ego's heading, +y its left)."""
CV_HORIZON_S: Final = 8.0
"""Horizon of the constant-velocity closest approach [s]."""
CORRIDOR_HALF_WIDTH_M: Final = 2.0
"""Agents within this lateral distance of the ego's heading line, running the same way, are in its corridor."""
CORRIDOR_MIN_HEADING_COS: Final = 0.7
"""... and heading within about 45 degrees of the ego's."""


@dataclass(frozen=True)
class PairScoreConfig:
    """Knobs of the pair scores.

    Attributes:
        kl_stride: the KLs use every ``kl_stride``-th future step (`cbp_prio.interactivity.kl_step_indices`).
        removal_limit: the removal effect is computed for this many nearest candidates (each costs one
            encoder run and a one-agent query-head call); 0 disables it.
        maneuvers: how the ego maneuver plans are built.
    """

    kl_stride: int = FAST_KL_STRIDE
    removal_limit: int = 16
    maneuvers: ManeuverConfig = field(default_factory=ManeuverConfig)

    def __post_init__(self) -> None:
        if self.kl_stride < 1 or self.removal_limit < 0:
            raise ValueError(f"PairScoreConfig: kl_stride >= 1 and removal_limit >= 0, got {self}")


def _strided(gmm: TrajectoryGMM, stride: int) -> TrajectoryGMM:
    return gmm if stride <= 1 else gmm.at_steps(kl_step_indices(gmm.num_steps, stride))


def plan_kl(
    predictor: Predictor, encoded: EncodedScene, plans_xy_ego: NDArrayFloat, candidates: NDArrayInt, kl_stride: int
) -> NDArrayFloat:
    """How much each ego plan moves each candidate's prediction, one query-head call of Q = 1 + P rows.

    Args:
        predictor: the model.
        encoded: the encoded scene.
        plans_xy_ego: (P, F, 2) ego plans in the ego frame [m].
        candidates: (C,) agent-axis positions of the agents scored.
        kl_stride: KL step stride.

    Returns:
        (P, C) ``KL[p(S^n | plan) || p(S^n)]`` [nats], >= 0.
    """
    out = predictor.conditional_and_marginal(encoded, 0, plans_xy_ego, candidates)
    kl = kl_matrix(_strided(out.conditional, kl_stride), _strided(out.marginal, kl_stride), 1, None, KL_ESTIMATOR)
    return np.maximum(np.asarray(kl, dtype=np.float64), 0.0)


def agent_plan_kl(
    predictor: Predictor, encoded: EncodedScene, plans_xy_ego: NDArrayFloat, candidates: NDArrayInt, kl_stride: int
) -> NDArrayFloat:
    """How much each candidate's own plans move the ego's prediction, one query-head call of Q = 1 + P * C rows.

    Args:
        predictor: the model.
        encoded: the encoded scene.
        plans_xy_ego: (P, C, F, 2) each candidate's plans in the ego frame [m] (`agent_maneuvers`).
        candidates: (C,) agent-axis positions of the candidates (the query agent of each plan).
        kl_stride: KL step stride.

    Returns:
        (P, C) ``KL[p(S^ego | n follows plan) || p(S^ego)]`` [nats], >= 0.
    """
    P, C, F = plans_xy_ego.shape[:3]
    if C == 0:
        return np.zeros((P, 0))
    q_xy = np.concatenate([np.zeros((1, F, 2)), plans_xy_ego.reshape(P * C, F, 2)])
    q_index = np.concatenate([[MARGINAL], np.tile(np.asarray(candidates, dtype=np.int64), P)]).astype(np.int64)
    out = predictor.predict_ego_frame(encoded, q_xy, q_index, np.zeros(1, np.int64))  # (1 + P * C, 1)
    ego = _strided(out, kl_stride)
    kl = kl_matrix(ego[1:], ego[0], 1, None, KL_ESTIMATOR)  # (P * C, 1)
    return np.maximum(np.asarray(kl, dtype=np.float64), 0.0).reshape(P, C)


def _mean_xy(gmm: TrajectoryGMM) -> NDArrayFloat:
    """(..., F, 2) mixture mean."""
    return np.einsum("...k,...kfd->...fd", gmm.mode_probs().astype(np.float64), gmm.means.astype(np.float64))


def removal_effect(
    predictor: Predictor, encoded: EncodedScene, candidates: NDArrayInt, limit: int, kl_stride: int
) -> tuple[NDArrayFloat, NDArrayFloat]:
    """How far removing each of the ``limit`` nearest candidates moves the ego's marginal.

    Args:
        predictor: the model.
        encoded: the encoded scene.
        candidates: (C,) agent-axis positions of the agents scored.
        limit: only the nearest ``limit`` candidates are removed (one encoder run each); the others score 0.
        kl_stride: KL step stride.

    Returns:
        (C,) ``KL[p(S^ego | scene) || p(S^ego | scene without n)]`` [nats] and (C,) the largest distance
        between the two mixture means over the horizon [m].
    """
    kl = np.zeros(candidates.shape[0])
    shift = np.zeros(candidates.shape[0])
    if limit <= 0 or candidates.size == 0:
        return kl, shift
    xy = encoded.features.agent_xy.astype(np.float64)
    dist = np.linalg.norm(xy[candidates] - xy[0], axis=-1)
    near = np.argsort(dist, kind="stable")[:limit]
    full = predictor.marginal(encoded, np.zeros(1, np.int64))  # (1,)
    without = predictor.ego_marginal_without(encoded, candidates[near])  # (R,)
    kl[near] = np.maximum(kl_divergence(_strided(full, kl_stride), _strided(without, kl_stride), 1, None,
                                        KL_ESTIMATOR), 0.0)
    shift[near] = np.linalg.norm(_mean_xy(without) - _mean_xy(full), axis=-1).max(axis=-1)
    return kl, shift


def pair_geometry(encoded: EncodedScene, candidates: NDArrayInt) -> Mapping[str, NDArrayFloat]:
    """The geometry of each (ego, candidate) pair now, ego frame (`GEOMETRY_FEATURES`).

    ``closing_speed_mps`` is the rate at which the distance shrinks (positive: approaching);
    ``cv_min_distance_m`` / ``cv_time_to_min_s`` the closest approach of the two centres when both keep
    their current velocity, within `CV_HORIZON_S`; ``corridor_rank_ahead`` / ``corridor_rank_behind``
    the 1-based order by distance of the agents in the ego's corridor (`CORRIDOR_HALF_WIDTH_M`, same
    direction) ahead of / behind it (1: the leader / the follower), 0 outside it.

    Args:
        encoded: the encoded scene.
        candidates: (C,) agent-axis positions.

    Returns:
        Name -> (C,) float64.
    """
    f = encoded.features
    xy = f.agent_xy.astype(np.float64)
    heading = f.agent_heading.astype(np.float64)
    speed = f.agent_speed_mps.astype(np.float64)
    vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    rel = xy[candidates] - xy[0]
    rel_v = vel[candidates] - vel[0]
    dist = np.linalg.norm(rel, axis=-1)
    closing = -np.einsum("cd,cd->c", rel, rel_v) / np.maximum(dist, 1e-6)
    vv = np.einsum("cd,cd->c", rel_v, rel_v)
    t_min = np.clip(-np.einsum("cd,cd->c", rel, rel_v) / np.maximum(vv, 1e-9), 0.0, CV_HORIZON_S)
    d_min = np.linalg.norm(rel + t_min[:, None] * rel_v, axis=-1)
    dh = heading[candidates] - heading[0]
    corridor = (np.abs(rel[:, 1]) <= CORRIDOR_HALF_WIDTH_M) & (np.cos(dh) >= CORRIDOR_MIN_HEADING_COS)
    ranks = {}
    for name, side in (("corridor_rank_ahead", rel[:, 0] > 0), ("corridor_rank_behind", rel[:, 0] <= 0)):
        rank = np.zeros(candidates.shape[0])
        members = np.flatnonzero(corridor & side)
        rank[members[np.argsort(np.abs(rel[members, 0]), kind="stable")]] = np.arange(1, members.size + 1)
        ranks[name] = rank
    return {
        "distance_m": dist,
        "longitudinal_m": rel[:, 0],
        "lateral_m": rel[:, 1],
        "heading_cos": np.cos(dh),
        "heading_sin": np.sin(dh),
        "speed_mps": speed[candidates],
        "ego_speed_mps": np.full(candidates.shape[0], speed[0]),
        "closing_speed_mps": closing,
        "cv_min_distance_m": d_min,
        "cv_time_to_min_s": t_min,
        **ranks,
    }


@dataclass(frozen=True, eq=False)
class PairSignals:
    """Every per-candidate score of one scene (module docstring). C candidates, P plans.

    Attributes:
        plan_names: (P,) what each plan is: the `cbp_prio.maneuvers.MANEUVERS` the scene allows, then
            ``plan_<i>`` for each of the planner's own candidates when given.
        plan_kl: (P, C) KL of each candidate's prediction given each plan from its marginal [nats].
        reacts: (C,) the largest of ``plan_kl`` over the planner's own plans when given, else over the
            maneuvers [nats].
        affects: (C,) the removal effect on the ego's marginal [nats] (0 beyond ``removal_limit``).
        affects_shift_m: (C,) the largest shift of the ego's mean under the removal [m].
        agent_plan_kl: (len(AGENT_MANEUVERS), C) KL of the ego's prediction given each candidate's own
            maneuvers from its marginal [nats] (`agent_plan_kl`).
        affects_plan: (C,) the largest of ``agent_plan_kl`` over the maneuvers [nats].
        geometry: `pair_geometry`.
    """

    plan_names: tuple[str, ...]
    plan_kl: NDArrayFloat
    reacts: NDArrayFloat
    affects: NDArrayFloat
    affects_shift_m: NDArrayFloat
    agent_plan_kl: NDArrayFloat
    affects_plan: NDArrayFloat
    geometry: Mapping[str, NDArrayFloat]


def pair_signals(
    predictor: Predictor,
    encoded: EncodedScene,
    config: PairScoreConfig = PairScoreConfig(),  # noqa: B008 - frozen
    plans_xy_ego: NDArrayFloat | None = None,
    with_removal: bool = True,
    with_ego_plans: bool = True,
    with_agent_plans: bool = True,
) -> PairSignals:
    """Both directions of influence and the geometry for every candidate of an encoded scene.

    Args:
        predictor: the model.
        encoded: the encoded scene (A >= 2).
        config: the knobs.
        plans_xy_ego: (P', F, 2) the planner's own ego plans in the ego frame, scored after the maneuvers
            (`cbp_prio.maneuvers.ego_maneuvers`, always built: the combiner reads their KLs); ``reacts``
            is then their max. None: the maneuvers only.
        with_removal: compute the removal effect (False: ``affects`` and ``affects_shift_m`` are 0, no
            encoder runs).
        with_ego_plans: compute the ego-plan KLs (False: ``plan_kl`` and ``reacts`` are 0, no query-head call).
        with_agent_plans: compute the agent-plan KLs (False: ``agent_plan_kl`` and ``affects_plan`` are 0, no
            query-head call).

    Returns:
        The signals of candidates 1..A-1; a part not computed is all zeros (the strategies that read one
        part ask for it alone, `cbp_prio.selection`).
    """
    from cbp_prio.maneuvers import AGENT_MANEUVERS, agent_maneuvers, ego_maneuvers

    candidates = np.arange(1, encoded.num_agents, dtype=np.int64)
    fc = predictor.feature_config
    man = ego_maneuvers(encoded.features, fc.future_steps, fc.dt_s, fc.position_scale_m, config.maneuvers)
    names, plans = list(man.names), man.xy
    if plans_xy_ego is not None:
        own = np.asarray(plans_xy_ego, dtype=np.float64)
        names += [f"plan_{i}" for i in range(own.shape[0])]
        plans = np.concatenate([plans, own])
    C = candidates.shape[0]
    kl = plan_kl(predictor, encoded, plans, candidates, config.kl_stride) if with_ego_plans \
        else np.zeros((len(names), C))
    limit = config.removal_limit if with_removal else 0
    affects, shift = removal_effect(predictor, encoded, candidates, limit, config.kl_stride)
    reacts = kl[len(man.names):].max(axis=0) if plans_xy_ego is not None and len(names) > len(man.names) \
        else kl[: len(man.names)].max(axis=0)
    if with_agent_plans:
        own_plans = agent_maneuvers(encoded.features, candidates, fc.future_steps, fc.dt_s, config.maneuvers)
        own_kl = agent_plan_kl(predictor, encoded, own_plans, candidates, config.kl_stride)
    else:
        own_kl = np.zeros((len(AGENT_MANEUVERS), C))
    return PairSignals(plan_names=tuple(names), plan_kl=kl, reacts=reacts, affects=affects,
                       affects_shift_m=shift, agent_plan_kl=own_kl, affects_plan=own_kl.max(axis=0),
                       geometry=pair_geometry(encoded, candidates))
