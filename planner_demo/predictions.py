"""Prediction providers: one small protocol in front of every way the planner gets agent futures.

A provider takes the current `Scene`, a budget and the candidate ego plans and returns
`TieredPredictions`, two tiers that together cover every agent observed now (none is left unpredicted):

- the **top tier** (`TieredPredictions.top`): the N agents chosen for full prediction, per
  candidate plan (``predict_conditional``: one batched call for all P plans) or one set shared by all
  plans (``cv``);
- the **cheap tier** (`TieredPredictions.cheap`): every other agent valid at the current step, with
  one prediction shared by all plans. ``cheap="marginal"`` (the default, see below) uses the model's
  marginal (one query row per agent, ``Selection.context_marginals`` from the call ``select`` makes:
  free for ``mi``/``hybrid``, one extra call for ``distance``), ``cheap="cv"``
  constant velocity; agents the model never sees (beyond its agent cap) always get constant velocity.

The planner's collision risk, safety test and optimiser obstacles use both tiers. Each result counts
what was computed: query-head rows (query x predicted agent pairs) spent on conditionals
(``P * N``) and on marginals (the cheap-tier agents with a model marginal).

Providers live in a registry (`PROVIDERS`, `register_provider`, `make_provider`), so the closed loop
never matches strategy strings:

- ``cv``: the nearest ``budget`` agents in the top tier, everyone at constant velocity (no model):
  the means of ``cbp_prio.metrics.constant_velocity_gmm``, with a covariance aligned with the velocity
  (along-track sigma ``0.5 + 0.5 t`` m, cross-track ``0.3 + 0.1 t`` m: a car keeps its lane far
  better than its speed);
- ``distance``, ``mi``, ``hybrid``, ``combined``, ``fast``: ``cbp_prio.select`` with that strategy, then
  ``cbp_prio.predict_conditional`` for all candidate plans in one batched call; ``combined-plans`` is
  ``combined`` ranking by the planner's own candidate plans (``select(..., plans=)``);
- ``all``: every agent the model sees predicted conditionally (budget ignored);
- ``cheap``: the cheap tier only (no conditional prediction, budget ignored): the baseline of budget 0.

Shapes: P candidate plans, N top-tier agents, M cheap-tier agents, K modes, F future steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final, Literal, Protocol

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from cbp_prio.scene import Scene

CV_SIGMA0_M: Final = 0.5
"""Along-track standard deviation of the constant-velocity prediction at t = 0."""
CV_SIGMA_GROWTH_MPS: Final = 0.5
"""Growth of that standard deviation per second of horizon."""
CV_LATERAL_SIGMA0_M: Final = 0.3
"""Cross-track standard deviation at t = 0."""
CV_LATERAL_GROWTH_MPS: Final = 0.1
"""Growth of the cross-track standard deviation per second."""

CheapTier = Literal["marginal", "cv"]
"""How the cheap tier predicts: the model's marginal, or constant velocity."""
CHEAP_TIERS: Final = ("marginal", "cv")
DEFAULT_CHEAP_TIER: Final[CheapTier] = "marginal"


class ProviderUnavailableError(RuntimeError):
    """A provider's dependencies (the ONNX model, ``cbp_prio.select``) are not available."""


