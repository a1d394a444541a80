"""Prediction providers: one small protocol in front of every way the planner gets agent futures.

A provider takes the current `Scene`, a budget and the candidate ego plans and returns
`PredictedAgents`: for the N agents chosen for prediction, per candidate plan (or one set shared by
all plans), K modes with probabilities, mean positions and a 2x2 position covariance per step.

Providers live in a registry (`PROVIDERS`, `register_provider`, `make_provider`), so the closed loop
never matches strategy strings:

- ``cv``: the nearest ``budget`` agents, one constant-velocity mode each (no model needed): the
  means of ``cbp_prio.metrics.constant_velocity_gmm``, with a covariance aligned with the velocity
  (along-track sigma ``0.5 + 0.5 t`` m, cross-track ``0.3 + 0.1 t`` m: a car keeps its lane far
  better than its speed);
- ``distance``, ``mi``: ``cbp_prio.select`` with that strategy, then ``cbp_prio.predict_conditional``
  for all candidate plans in one batched call;
- ``all``: every agent predicted by the model (budget ignored).

Shapes: P candidate plans, N predicted agents, K modes, F future steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayInt
from cbp_prio.scene import Scene

CV_SIGMA0_M: Final = 0.5
"""Along-track standard deviation of the constant-velocity prediction at t = 0."""
CV_SIGMA_GROWTH_MPS: Final = 0.5
"""Growth of that standard deviation per second of horizon."""
CV_LATERAL_SIGMA0_M: Final = 0.3
"""Cross-track standard deviation at t = 0."""
CV_LATERAL_GROWTH_MPS: Final = 0.1
"""Growth of the cross-track standard deviation per second."""


class ProviderUnavailableError(RuntimeError):
    """A provider's dependencies (the ONNX model, ``cbp_prio.select``) are not available."""


@dataclass(frozen=True, eq=False)
class PredictedAgents:
    """Futures of the predicted agents, per candidate plan or shared by all plans.

    Attributes:
        ids: (N,) int64 ids of the predicted agents.
        size_lw: (N, 2) length and width [m].
        probs: (Pp, N, K) mode probabilities; Pp is P (conditional) or 1 (shared by all plans).
        means: (Pp, N, K, F, 2) world-frame mean positions [m] at ``dt_s`` steps from now.
        cov_m2: (Pp, N, K, F, 2, 2) position covariance [m^2].
        dt_s: step of ``means``.
        context_ids: ids in the scene that were not predicted.
        scores: score per scene id (MI in nats, negative distance for ``cv``).
        timings_ms: named timings of the provider.
    """

    ids: NDArrayInt
    size_lw: NDArrayFloat
    probs: NDArrayFloat
    means: NDArrayFloat
    cov_m2: NDArrayFloat
    dt_s: float
    context_ids: NDArrayInt = field(default_factory=lambda: np.zeros(0, np.int64))
    scores: dict[int, float] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)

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


class PredictionProvider(Protocol):
    """Anything that predicts the agents of a scene for a set of candidate ego plans."""

    name: str

    def predict(self, scene: Scene, budget: int | None, ego_plans: NDArrayFloat) -> PredictedAgents:
        """Predict the chosen agents.

        Args:
            scene: the current scene (ego at ``scene.ego_index``).
            budget: at most this many agents are predicted; ``None`` predicts everyone.
            ego_plans: (P, F, 2) candidate ego plans, world frame, at the scene's ``dt_s``.

        Returns:
            The predicted agents (their futures at the plans' step).
        """
        ...


ProviderFactory = Callable[[], PredictionProvider]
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


def make_provider(name: str) -> PredictionProvider:
    """Build a registered provider.

    Args:
        name: a key of `PROVIDERS`.

    Returns:
        The provider.

    Raises:
        KeyError: unknown name (the message lists the known ones).
        ProviderUnavailableError: the provider's model or runtime is missing.
    """
    if name not in PROVIDERS:
        raise KeyError(f"unknown prediction strategy {name!r}; known: {sorted(PROVIDERS)}")
    return PROVIDERS[name]()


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


def _nearest_agents(scene: Scene, budget: int | None) -> tuple[NDArrayInt, NDArrayInt, dict[int, float]]:
    """Indices of the ``budget`` nearest valid non-ego agents, the rest, and -distance scores."""
    valid = scene.current_valid.copy()
    valid[scene.ego_index] = False
    idx = np.flatnonzero(valid)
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


