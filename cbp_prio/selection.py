"""Budgeted agent selection for a planner: `select`, `predict_conditional`, `influence` (numpy + onnxruntime).

``select(scene, budget)`` scores every agent the model sees and predicts the ``budget`` best in
full, all others staying in the scene as context. The default strategy ``"mi"`` is the paper's
interactivity score (Method section), with the ego as query agent:

1. one marginal query-head call predicting the ego and every candidate (`Predictor.marginal`); the
   ego's top-6 marginal modes become the conditional queries, weighted by their renormalised
   probabilities (`Predictor.mode_queries`);
2. one query-head call with Q = 1 + 6 rows predicting all candidates
   (`Predictor.conditional_and_marginal`): row 0 marginal, rows 1..6 conditioned on the ego
   following each mode. Taking the candidates' marginals from row 0 (same
   predicted set as the conditionals) means a KL measures the effect of the ego's plan only, not the
   removal of the ego from the predicted set (which the GNN refinement would otherwise register);
3. ``MI_n = sum_q w_q KL[p(S^n | s_q) || p(S^n)]`` per candidate
   (`cbp_prio.interactivity.mutual_information`, its default estimator, seeded: deterministic);
4. one marginal call predicting only the selected agents, returned in the world frame.

With ``SelectionConfig.fast`` (the default) the KL in step 3 is the closed-form variational
approximation over all F steps, and when the models folder has the fused select graph
(``graphs.select``, `cbp_prio.fast_select`) steps 1-4 and the encoder are ONE onnxruntime run
(``timings_ms["fused"]``); ``SelectionConfig.reference()`` is the sampled full-precision estimate
(``stratified_cv``, 16 samples) on the staged calls. Their agreement is measured in docs/runtime.md.

Strategies live in a registry (`STRATEGIES`, `register_strategy`): ``mi``, ``distance`` (the
nearest agents now, the usual heuristic), ``hybrid`` (agents that come within
``SelectionConfig.hybrid_radius_m`` of the ego's most likely marginal mode at the same time step,
closest first, then the rest by MI), and the two directions of influence of `cbp_prio.pair_scores`:
``reacts`` (the largest KL of an agent's prediction given one of the ego's maneuvers, or of the
planner's own ``plans``, from its marginal) and ``affects`` (how far removing the agent moves the ego's
marginal, for the ``SelectionConfig.pair.removal_limit`` nearest) and ``affects_plan`` (the largest KL of
the ego's prediction given one of the agent's own maneuvers: keep, hard brake, accelerate). ``fast`` ranks by
the folder's distilled fast scorer (`cbp_prio.fast_scorer`: ``combined`` predicted from the encoder's embeddings and
the pair geometry, no conditional decoding). ``combined`` ranks by the models
folder's learned combiner (`cbp_prio.combiner`: P(the agent reacts to or affects the ego) from both
directions and the pair geometry, fitted on training-network counterfactual labels; no MI, which adds
nothing to it); it is the
exact scorer (`exact_strategy`) and ``fast`` its distillation. The default (`default_strategy`) is
``fast`` where the folder has both, ``combined`` when the call passes ``plans`` (only it ranks by them),
``combined`` for a folder without a fast scorer and ``mi`` for one without a combiner.

Agents not valid at the current step are never selected (``invalid_ids``); agents beyond the model's
agent cap are never seen (``dropped_ids``). An ego-only scene returns an empty selection without
running a graph. Every structural problem raises `SceneError` before inference.

Shapes: A agents kept (ego first), C = A - 1 candidates, Q queries, P ego plans, N selected agents,
K modes, F future steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayInt
from cbp_prio.config import FAST_KL_STRIDE, MI_REFERENCE, TOP_MODES
from cbp_prio.fast_scorer import fast_inputs
from cbp_prio.fast_select import KL_NAME, FusedResult
from cbp_prio.features import SceneFeatures, stack_features
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.interactivity import (
    DEFAULT_ESTIMATOR,
    DEFAULT_NUM_SAMPLES,
    ESTIMATORS,
    MI_REFERENCES,
    kl_matrix,
    kl_step_indices,
    mutual_information,
    query_mixture,
)
from cbp_prio.maneuvers import AGENT_MANEUVERS
from cbp_prio.pair_scores import PairScoreConfig, PairSignals, pair_geometry, pair_signals
from cbp_prio.runtime import EncodedScene, Predictor, check_trajectories
from cbp_prio.scene import Scene, SceneError

TIMING_KEYS: Final = (
    "features", "encode", "fused", "ego_marginal", "conditionals", "mi", "signals", "final", "context", "total"
)
"""Keys of `Selection.timings_ms`: ``features`` the numpy features (`Predictor.features`), ``encode`` the
encoder graph and its inputs (with the fused graph: only its inputs), ``fused`` the one run of the fused
graph, ``signals`` the pair scores of `cbp_prio.pair_scores` (plan KLs and removals); stages a call does not
run are 0."""
ROW_KEYS: Final = ("ego_marginal", "conditionals", "plans", "removals", "final", "context")
"""Keys of `Selection.query_rows` (``plans``: the plan-conditional rows of the pair scores, the ego's plans and
the candidates' own maneuvers, ``removals``: one
encoder run and one ego row per removed agent; ``context``: the extra call of
`SelectionConfig.context_marginals`)."""
DEFAULT_STRATEGY: Final = "fast"
"""The strategy `select` uses unless told otherwise, when the models folder has a combiner and a fast scorer and
the call passes no ``plans`` (`default_strategy`)."""
EXACT_STRATEGY: Final = "combined"
"""The scorer `fast` is distilled from and measured against (`exact_strategy`)."""
FUSED_STRATEGIES: Final = ("mi", "hybrid")
"""Strategies the fused select graph serves (`SelectionConfig.fast`)."""


@dataclass(frozen=True)
class SelectionConfig:
    """Knobs of `select` (defaults per the paper).

    Attributes:
        top_modes: ego marginal modes used as conditional queries (6).
        num_samples: samples per KL estimate.
        estimator: KL estimator name (`cbp_prio.interactivity.ESTIMATORS`).
        hybrid_radius_m: ``hybrid`` gives priority to agents whose most likely marginal mode comes
            this close to the ego's most likely mode at the same time step (current step included).
        fast: the fast MI (default): the closed-form variational KL over the steps of ``kl_stride``
            (`cbp_prio.interactivity` ``"variational"``), computed with everything else of
            ``mi``/``hybrid`` in ONE run of the models folder's fused select graph
            (`cbp_prio.fast_select`); a folder without that graph runs the same estimator on the
            staged graph calls. False: the reference estimate, ``estimator`` with ``num_samples``
            samples, on the staged calls (`reference`). Agreement of the two: docs/runtime.md.
        context_marginals: always fill `Selection.context_marginals`, with one extra marginal call
            when the strategy did not predict every agent already (``distance``). False: filled only
            when free (``mi``, ``hybrid``: sliced from the all-agents marginal they compute).
        mi_reference: what the conditionals are compared with (`cbp_prio.interactivity.MI_REFERENCES`):
            ``"query_mixture"`` (default, `cbp_prio.config.MI_REFERENCE`), the conditionals averaged
            over the ego's modes (`cbp_prio.interactivity.query_mixture`: the marginal that the model's
            conditionals and the ego's mode probabilities imply, so the score is the exact MI of the
            ego's mode and the target, 0 for a target no ego mode moves), or ``"marginal"``, the model's
            marginal head (the paper's Eq. 3 read literally; it adds the two heads' disagreement to
            every score). The fused graph serves the reference its metadata records.
        kl_stride: the fast MI's KL uses every ``kl_stride``-th future step, ending at the horizon
            (`cbp_prio.interactivity.kl_step_indices`; default 4, `cbp_prio.config.FAST_KL_STRIDE`;
            1: all F steps). A KL over a subset of the steps is the KL of the step marginals, a lower
            bound of the full one, and ranks alike (measured: docs/runtime.md); the fused graph serves
            the stride its metadata records. The reference ignores it (all steps).
        pair: the knobs of the pair scores behind ``reacts``, ``affects`` and ``combined``
            (`cbp_prio.pair_scores.PairScoreConfig`: maneuvers, KL stride, how many nearest agents are
            removed).
        combined_removals: ``combined`` also computes the removal effect (``pair.removal_limit`` encoder
            runs). Off by default: in the combiner's cross-validation on training networks the removal
            inputs added nothing (``reports/causal/combiner_fit.json``, ablation ``without_removal``), and
            the combiner is fitted with them at 0 (`cbp_prio.causal.fit_combiner`). The ``affects``
            strategy always computes it.

    Raises:
        ValueError: an unknown ``estimator`` or ``mi_reference``, or counts below 1.
    """

    top_modes: int = TOP_MODES
    num_samples: int = DEFAULT_NUM_SAMPLES
    estimator: str = DEFAULT_ESTIMATOR
    hybrid_radius_m: float = 3.0
    fast: bool = True
    context_marginals: bool = False
    mi_reference: str = MI_REFERENCE
    kl_stride: int = FAST_KL_STRIDE
    pair: PairScoreConfig = field(default_factory=PairScoreConfig)
    combined_removals: bool = False

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"SelectionConfig.estimator: expected one of {sorted(ESTIMATORS)}, got {self.estimator!r}")
        if self.mi_reference not in MI_REFERENCES:
            raise ValueError(
                f"SelectionConfig.mi_reference: expected one of {MI_REFERENCES}, got {self.mi_reference!r}"
            )
        if self.top_modes < 1 or self.num_samples < 1 or self.kl_stride < 1:
            raise ValueError(f"SelectionConfig: top_modes, num_samples and kl_stride must be >= 1, got "
                             f"{self.top_modes}, {self.num_samples} and {self.kl_stride}")

    @staticmethod
    def reference() -> SelectionConfig:
        """The full-precision estimator: ``stratified_cv`` with 16 samples over all F steps, staged calls.

        Returns:
            The config.
        """
        return SelectionConfig(num_samples=DEFAULT_NUM_SAMPLES, estimator=DEFAULT_ESTIMATOR, fast=False)


@dataclass(frozen=True, eq=False)
class Selection:
    """The result of `select` (DESIGN.md, "Contracts").

    Attributes:
        selected_ids: (N,) int64 ids chosen for full prediction, best first (N <= budget, no ego).
        context_ids: (M,) int64 ids the model sees as context but does not predict.
        invalid_ids: (M,) int64 ids not valid at the current step (never selected).
        dropped_ids: (M,) int64 ids valid now but beyond the model's agent cap.
        scores: id -> score of every candidate (MI in nats for ``mi``/``hybrid``, minus the current
            distance in metres for ``distance``; higher = more important).
        strategy: the strategy used.
        budget: the budget asked for.
        marginals: world-frame marginal mixtures of batch (N,), aligned with ``selected_ids``.
        timings_ms: stage -> milliseconds (`TIMING_KEYS`).
        ego_id: the ego's id.
        seed: the seed of the MI estimate.
        model_version: the predictor's model version.
        context_marginals: world-frame marginals of batch (M,), aligned with ``context_ids``, predicted
            with every kept agent in the predicted set (the planner's cheap tier); None when not computed
            (see `SelectionConfig.context_marginals`).
        query_rows: stage -> query-head rows (queries x predicted agents) that stage computed
            (`ROW_KEYS`; inside the fused graph too), the model-side cost of the call.
    """

    selected_ids: NDArrayInt
    context_ids: NDArrayInt
    invalid_ids: NDArrayInt
    dropped_ids: NDArrayInt
    scores: Mapping[int, float]
    strategy: str
    budget: int
    marginals: TrajectoryGMM
    timings_ms: Mapping[str, float]
    ego_id: int
    seed: int = 0
    model_version: str = ""
    context_marginals: TrajectoryGMM | None = field(default=None, repr=False, compare=False)
    query_rows: Mapping[str, int] = field(default_factory=dict)
    encoded: EncodedScene | None = field(default=None, repr=False, compare=False)
    """The encoding `select` ran on (reused by `predict_conditional` for the same scene)."""

    def __repr__(self) -> str:
        sel = ", ".join(f"{int(i)}: {self.scores.get(int(i), float('nan')):.3g}" for i in self.selected_ids)
        return (
            f"Selection(strategy={self.strategy!r}, budget={self.budget}, selected={{{sel}}}, "
            f"context={len(self.context_ids)}, invalid={len(self.invalid_ids)}, "
            f"dropped={len(self.dropped_ids)}, "
            f"total_ms={self.timings_ms.get('total', 0.0):.2f})"
        )

    def to_dict(self, with_marginals: bool = True) -> dict[str, Any]:
        """JSON-ready dict.

        Args:
            with_marginals: include the marginal mixtures (nested lists, (N, K, F, 2) means etc.).

        Returns:
            Ids as lists, scores keyed by id string, timings, and optionally the marginals.
        """
        out: dict[str, Any] = {
            "strategy": self.strategy,
            "budget": self.budget,
            "ego_id": self.ego_id,
            "selected_ids": [int(i) for i in self.selected_ids],
            "context_ids": [int(i) for i in self.context_ids],
            "invalid_ids": [int(i) for i in self.invalid_ids],
            "dropped_ids": [int(i) for i in self.dropped_ids],
            "scores": {str(k): float(v) for k, v in self.scores.items()},
            "timings_ms": {k: float(v) for k, v in self.timings_ms.items()},
            "query_rows": {k: int(v) for k, v in self.query_rows.items()},
            "seed": self.seed,
            "model_version": self.model_version,
        }
        if with_marginals:
            out["marginals"] = self.marginals.to_dict()
        return out


# ---------------------------------------------------------------------- strategy context
class _Context:
    """Per-call state shared by the strategies; the model calls they need run lazily, once, timed."""

    def __init__(
        self,
        predictor: Predictor,
        encoded: EncodedScene,
        config: SelectionConfig,
        seed: int,
        timings: dict[str, float],
        marginal: TrajectoryGMM | None = None,
        mi: NDArrayFloat | None = None,
        plans_xy_ego: NDArrayFloat | None = None,
    ) -> None:
        self.plans_xy_ego = plans_xy_ego  # the planner's own ego plans (ego frame), None: the maneuvers
        self._signals: PairSignals | None = None
        self._signal_parts = dict.fromkeys(("removal", "ego_plans", "agent_plans"), False)  # computed so far
        self.predictor = predictor
        self.encoded = encoded
        self.config = config
        self.seed = seed
        self.timings = timings
        self.candidates = np.arange(1, encoded.num_agents, dtype=np.int64)  # agent-axis indices
        self._marginal = marginal  # given when the fused graph computed them
        self._mi = mi
        self.rows = dict.fromkeys(ROW_KEYS, 0)
        if marginal is not None:
            self.rows["ego_marginal"] = encoded.num_agents
        if mi is not None:
            self.rows["conditionals"] = (1 + min(config.top_modes, predictor.num_modes)) * len(self.candidates)

    def distance_m(self) -> NDArrayFloat:
        """(C,) current distance of each candidate to the ego [m]."""
        xy = self.encoded.features.agent_xy.astype(np.float64)
        return np.asarray(np.linalg.norm(xy[self.candidates] - xy[0], axis=-1))

    def peek_marginal(self) -> TrajectoryGMM | None:
        """The all-agents marginal if a stage has computed it, else None (no call)."""
        return self._marginal

    def marginal(self) -> TrajectoryGMM:
        """(A,) ego-frame marginals of the ego (index 0) and every candidate, one query-head call."""
        if self._marginal is None:
            t0 = time.perf_counter()
            self._marginal = self.predictor.marginal(self.encoded)
            self.timings["ego_marginal"] += _ms(t0)
            self.rows["ego_marginal"] += self.encoded.num_agents
        return self._marginal

    def signals(self, removal: bool = False, ego_plans: bool = False, agent_plans: bool = False) -> PairSignals:
        """Both directions of influence and the pair geometry of every candidate (`cbp_prio.pair_scores`).

        Only the parts asked for are computed (the others are 0); a later call asking for a part not yet
        computed recomputes with the union of the parts (its rows are counted again). A strategy asks once.

        Args:
            removal: the removal effect (``pair.removal_limit`` encoder runs).
            ego_plans: the KLs of every candidate given the ego's plans (one query-head call).
            agent_plans: the KLs of the ego given every candidate's own maneuvers (one query-head call).
        """
        want = {"removal": removal, "ego_plans": ego_plans, "agent_plans": agent_plans}
        have = self._signal_parts
        if self._signals is None or any(on and not have[k] for k, on in want.items()):
            parts = {k: on or have[k] for k, on in want.items()}
            t0 = time.perf_counter()
            sig = pair_signals(self.predictor, self.encoded, self.config.pair, self.plans_xy_ego,
                               with_removal=parts["removal"], with_ego_plans=parts["ego_plans"],
                               with_agent_plans=parts["agent_plans"])
            self.timings["signals"] += _ms(t0)
            C = len(self.candidates)
            if parts["ego_plans"]:
                self.rows["plans"] += (1 + len(sig.plan_names)) * C
            if parts["agent_plans"]:
                self.rows["plans"] += 1 + sig.agent_plan_kl.size
            if parts["removal"]:
                self.rows["removals"] += min(self.config.pair.removal_limit, C)
            self._signals, self._signal_parts = sig, parts
        return self._signals

    def mutual_information(self) -> NDArrayFloat:
        """(C,) MI between the ego's and each candidate's future [nats]."""
        if self._mi is None:
            ego = self.predictor.mode_queries(self.encoded, 0, self.config.top_modes, marginal=self.marginal()[0])
            t0 = time.perf_counter()
            out = self.predictor.conditional_and_marginal(self.encoded, 0, ego.xy, self.candidates)
            self.timings["conditionals"] += _ms(t0)
            self.rows["conditionals"] += (1 + ego.xy.shape[0]) * len(self.candidates)
            t0 = time.perf_counter()
            rng = np.random.default_rng(self.seed)
            estimator = KL_NAME if self.config.fast else self.config.estimator
            conditional = out.conditional
            reference = (query_mixture(ego.weights, conditional) if self.config.mi_reference == "query_mixture"
                         else out.marginal)
            if self.config.fast and self.config.kl_stride > 1:
                steps = kl_step_indices(conditional.num_steps, self.config.kl_stride)
                conditional, reference = conditional.at_steps(steps), reference.at_steps(steps)
            self._mi = mutual_information(
                ego.weights, conditional, reference, self.config.num_samples, rng, estimator
            )
            self.timings["mi"] += _ms(t0)
        return self._mi


StrategyFn = Callable[[_Context], tuple[NDArrayInt, NDArrayFloat]]
"""A strategy: context -> (candidate positions best first (C,), scores (C,), higher = more important)."""

STRATEGIES: dict[str, StrategyFn] = {}
"""Selection strategies by name (`register_strategy`)."""


def register_strategy(name: str) -> Callable[[StrategyFn], StrategyFn]:
    """Decorator adding a strategy to `STRATEGIES`.

    Args:
        name: the strategy's name (``select(..., strategy=name)``).

    Returns:
        The decorator (returns the function unchanged).
    """

    def add(fn: StrategyFn) -> StrategyFn:
        STRATEGIES[name] = fn
        return fn

    return add


def _rank(scores: NDArrayFloat, tie: NDArrayFloat) -> NDArrayInt:
    """Positions by descending score, ties broken by ascending ``tie`` (distance)."""
    return np.lexsort((tie, -scores)).astype(np.int64)


@register_strategy("mi")
def _mi_strategy(ctx: _Context) -> tuple[NDArrayInt, NDArrayFloat]:
    mi = ctx.mutual_information()
    return _rank(mi, ctx.distance_m()), mi


@register_strategy("reacts")
def _reacts_strategy(ctx: _Context) -> tuple[NDArrayInt, NDArrayFloat]:
    score = ctx.signals(ego_plans=True).reacts
    return _rank(score, ctx.distance_m()), score


@register_strategy("affects")
def _affects_strategy(ctx: _Context) -> tuple[NDArrayInt, NDArrayFloat]:
    score = ctx.signals(removal=True).affects
    return _rank(score, ctx.distance_m()), score


@register_strategy("affects_plan")
def _affects_plan_strategy(ctx: _Context) -> tuple[NDArrayInt, NDArrayFloat]:
    score = ctx.signals(agent_plans=True).affects_plan
    return _rank(score, ctx.distance_m()), score


MODEL_PARTS: Final[Mapping[str, tuple[str, str]]] = {
    "combined": ("combiner", "a combiner (graphs.combiner; `cbp-prio fit-combiner`); this one has none: use 'mi'"),
    "fast": ("fast_scorer", "a fast scorer (graphs.fast_scorer; `cbp-prio fit-fast`); this one has none"),
}
"""Strategies that need a part of the models folder: strategy -> (`Predictor` attribute, what to say it lacks)."""


def _model_part(predictor: Predictor, strategy: str) -> Any:
    """The models-folder part ``strategy`` needs (`MODEL_PARTS`).

    Raises:
        ValueError: the folder has none.
    """
    attribute, what = MODEL_PARTS[strategy]
    part = getattr(predictor, attribute)
    if part is None:
        raise ValueError(f"strategy {strategy!r} needs a models folder with {what}")
    return part


@register_strategy("combined")
def _combined_strategy(ctx: _Context) -> tuple[NDArrayInt, NDArrayFloat]:
    combiner = _model_part(ctx.predictor, "combined")
    sig = ctx.signals(removal=ctx.config.combined_removals, ego_plans=True, agent_plans=True)
    score = combiner.logit(combined_inputs(sig))
    return _rank(score, ctx.distance_m()), score


@register_strategy("fast")
def _fast_strategy(ctx: _Context) -> tuple[NDArrayInt, NDArrayFloat]:
    scorer = _model_part(ctx.predictor, "fast")
    t0 = time.perf_counter()
    x = fast_inputs(ctx.encoded.agent_emb[0], pair_geometry(ctx.encoded, ctx.candidates))
    score = scorer.score_of(x)
    ctx.timings["signals"] += _ms(t0)
    return _rank(score, ctx.distance_m()), score


def combined_inputs(sig: PairSignals) -> dict[str, NDArrayFloat]:
    """The combiner's per-candidate inputs (`cbp_prio.combiner.design_matrix`) from the pair scores.

    Args:
        sig: the pair scores of the candidates.

    Returns:
        Name -> (C,) arrays.
    """
    out: dict[str, NDArrayFloat] = {"reacts": sig.reacts, "affects": sig.affects,
                                    "affects_shift_m": sig.affects_shift_m, "affects_plan": sig.affects_plan,
                                    **sig.geometry}
    for k, name in enumerate(AGENT_MANEUVERS):
        out[f"kl_agent_{name}"] = sig.agent_plan_kl[k]
    for k, name in enumerate(sig.plan_names):
        out[f"kl_{name}"] = sig.plan_kl[k]
    return out


@register_strategy("distance")
def _distance_strategy(ctx: _Context) -> tuple[NDArrayInt, NDArrayFloat]:
    d = ctx.distance_m()
    return np.argsort(d, kind="stable").astype(np.int64), -d


@register_strategy("hybrid")
def _hybrid_strategy(ctx: _Context) -> tuple[NDArrayInt, NDArrayFloat]:
    mi = ctx.mutual_information()
    marg = ctx.marginal()
    best = marg.top_k(1).means[:, 0]  # (A, F, 2) most likely mode of every agent
    now = ctx.encoded.features.agent_xy.astype(np.float64)[:, None]  # (A, 1, 2)
    path = np.concatenate([now, best.astype(np.float64)], axis=1)  # (A, 1 + F, 2)
    gap = np.linalg.norm(path[ctx.candidates] - path[0], axis=-1).min(axis=1)  # (C,)
    close = gap <= ctx.config.hybrid_radius_m
    first = np.flatnonzero(close)[np.argsort(gap[close], kind="stable")]
    rest = np.flatnonzero(~close)
    rest = rest[_rank(mi[rest], ctx.distance_m()[rest])]
    return np.concatenate([first, rest]).astype(np.int64), mi


# ---------------------------------------------------------------------- public API
def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)


def _check_budget(budget: Any) -> int:
    if isinstance(budget, bool) or not isinstance(budget, int | np.integer):
        raise SceneError(f"budget: expected a non-negative int, got {type(budget).__name__}")
    if budget < 0:
        raise SceneError(f"budget: must be >= 0, got {budget}")
    return int(budget)


def _predictor(predictor: Predictor | None) -> Predictor:
    return Predictor.default() if predictor is None else predictor


def select(
    scene: Scene,
    budget: int,
    *,
    strategy: str | None = None,
    predictor: Predictor | None = None,
    seed: int = 0,
    config: SelectionConfig = SelectionConfig(),
    plans: NDArrayFloat | None = None,
) -> Selection:
    """Choose at most ``budget`` agents for full prediction and predict their marginals.

    Args:
        scene: a validated scene (ego at ``scene.ego_index``).
        budget: agents to predict at most (>= 0; the ego is never counted).
        strategy: a key of `STRATEGIES` (``"fast"``, ``"combined"``, ``"mi"``, ``"reacts"``, ``"affects"``,
            ``"distance"``, ``"hybrid"``); None: `default_strategy` of the predictor and the call
            (``"fast"`` for the shipped model, ``"combined"`` when ``plans`` are given).
        predictor: the model; None uses the shipped one (`Predictor.default`, cached).
        seed: seed of the MI estimate (same scene, model and seed -> same selection).
        config: selection knobs.
        plans: (P, F, 2) the planner's own candidate ego plans, world frame, at the model's dt: ``reacts``
            (and with it ``combined``, the default when plans are given) then scores how much *these*
            plans move each agent instead of the ego maneuvers; the other strategies ignore them.

    Returns:
        The selection; ``marginals`` is world-frame of batch (N,), aligned with ``selected_ids``.

    Raises:
        SceneError: malformed scene, budget, or a scene that does not fit the model.
        ValueError: unknown strategy.
    """
    t_start = time.perf_counter()
    if not isinstance(scene, Scene):
        raise SceneError(f"scene: expected a cbp_prio.Scene, got {type(scene).__name__}")
    n_budget = _check_budget(budget)
    pred = _predictor(predictor)
    strategy = default_strategy(pred, with_plans=plans is not None) if strategy is None else strategy
    try:
        strategy_fn = STRATEGIES[strategy]
    except (KeyError, TypeError):
        raise ValueError(f"unknown strategy {strategy!r}; known: {sorted(STRATEGIES)}") from None
    plans_world = None if plans is None else check_trajectories(
        "plans", plans, pred.future_steps, origin_xy=_ego_now(scene))
    timings = dict.fromkeys(TIMING_KEYS, 0.0)
    t0 = time.perf_counter()
    feats = pred.features(scene)
    timings["features"] = _ms(t0)
    common: dict[str, Any] = {
        "invalid_ids": feats.invalid_ids.astype(np.int64),
        "dropped_ids": feats.dropped_ids.astype(np.int64),
        "strategy": strategy,
        "budget": n_budget,
        "ego_id": scene.ego_id,
        "seed": int(seed),
        "model_version": pred.model_version,
    }
    if feats.num_agents <= 1:  # ego alone: nothing to score, no graph runs
        timings["total"] = _ms(t_start)
        return Selection(
            selected_ids=np.zeros(0, np.int64),
            context_ids=np.zeros(0, np.int64),
            scores={},
            marginals=pred.empty_gmm((0,)),
            timings_ms=timings,
            context_marginals=pred.empty_gmm((0,)),
            query_rows=dict.fromkeys(ROW_KEYS, 0),
            **common,
        )
    t0 = time.perf_counter()
    fused = _fused_run(pred, scene, feats, strategy, config, n_budget, timings)
    if fused is None:
        encoded = pred.encode(scene, feats)
        timings["encode"] = _ms(t0)
        ctx = _Context(pred, encoded, config, int(seed), timings)
    else:
        encoded, res = fused
        timings["encode"] = _ms(t0) - timings["fused"]
        ctx = _Context(pred, encoded, config, int(seed), timings, marginal=res.marginal, mi=res.scores)
    if plans_world is not None:
        ctx.plans_xy_ego = encoded.frame.to_ego(plans_world)
    kept_ids = encoded.ids
    order, scores = strategy_fn(ctx)
    if not np.all(np.isfinite(scores)):
        raise FloatingPointError(f"strategy {strategy!r} produced non-finite scores")
    chosen = ctx.candidates[order[:n_budget]]
    chosen_set = set(chosen.tolist())
    context = np.array([i for i in ctx.candidates.tolist() if i not in chosen_set], dtype=np.int64)
    if chosen.size:
        t0 = time.perf_counter()
        rows = None if fused is None else _fused_final_rows(fused[1].order + 1, chosen)
        final = pred.marginal(encoded, chosen) if fused is None or rows is None else fused[1].final[rows]
        marginals = pred.to_world(encoded, final)
        timings["final"] = _ms(t0)
        ctx.rows["final"] = int(chosen.size)
    else:
        marginals = pred.empty_gmm((0,))
    context_marginals = _context_marginals(ctx, context)
    timings["total"] = _ms(t_start)
    return Selection(
        selected_ids=kept_ids[chosen],
        context_ids=kept_ids[context],
        scores={int(kept_ids[c]): float(s) for c, s in zip(ctx.candidates, scores, strict=True)},
        marginals=marginals,
        timings_ms=timings,
        encoded=encoded,
        context_marginals=context_marginals,
        query_rows=dict(ctx.rows),
        **common,
    )


def available_strategies(predictor: Predictor | None = None) -> list[str]:
    """The `STRATEGIES` a predictor can run (``combined`` needs a combiner, ``fast`` a fast scorer).

    Args:
        predictor: the model; None: the shipped one.

    Returns:
        Their names, sorted.
    """
    pred = _predictor(predictor)
    return sorted(s for s in STRATEGIES if s not in MODEL_PARTS or getattr(pred, MODEL_PARTS[s][0]) is not None)


def default_strategy(predictor: Predictor | None = None, with_plans: bool = False) -> str:
    """What `select` ranks by without a ``strategy``.

    ``fast`` (`DEFAULT_STRATEGY`) where the models folder has a combiner and a fast scorer; the exact
    scorer (`exact_strategy`: ``combined``, or ``mi`` without a combiner) where it has no fast scorer or
    the call passes ``plans`` (``fast`` cannot rank by the planner's plans; ``combined`` does).

    Args:
        predictor: the model; None: the shipped one.
        with_plans: the call passes the planner's plans.

    Returns:
        The strategy name.
    """
    pred = _predictor(predictor)
    if pred.fast_scorer is not None and pred.combiner is not None and not with_plans:
        return DEFAULT_STRATEGY
    return exact_strategy(pred)


def exact_strategy(predictor: Predictor | None = None) -> str:
    """The exact scorer: ``combined`` (`EXACT_STRATEGY`) when the models folder has a combiner, else ``mi``.

    ``fast`` is distilled from it (`cbp-prio fit-fast`) and measured against it (``causal-bench``'s
    ``top_k_overlap_with_default``).

    Args:
        predictor: the model; None: the shipped one.

    Returns:
        The strategy name.
    """
    return EXACT_STRATEGY if _predictor(predictor).combiner is not None else "mi"


def _context_marginals(ctx: _Context, context: NDArrayInt) -> TrajectoryGMM | None:
    """World-frame (M,) marginals of the context agents from the all-agents marginal (computed when asked)."""
    full = ctx.peek_marginal()
    if full is None and not ctx.config.context_marginals:
        return None
    if context.size == 0:
        return ctx.predictor.empty_gmm((0,))
    if full is None:
        t0 = time.perf_counter()
        full = ctx.predictor.marginal(ctx.encoded)
        ctx.rows["context"] = ctx.encoded.num_agents
        ctx.timings["context"] += _ms(t0)
    return ctx.predictor.to_world(ctx.encoded, full[context])


def _fused_run(
    pred: Predictor,
    scene: Scene,
    feats: SceneFeatures,
    strategy: str,
    config: SelectionConfig,
    budget: int,
    timings: dict[str, float],
) -> tuple[EncodedScene, FusedResult] | None:
    """One run of the fused select graph when the call can use it (else None: the staged path runs).

    Raises:
        SceneError: the graph produced non-finite outputs (inputs beyond what float32 holds).
    """
    graph = pred.fused
    if (not config.fast or graph is None or strategy not in FUSED_STRATEGIES or graph.top_modes != config.top_modes
            or config.mi_reference != graph.mi_reference or graph.kl_stride != config.kl_stride):
        return None
    inputs = stack_features([feats])
    t0 = time.perf_counter()
    res = graph.run(inputs, max(1, min(budget, feats.num_agents - 1)))
    timings["fused"] = _ms(t0)
    encoded = EncodedScene.of(scene, feats, inputs, res.agent_emb, "the fused select graph")
    for name, value in (("marginal", res.marginal.means), ("final", res.final.means)):
        if not np.isfinite(value).all():
            raise SceneError(f"scene: the fused select graph produced non-finite {name} (inputs beyond float32)")
    return encoded, res


def _fused_final_rows(graph_chosen: NDArrayInt, chosen: NDArrayInt) -> NDArrayInt | None:
    """Rows of the fused graph's final marginal in ``chosen``'s order, or None when it chose another set.

    The graph ranks by MI alone; `select` breaks exact ties by distance and ``hybrid`` ranks
    differently, so the sets can differ, and then the final marginal is predicted again.
    """
    if graph_chosen.shape != chosen.shape or set(graph_chosen.tolist()) != set(chosen.tolist()):
        return None
    row = {int(c): i for i, c in enumerate(graph_chosen.tolist())}
    return np.array([row[int(c)] for c in chosen.tolist()], dtype=np.int64)


def _ego_now(scene: Scene) -> NDArrayFloat:
    """(2,) the ego's current position: the origin of the model's ego frame (plans are bounded around it)."""
    return np.asarray(scene.history_xy[scene.ego_index, -1], dtype=np.float64)


def _encoded_for(scene: Scene, predictor: Predictor, selection: Selection | None) -> EncodedScene:
    cached = None if selection is None else selection.encoded
    if (
        cached is not None
        and cached.scene is scene
        and selection is not None
        and selection.model_version == predictor.model_version
    ):
        return cached
    return predictor.encode(scene)


def predict_conditional(
    scene: Scene,
    selection: Selection,
    ego_plans: NDArrayFloat,
    predictor: Predictor | None = None,
) -> TrajectoryGMM:
    """Predictions of the selected agents given each candidate ego plan, in one batched call.

    Args:
        scene: the scene the selection was made on (its encoding is reused when it is the same object).
        selection: from `select`.
        ego_plans: (P, F, 2) candidate ego trajectories, world frame, at the model's dt.
        predictor: the model; None uses the shipped one.

    Returns:
        World-frame mixtures of batch (P, N), N = ``len(selection.selected_ids)`` (rows in that
        order); N = 0 gives an empty batch without running a graph.

    Raises:
        SceneError: malformed plans, or a selected id that is not a kept agent of the scene.
    """
    if not isinstance(scene, Scene):
        raise SceneError(f"scene: expected a cbp_prio.Scene, got {type(scene).__name__}")
    pred = _predictor(predictor)
    plans = check_trajectories("ego_plans", ego_plans, pred.future_steps, origin_xy=_ego_now(scene))
    ids = np.asarray(selection.selected_ids, dtype=np.int64)
    if ids.size == 0:
        return pred.empty_gmm((plans.shape[0], 0))
    encoded = _encoded_for(scene, pred, selection)
    index = encoded.indices_of(ids)
    gmm = pred.conditional(encoded, 0, encoded.frame.to_ego(plans), index)
    return pred.to_world(encoded, gmm)


def influence(
    scene: Scene,
    ego_plans: NDArrayFloat,
    predictor: Predictor | None = None,
    *,
    agent_ids: NDArrayInt | None = None,
    num_samples: int = DEFAULT_NUM_SAMPLES,
    seed: int = 0,
    estimator: str = DEFAULT_ESTIMATOR,
) -> tuple[NDArrayFloat, NDArrayInt]:
    """How much each ego plan changes each agent's prediction: ``KL[p(S^n | plan) || p(S^n)]`` (paper Eq. 2).

    One query-head call with Q = 1 + P rows (row 0 marginal, then one row per plan) predicting all
    the agents; the KL is estimated in the ego frame (it is invariant to the frame).

    Args:
        scene: a validated scene.
        ego_plans: (P, F, 2) candidate ego trajectories, world frame.
        predictor: the model; None uses the shipped one.
        agent_ids: (A',) ids to score (default: every kept agent but the ego).
        num_samples: samples per KL estimate.
        seed: seed of the estimate.
        estimator: KL estimator name.

    Returns:
        (P, A') KL in nats and the (A',) agent ids of the columns.

    Raises:
        SceneError: malformed scene or plans, or an id that is not a kept agent.
    """
    if not isinstance(scene, Scene):
        raise SceneError(f"scene: expected a cbp_prio.Scene, got {type(scene).__name__}")
    pred = _predictor(predictor)
    plans = check_trajectories("ego_plans", ego_plans, pred.future_steps, origin_xy=_ego_now(scene))
    feats: SceneFeatures = pred.features(scene)
    kept_ids = scene.ids[feats.agent_index].astype(np.int64)
    ids = kept_ids[1:] if agent_ids is None else np.asarray(agent_ids, dtype=np.int64).reshape(-1)
    if ids.size == 0:
        return np.zeros((plans.shape[0], 0)), ids
    if np.any(ids == scene.ego_id):
        raise SceneError("agent_ids: the ego cannot be scored against its own plans")
    encoded = pred.encode(scene, feats)
    index = encoded.indices_of(ids)
    out = pred.conditional_and_marginal(encoded, 0, encoded.frame.to_ego(plans), index)
    kl = kl_matrix(out.conditional, out.marginal, num_samples, np.random.default_rng(seed), estimator)
    return np.asarray(kl, dtype=np.float64), ids