@dataclass(frozen=True, eq=False)
class PredictedAgents:
    """Futures of one tier's agents, per candidate plan or shared by all plans.

    Attributes:
        ids: (N,) int64 ids of the predicted agents.
        size_lw: (N, 2) length and width [m].
        probs: (Pp, N, K) mode probabilities; Pp is P (conditional) or 1 (shared by all plans).
        means: (Pp, N, K, F, 2) world-frame mean positions [m] at ``dt_s`` steps from now.
        cov_m2: (Pp, N, K, F, 2, 2) position covariance [m^2].
        dt_s: step of ``means``.
    """

    ids: NDArrayInt
    size_lw: NDArrayFloat
    probs: NDArrayFloat
    means: NDArrayFloat
    cov_m2: NDArrayFloat
    dt_s: float

    @property
    def num_agents(self) -> int:
        """N, predicted agents."""
        return int(self.ids.shape[0])

    @property
    def conditional(self) -> bool:
        """Whether the futures differ per candidate plan."""
        return bool(self.probs.shape[0] > 1)

    def for_plan(self, plan_index: int) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """The futures given one candidate plan.

        Args:
            plan_index: index into the candidate plans.

        Returns:
            probs (N, K), means (N, K, F, 2), cov_m2 (N, K, F, 2, 2).
        """
        p = min(plan_index, self.probs.shape[0] - 1)
        return self.probs[p], self.means[p], self.cov_m2[p]

    @staticmethod
    def empty(dt_s: float, future_steps: int) -> PredictedAgents:
        """No predicted agents.

        Args:
            dt_s: step of the (empty) futures.
            future_steps: F.

        Returns:
            A `PredictedAgents` with N = 0.
        """
        return PredictedAgents(
            ids=np.zeros(0, np.int64),
            size_lw=np.zeros((0, 2)),
            probs=np.zeros((1, 0, 1)),
            means=np.zeros((1, 0, 1, future_steps, 2)),
            cov_m2=np.zeros((1, 0, 1, future_steps, 2, 2)),
            dt_s=dt_s,
        )


@dataclass(frozen=True, eq=False)
class TieredPredictions:
    """Both tiers of one planning cycle and what they cost.

    Attributes:
        top: the agents chosen for full (plan-conditional) prediction.
        cheap: every other agent observed now, one prediction shared by all plans (Pp = 1).
        cheap_is_model: (M,) bool, the cheap-tier agent has the model's marginal (else constant velocity).
        rows_conditional: query-head rows (query x predicted agent pairs) spent on conditionals, P * N.
        rows_marginal: query-head rows whose marginals the cheap tier uses (one per model-covered agent).
        rows_select: query-head rows ``select`` computed in all (``Selection.query_rows``: ego marginal,
            MI conditionals, final and context marginals).
        scores: score per scene id (MI in nats, negative distance for ``distance``/``cv``).
        timings_ms: named timings of the provider.
    """

    top: PredictedAgents
    cheap: PredictedAgents
    cheap_is_model: NDArrayBool
    rows_conditional: int = 0
    rows_marginal: int = 0
    rows_select: int = 0
    scores: dict[int, float] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def conditional(self) -> bool:
        """Whether the top tier differs per candidate plan."""
        return self.top.conditional

    def covered_ids(self) -> NDArrayInt:
        """(N + M,) ids of every agent either tier predicts.

        Returns:
            The ids, top tier first.
        """
        return np.concatenate([self.top.ids, self.cheap.ids]).astype(np.int64)

    @staticmethod
    def empty(dt_s: float, future_steps: int) -> TieredPredictions:
        """No agents in either tier (the fallback before any prediction ran).

        Args:
            dt_s: step of the (empty) futures.
            future_steps: F.

        Returns:
            Empty tiers.
        """
        e = PredictedAgents.empty(dt_s, future_steps)
        return TieredPredictions(top=e, cheap=e, cheap_is_model=np.zeros(0, dtype=bool))


class PredictionProvider(Protocol):
    """Anything that predicts the agents of a scene for a set of candidate ego plans."""

    name: str

    def predict(self, scene: Scene, budget: int | None, ego_plans: NDArrayFloat) -> TieredPredictions:
        """Predict every agent observed now, the chosen ones for each plan.

        Args:
            scene: the current scene (ego at ``scene.ego_index``).
            budget: at most this many agents get the top tier; ``None`` puts everyone there.
            ego_plans: (P, F, 2) candidate ego plans, world frame, at the scene's ``dt_s``.

        Returns:
            Both tiers (their futures at the plans' step).
        """
        ...


ProviderFactory = Callable[[str], PredictionProvider]
"""Builds a provider given the cheap tier (`CHEAP_TIERS`)."""
PROVIDERS: dict[str, ProviderFactory] = {}