@register_provider("cv")
@dataclass
class ConstantVelocityProvider:
    """The nearest ``budget`` agents, each with one constant-velocity mode (no model)."""

    name: str = "cv"

    def predict(self, scene: Scene, budget: int | None, ego_plans: NDArrayFloat) -> PredictedAgents:
        """Predict the nearest agents at constant velocity.

        Args:
            scene: the current scene.
            budget: agents predicted at most; ``None`` for all.
            ego_plans: (P, F, 2) candidate plans (only F and the step are used).

        Returns:
            Futures shared by all plans (Pp = 1).
        """
        t0 = time.perf_counter()
        future_steps = int(ego_plans.shape[1])
        chosen, rest, scores = _nearest_agents(scene, budget)
        if chosen.size == 0:
            return PredictedAgents.empty(scene.dt_s, future_steps)
        probs, means, cov = constant_velocity_arrays(
            scene.current_xy[chosen].astype(np.float64),
            scene.history_velocity[chosen, -1].astype(np.float64),
            scene.history_heading[chosen, -1].astype(np.float64),
            future_steps,
            scene.dt_s,
        )
        return PredictedAgents(
            ids=scene.ids[chosen].astype(np.int64),
            size_lw=scene.size_lw[chosen].astype(np.float64),
            probs=probs[None],
            means=means[None],
            cov_m2=cov[None],
            dt_s=scene.dt_s,
            context_ids=scene.ids[rest].astype(np.int64),
            scores=scores,
            timings_ms={"predict": 1e3 * (time.perf_counter() - t0)},
        )


@dataclass
class CbpProvider:
    """``cbp_prio.select`` with a strategy, then one batched ``cbp_prio.predict_conditional``.

    Attributes:
        strategy: the selection strategy passed to ``cbp_prio.select`` ("mi", "distance").
        predict_all: ignore the budget and predict every agent.
        name: the registry name.
    """

    strategy: str
    predict_all: bool = False
    name: str = ""

    def __post_init__(self) -> None:
        try:
            import cbp_prio
            from cbp_prio.runtime import Predictor

            self._select = cbp_prio.select
            self._predict_conditional = cbp_prio.predict_conditional
            self._predictor = Predictor.default()
            self.version = f"{self._predictor.model_version}"
        except Exception as exc:  # noqa: BLE001 - any missing piece makes the strategy unavailable
            raise ProviderUnavailableError(
                f"strategy {self.name or self.strategy!r} needs cbp_prio.select and "
                f"cbp_prio.predict_conditional (the ONNX runtime): {exc}"
            ) from exc
        if not self.name:
            self.name = "all" if self.predict_all else self.strategy

    def predict(self, scene: Scene, budget: int | None, ego_plans: NDArrayFloat) -> PredictedAgents:
        """Select agents and predict them conditioned on every candidate plan.

        Args:
            scene: the current scene.
            budget: agents predicted at most; ``None`` (or ``predict_all``) for all.
            ego_plans: (P, F, 2) candidate ego plans, world frame.

        Returns:
            Conditional futures (Pp = P).
        """
        future_steps = int(ego_plans.shape[1])
        n_budget = scene.num_agents if (budget is None or self.predict_all) else int(budget)
        t0 = time.perf_counter()
        selection = self._select(scene, n_budget, strategy=self.strategy, predictor=self._predictor)
        t1 = time.perf_counter()
        ids = np.asarray(selection.selected_ids, dtype=np.int64)
        context = np.asarray(getattr(selection, "context_ids", np.zeros(0)), dtype=np.int64)
        scores = {int(k): float(v) for k, v in dict(getattr(selection, "scores", {})).items()}
        if ids.size == 0:
            out = PredictedAgents.empty(scene.dt_s, future_steps)
            return PredictedAgents(**{**out.__dict__, "context_ids": context, "scores": scores})
        gmm = self._predict_conditional(scene, selection, np.asarray(ego_plans, dtype=np.float64), self._predictor)
        t2 = time.perf_counter()
        probs, means, cov = gmm_to_arrays(gmm)
        rows = np.array([scene.index_of(int(i)) for i in ids], dtype=np.int64)
        timings = {"select": 1e3 * (t1 - t0), "predict_conditional": 1e3 * (t2 - t1)}
        timings.update({f"select.{k}": float(v) for k, v in dict(getattr(selection, "timings_ms", {})).items()})
        return PredictedAgents(
            ids=ids,
            size_lw=scene.size_lw[rows].astype(np.float64),
            probs=probs,
            means=means,
            cov_m2=cov,
            dt_s=scene.dt_s,
            context_ids=context,
            scores=scores,
            timings_ms=timings,
        )


@register_provider("mi")
def _mi_provider() -> PredictionProvider:
    return CbpProvider(strategy="mi", name="mi")


@register_provider("distance")
def _distance_provider() -> PredictionProvider:
    return CbpProvider(strategy="distance", name="distance")


@register_provider("all")
def _all_provider() -> PredictionProvider:
    return CbpProvider(strategy="distance", predict_all=True, name="all")
