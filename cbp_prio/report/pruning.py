"""The agent-pruning experiment (paper Fig. 4): does the ego's prediction suffer when only N agents are kept?

For a scene whose ego future is fully known and which has at least ``min_candidates`` other agents
(so that every budget really prunes), each strategy (`cbp_prio.select`: ``fast``, the default, ``mi``,
``distance``, ``hybrid``) ranks the other agents once; the top N (N = 1..8, a prefix of that ranking) are kept.
The ego's marginal prediction error (wADE^6 against its ground truth) is compared with the full
scene, where the model predicts the ``full_predicted`` agents nearest the ego (ego included; the
paper and our training predict the 20 nearest):

- ``removed`` (Fig. 4a): a new scene holding only the ego and the N agents is encoded and all of
  them are predicted;
- ``context`` (Fig. 4b): the full scene is encoded (every agent is context for the encoder) and only
  the ego and the N agents are predicted jointly, so the GNN refinement of the query head sees only
  them. (Predicting the ego alone would equal the full scene for the encoder; predicting the N
  agents with it is what makes "kept as context" differ from "predicted".)

Values are ``wADE(pruned) - wADE(full)`` in metres: negative = pruning helped the ego's prediction.
No conditional predictions are involved (as in the paper).

Shapes: B budgets, S strategies.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from cbp_prio import metrics
from cbp_prio.array_types import NDArrayFloat64, NDArrayInt
from cbp_prio.config import TOP_MODES
from cbp_prio.runtime import Predictor
from cbp_prio.scene import Scene

STRATEGIES: Final = ("fast", "mi", "distance", "hybrid")
"""Selection strategies compared (keys of `cbp_prio.selection.STRATEGIES`)."""
MODES: Final = ("removed", "context")


@dataclass(frozen=True)
class PruningConfig:
    """Knobs of the pruning experiment.

    Attributes:
        budgets: N values.
        strategies: selection strategies compared.
        full_predicted: agents predicted in the full scene, nearest the ego, ego included.
        min_candidates: scenes with fewer other agents (valid now, seen by the model) are skipped.
        seed: seed of the MI estimates of the selection.
    """

    budgets: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    strategies: tuple[str, ...] = STRATEGIES
    full_predicted: int = 20
    min_candidates: int = 9
    seed: int = 0


@dataclass(frozen=True, eq=False)
class ScenePruning:
    """One scene's result.

    Attributes:
        baseline_wade: ego wADE^6 in the full scene [m].
        delta: (mode, strategy) -> (B,) ego wADE(pruned) - wADE(full) [m].
        selected: strategy -> ids ranked best first (the first max(budgets)).
        num_candidates: other agents the selection could choose from.
        mi_scores: id -> MI with the ego of every candidate, as `cbp_prio.select` computes the report's MI
            (against the marginal head, the sampled reference estimator: ``SelectionConfig(mi_reference=
            "marginal", fast=False)``), the cross-check of the report's pair MI; the pruning's own ``mi``
            strategy runs `select`'s default (the query-mixture reference).
    """

    baseline_wade: float
    delta: Mapping[tuple[str, str], NDArrayFloat64]
    selected: Mapping[str, NDArrayInt]
    num_candidates: int
    mi_scores: Mapping[int, float] = field(default_factory=dict)


def subset_scene(scene: Scene, keep_ids: Sequence[int]) -> Scene:
    """The scene with only some agents (ego always kept); map and time step unchanged.

    Args:
        scene: the full scene.
        keep_ids: ids of the agents to keep besides the ego.

    Returns:
        A validated scene with the ego first, then ``keep_ids`` in the order given.
    """
    rows = [scene.ego_index] + [scene.index_of(int(i)) for i in keep_ids if int(i) != scene.ego_id]
    idx = np.asarray(rows, dtype=np.int64)
    kwargs: dict[str, Any] = scene.to_arrays()
    for name, value in list(kwargs.items()):
        if (
            isinstance(value, np.ndarray)
            and value.ndim >= 1
            and value.shape[0] == scene.num_agents
            and (name in ("ids", "types", "size_lw", "id_names") or name.startswith(("history_", "future_")))
        ):
            kwargs[name] = value[idx]
    kwargs["ego_index"] = 0
    return Scene(**kwargs)


def _ego_wade(predictor: Predictor, scene: Scene, predict_ids: NDArrayInt | None, truth: Any, valid: Any) -> float:
    """Ego wADE^6 of its marginal, predicting the ego plus ``predict_ids`` (None: every kept agent)."""
    enc = predictor.encode(scene)
    if predict_ids is None:
        index = np.arange(enc.num_agents, dtype=np.int64)
    else:
        index = np.concatenate([[0], enc.indices_of(predict_ids)]).astype(np.int64)
    gmm = predictor.marginal(enc, index)[0]
    return float(metrics.weighted_ade(gmm, truth, valid, TOP_MODES))


def prune_scene(predictor: Predictor, scene: Scene, config: PruningConfig = PruningConfig()) -> ScenePruning | None:
    """Run the experiment on one scene.

    Args:
        predictor: the ONNX model.
        scene: a scene with ground truth.
        config: the knobs.

    Returns:
        The result, or None when the scene does not qualify (ego future not fully known, or fewer
        than ``min_candidates`` other agents).
    """
    from cbp_prio.selection import SelectionConfig, select

    enc = predictor.encode(scene)
    f = enc.features
    if scene.future_xy is None or f.future_xy is None or f.future_valid is None:
        return None
    if not f.future_valid[0, : scene.future_xy.shape[1]].all():  # over the data's horizon (AV2: 6 s)
        return None
    num_candidates = enc.num_agents - 1
    if num_candidates < config.min_candidates:
        return None
    truth = f.future_xy[0].astype(np.float64)  # ego frame; pruned scenes share the ego pose
    valid = f.future_valid[0]
    full_index = np.arange(min(enc.num_agents, config.full_predicted), dtype=np.int64)
    full = predictor.marginal(enc, full_index)[0]
    base = float(metrics.weighted_ade(full, truth, valid, TOP_MODES))
    budget = max(config.budgets)
    delta: dict[tuple[str, str], NDArrayFloat64] = {}
    selected: dict[str, NDArrayInt] = {}
    mi_scores: dict[int, float] = {}
    for strategy in config.strategies:
        sel = select(scene, budget, strategy=strategy, predictor=predictor, seed=config.seed)
        ranked = np.asarray(sel.selected_ids, dtype=np.int64)
        if strategy == "mi":
            same_definition = SelectionConfig(mi_reference="marginal", fast=False)
            same = select(scene, budget, strategy="mi", predictor=predictor, seed=config.seed, config=same_definition)
            mi_scores = dict(same.scores)
        selected[strategy] = ranked
        removed = np.zeros(len(config.budgets))
        context = np.zeros(len(config.budgets))
        for b, n in enumerate(config.budgets):
            keep = ranked[:n]
            pruned = subset_scene(scene, keep.tolist())
            removed[b] = _ego_wade(predictor, pruned, None, truth, valid) - base
            index = np.concatenate([[0], enc.indices_of(keep)]).astype(np.int64)
            g = predictor.marginal(enc, index)[0]
            context[b] = float(metrics.weighted_ade(g, truth, valid, TOP_MODES)) - base
        delta[("removed", strategy)] = removed
        delta[("context", strategy)] = context
    return ScenePruning(base, delta, selected, num_candidates, mi_scores)


@dataclass
class PruningSummary:
    """Accumulates `ScenePruning` results and summarises them (mean and standard error per N).

    Attributes:
        config: the experiment's knobs.
        scenes: scenes that qualified.
        skipped: scenes that did not.
        baseline: ego wADE^6 of the full scene, per qualifying scene.
    """

    config: PruningConfig
    scenes: int = 0
    skipped: int = 0
    baseline: list[float] = field(default_factory=list)
    _values: dict[tuple[str, str], list[NDArrayFloat64]] = field(default_factory=dict)

    def add(self, result: ScenePruning | None) -> None:
        """Add one scene's result.

        Args:
            result: from `prune_scene` (None counts as skipped).
        """
        if result is None:
            self.skipped += 1
            return
        self.scenes += 1
        self.baseline.append(result.baseline_wade)
        for key, v in result.delta.items():
            self._values.setdefault(key, []).append(v)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary.

        Returns:
            ``{"budgets", "scenes", "skipped", "baseline_wade6" {mean, se}, "removed"/"context":
            {strategy: {"mean": (B,), "se": (B,)}}}``, metres.
        """
        out: dict[str, Any] = {
            "budgets": list(self.config.budgets),
            "strategies": list(self.config.strategies),
            "full_predicted": self.config.full_predicted,
            "min_candidates": self.config.min_candidates,
            "scenes": self.scenes,
            "skipped": self.skipped,
        }
        m, se = metrics.mean_and_se(np.asarray(self.baseline, dtype=np.float64))
        out["baseline_wade6"] = {"mean": m, "se": se}
        for mode in MODES:
            out[mode] = {}
            for s in self.config.strategies:
                vals = self._values.get((mode, s), [])
                arr = np.stack(vals) if vals else np.zeros((0, len(self.config.budgets)))
                stats = [metrics.mean_and_se(arr[:, b]) for b in range(arr.shape[1])]
                out[mode][s] = {"mean": [x[0] for x in stats], "se": [x[1] for x in stats]}
        return out