def register_provider(name: str) -> Callable[[ProviderFactory], ProviderFactory]:
    """Decorator adding a provider factory to `PROVIDERS`.

    Args:
        name: the strategy name used on the command line.

    Returns:
        The decorator (it returns the factory unchanged).
    """

    def deco(factory: ProviderFactory) -> ProviderFactory:
        PROVIDERS[name] = factory
        return factory

    return deco


def make_provider(name: str, cheap: str = DEFAULT_CHEAP_TIER) -> PredictionProvider:
    """Build a registered provider.

    Args:
        name: a key of `PROVIDERS`.
        cheap: the cheap tier, one of `CHEAP_TIERS`.

    Returns:
        The provider.

    Raises:
        KeyError: unknown name (the message lists the known ones).
        ValueError: unknown cheap tier.
        ProviderUnavailableError: the provider's model or runtime is missing.
    """
    if name not in PROVIDERS:
        raise KeyError(f"unknown prediction strategy {name!r}; known: {sorted(PROVIDERS)}")
    if cheap not in CHEAP_TIERS:
        raise ValueError(f"cheap tier: expected one of {CHEAP_TIERS}, got {cheap!r}")
    return PROVIDERS[name](cheap)


def gmm_to_arrays(gmm: Any) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """Probabilities, means and covariances of a ``cbp_prio.gmm.TrajectoryGMM``.

    Args:
        gmm: a TrajectoryGMM with batch shape (...).

    Returns:
        probs (..., K), means (..., K, F, 2), cov_m2 (..., K, F, 2, 2).
    """
    probs = np.asarray(gmm.mode_probs(), dtype=np.float64)
    means = np.asarray(gmm.means, dtype=np.float64)
    cov = np.asarray(gmm.covariance(), dtype=np.float64)
    return probs, means, cov


def observed_others(scene: Scene) -> NDArrayInt:
    """Rows of the agents valid at the current step, the ego excluded.

    Args:
        scene: the scene.

    Returns:
        (A',) int64 row indices.
    """
    valid = np.asarray(scene.current_valid, dtype=bool).copy()
    valid[scene.ego_index] = False
    return np.flatnonzero(valid).astype(np.int64)


def _nearest_agents(scene: Scene, budget: int | None) -> tuple[NDArrayInt, NDArrayInt, dict[int, float]]:
    """Rows of the ``budget`` nearest observed agents, the rest, and -distance scores."""
    idx = observed_others(scene)
    d = np.linalg.norm(scene.current_xy[idx] - scene.current_xy[scene.ego_index], axis=-1)
    order = idx[np.argsort(d, kind="stable")]
    n = order.size if budget is None else max(0, min(budget, order.size))
    scores = {int(scene.ids[i]): -float(dd) for i, dd in zip(idx, d, strict=True)}
    return order[:n], order[n:], scores


def constant_velocity_arrays(
    xy: NDArrayFloat, velocity: NDArrayFloat, heading: NDArrayFloat, future_steps: int, dt_s: float
) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """Single-mode constant-velocity futures with a velocity-aligned covariance.

    The means are those of ``cbp_prio.metrics.constant_velocity_gmm``.

    Args:
        xy: (N, 2) current positions [m].
        velocity: (N, 2) current velocities [m/s].
        heading: (N,) current headings [rad] (orient the covariance of agents that stand still).
        future_steps: F.
        dt_s: step [s].

    Returns:
        probs (N, 1), means (N, 1, F, 2), cov_m2 (N, 1, F, 2, 2).
    """
    from cbp_prio.metrics import constant_velocity_gmm

    t = dt_s * np.arange(1, future_steps + 1)
    means = np.asarray(constant_velocity_gmm(xy, velocity, future_steps, dt_s).means, dtype=np.float64)
    speed = np.linalg.norm(velocity, axis=-1)
    ang = np.where(speed > 0.5, np.arctan2(velocity[:, 1], velocity[:, 0]), heading)
    c, s = np.cos(ang), np.sin(ang)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (N, 2, 2)
    sig_lon = CV_SIGMA0_M + CV_SIGMA_GROWTH_MPS * t
    sig_lat = CV_LATERAL_SIGMA0_M + CV_LATERAL_GROWTH_MPS * t
    diag = np.zeros((future_steps, 2, 2))
    diag[:, 0, 0], diag[:, 1, 1] = sig_lon**2, sig_lat**2
    cov = np.einsum("nij,fjk,nlk->nfil", rot, diag, rot)[:, None]
    return np.ones((xy.shape[0], 1)), means, cov


def _cv_rows(scene: Scene, rows: NDArrayInt, future_steps: int) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    return constant_velocity_arrays(
        scene.current_xy[rows].astype(np.float64),
        scene.history_velocity[rows, -1].astype(np.float64),
        scene.history_heading[rows, -1].astype(np.float64),
        future_steps,
        scene.dt_s,
    )


def cheap_tier(
    scene: Scene,
    top_ids: NDArrayInt,
    future_steps: int,
    marginal_ids: NDArrayInt | None = None,
    marginal: tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat] | None = None,
) -> tuple[PredictedAgents, NDArrayBool]:
    """The cheap tier: every agent observed now that the top tier does not predict.

    Agents in ``marginal_ids`` get the model's marginal, every other one constant velocity (its
    single mode padded with zero-probability copies to the model's K).

    Args:
        scene: the scene.
        top_ids: (N,) ids of the top tier.
        future_steps: F.
        marginal_ids: (M',) ids with a model marginal, aligned with ``marginal``.
        marginal: probs (M', K), means (M', K, F, 2), cov_m2 (M', K, F, 2, 2) world frame.

    Returns:
        The tier (Pp = 1) and the (M,) bool mask of its agents with a model marginal.

    Raises:
        ValueError: ``marginal`` does not match ``marginal_ids`` or the horizon.
    """
    top = {int(i) for i in np.asarray(top_ids).reshape(-1)}
    rows = np.array([r for r in observed_others(scene) if int(scene.ids[r]) not in top], dtype=np.int64)
    ids = scene.ids[rows].astype(np.int64)
    m_ids = np.zeros(0, np.int64) if marginal_ids is None else np.asarray(marginal_ids, dtype=np.int64).reshape(-1)
    k = 1
    if marginal is not None:
        probs_m, means_m, cov_m = marginal
        if probs_m.shape[0] != m_ids.shape[0] or means_m.shape[2] != future_steps:
            raise ValueError(f"cheap tier: marginals of shape {means_m.shape} for {m_ids.shape[0]} ids and "
                             f"F = {future_steps}")
        k = max(1, int(probs_m.shape[1]))
    where = {int(i): j for j, i in enumerate(m_ids)}
    n = rows.shape[0]
    probs = np.zeros((n, k))
    means = np.zeros((n, k, future_steps, 2))
    cov = np.zeros((n, k, future_steps, 2, 2))
    is_model = np.array([int(i) in where for i in ids], dtype=bool)
    if marginal is not None and is_model.any():
        src = np.array([where[int(i)] for i in ids[is_model]], dtype=np.int64)
        probs[is_model], means[is_model], cov[is_model] = probs_m[src], means_m[src], cov_m[src]
    if (~is_model).any():
        p1, m1, c1 = _cv_rows(scene, rows[~is_model], future_steps)
        probs[~is_model, :1] = p1
        means[~is_model] = m1  # broadcast over the K copies
        cov[~is_model] = c1
    tier = PredictedAgents(
        ids=ids, size_lw=scene.size_lw[rows].astype(np.float64), probs=probs[None], means=means[None],
        cov_m2=cov[None], dt_s=scene.dt_s,
    )
    return tier, is_model


@dataclass
class ConstantVelocityProvider:
    """The nearest ``budget`` agents in the top tier, every agent at constant velocity (no model).

    Attributes:
        name: the registry name.
    """

    name: str = "cv"

    def predict(self, scene: Scene, budget: int | None, ego_plans: NDArrayFloat) -> TieredPredictions:
        """Predict every observed agent at constant velocity, the nearest ``budget`` in the top tier.

        Args:
            scene: the current scene.
            budget: top-tier agents at most; ``None`` for all.
            ego_plans: (P, F, 2) candidate plans (only F and the step are used).

        Returns:
            Both tiers, shared by all plans (Pp = 1), no query-head rows.
        """
        t0 = time.perf_counter()
        future_steps = int(ego_plans.shape[1])
        chosen, _, scores = _nearest_agents(scene, budget)
        if chosen.size:
            probs, means, cov = _cv_rows(scene, chosen, future_steps)
            top = PredictedAgents(
                ids=scene.ids[chosen].astype(np.int64), size_lw=scene.size_lw[chosen].astype(np.float64),
                probs=probs[None], means=means[None], cov_m2=cov[None], dt_s=scene.dt_s,
            )
        else:
            top = PredictedAgents.empty(scene.dt_s, future_steps)
        cheap, is_model = cheap_tier(scene, top.ids, future_steps)
        return TieredPredictions(top=top, cheap=cheap, cheap_is_model=is_model, scores=scores,
                                 timings_ms={"predict": 1e3 * (time.perf_counter() - t0)})


@register_provider("cv")
def _cv_provider(cheap: str) -> PredictionProvider:
    return ConstantVelocityProvider()


@dataclass
class CbpProvider:
    """``cbp_prio.select`` with a strategy, one batched ``predict_conditional``, and the cheap tier.

    Attributes:
        strategy: the selection strategy passed to ``cbp_prio.select`` ("mi", "distance", "hybrid").
        predict_all: ignore the budget and predict every agent the model sees conditionally.
        cheap_only: ignore the budget and predict no agent conditionally (the budget-0 baseline).
        cheap: the cheap tier of the agents not predicted conditionally (`CHEAP_TIERS`).
        name: the registry name.
        use_plans: pass the planner's candidate plans to ``cbp_prio.select`` (``plans=``), so that a
            plan-aware strategy (``reacts``, ``combined``) ranks the agents by how much *these* plans move them.
    """

    strategy: str
    predict_all: bool = False
    cheap_only: bool = False
    cheap: str = DEFAULT_CHEAP_TIER
    name: str = ""
    use_plans: bool = False

    def __post_init__(self) -> None:
        if self.cheap not in CHEAP_TIERS:
            raise ValueError(f"cheap tier: expected one of {CHEAP_TIERS}, got {self.cheap!r}")
        try:
            import cbp_prio
            from cbp_prio.runtime import Predictor
            from cbp_prio.selection import SelectionConfig

            # the cheap tier's marginals come with select's own call (free for mi/hybrid, one call for distance)
            self._config = SelectionConfig(context_marginals=self.cheap == "marginal")
            self._select = cbp_prio.select
            self._predict_conditional = cbp_prio.predict_conditional
            self._predictor = Predictor.default()
            self.version = f"{self._predictor.model_version}"
            if self.strategy in ("mi", "hybrid", "combined") and not (self.predict_all or self.cheap_only):
                # the MI's settings decide the selection too: episodes of another MI are not reused
                c = self._config
                self.version += f"+mi={c.mi_reference},top{c.top_modes},kl{c.kl_stride}"
            for key in ("combiner", "fast_scorer"):  # so are the learned parts the strategy ranks by
                entry = self._predictor.manifest.extra_graphs.get(key)
                if self.strategy in ("combined", "fast") and entry is not None:
                    self.version += f"+{key}={str(entry.get('sha256', ''))[:12]}"
            if self.use_plans:
                self.version += "+plans"
        except Exception as exc:  # noqa: BLE001 - any missing piece makes the strategy unavailable
            raise ProviderUnavailableError(
                f"strategy {self.name or self.strategy!r} needs cbp_prio.select and "
                f"cbp_prio.predict_conditional (the ONNX runtime): {exc}"
            ) from exc
        if not self.name:
            self.name = "all" if self.predict_all else ("cheap" if self.cheap_only else self.strategy)

    def _budget(self, scene: Scene, budget: int | None) -> int:
        if self.cheap_only:
            return 0
        return scene.num_agents if (budget is None or self.predict_all) else int(budget)

    def predict(self, scene: Scene, budget: int | None, ego_plans: NDArrayFloat) -> TieredPredictions:
        """Select agents, predict them given every candidate plan, and the others cheaply.

        Args:
            scene: the current scene.
            budget: top-tier agents at most; ``None`` (or ``predict_all``) for all.
            ego_plans: (P, F, 2) candidate ego plans, world frame.

        Returns:
            Both tiers; the top tier conditional (Pp = P) unless it is empty.
        """
        future_steps = int(ego_plans.shape[1])
        t0 = time.perf_counter()
        plans = np.asarray(ego_plans, dtype=np.float64) if self.use_plans else None
        selection = self._select(scene, self._budget(scene, budget), strategy=self.strategy,
                                 predictor=self._predictor, config=self._config, plans=plans)
        t1 = time.perf_counter()
        ids = np.asarray(selection.selected_ids, dtype=np.int64)
        scores = {int(k): float(v) for k, v in dict(selection.scores).items()}
        top = PredictedAgents.empty(scene.dt_s, future_steps)
        if ids.size:
            gmm = self._predict_conditional(scene, selection, np.asarray(ego_plans, dtype=np.float64),
                                            self._predictor)
            probs, means, cov = gmm_to_arrays(gmm)
            rows = np.array([scene.index_of(int(i)) for i in ids], dtype=np.int64)
            top = PredictedAgents(ids=ids, size_lw=scene.size_lw[rows].astype(np.float64), probs=probs,
                                  means=means, cov_m2=cov, dt_s=scene.dt_s)
        t2 = time.perf_counter()
        context = np.asarray(selection.context_ids, dtype=np.int64)
        marginal = None
        if self.cheap == "marginal" and context.size and selection.context_marginals is not None:
            marginal = gmm_to_arrays(selection.context_marginals)  # from select's own call
        cheap, is_model = cheap_tier(scene, ids, future_steps, context if marginal is not None else None, marginal)
        t3 = time.perf_counter()
        timings = {"select": 1e3 * (t1 - t0), "predict_conditional": 1e3 * (t2 - t1), "cheap": 1e3 * (t3 - t2)}
        timings.update({f"select.{k}": float(v) for k, v in dict(selection.timings_ms).items()})
        return TieredPredictions(
            top=top, cheap=cheap, cheap_is_model=is_model,
            rows_conditional=int(ego_plans.shape[0] * ids.size) if ids.size else 0,
            rows_marginal=int(is_model.sum()), rows_select=int(sum(dict(selection.query_rows).values())),
            scores=scores, timings_ms=timings,
        )


@register_provider("mi")
def _mi_provider(cheap: str) -> PredictionProvider:
    return CbpProvider(strategy="mi", cheap=cheap, name="mi")


@register_provider("distance")
def _distance_provider(cheap: str) -> PredictionProvider:
    return CbpProvider(strategy="distance", cheap=cheap, name="distance")


@register_provider("hybrid")
def _hybrid_provider(cheap: str) -> PredictionProvider:
    return CbpProvider(strategy="hybrid", cheap=cheap, name="hybrid")


@register_provider("combined")
def _combined_provider(cheap: str) -> PredictionProvider:
    return CbpProvider(strategy="combined", cheap=cheap, name="combined")


@register_provider("combined-plans")
def _combined_plans_provider(cheap: str) -> PredictionProvider:
    return CbpProvider(strategy="combined", cheap=cheap, name="combined-plans", use_plans=True)


@register_provider("fast")
def _fast_provider(cheap: str) -> PredictionProvider:
    return CbpProvider(strategy="fast", cheap=cheap, name="fast")


@register_provider("all")
def _all_provider(cheap: str) -> PredictionProvider:
    return CbpProvider(strategy="distance", predict_all=True, cheap=cheap, name="all")


@register_provider("cheap")
def _cheap_provider(cheap: str) -> PredictionProvider:
    return CbpProvider(strategy="distance", cheap_only=True, cheap=cheap, name="cheap")
