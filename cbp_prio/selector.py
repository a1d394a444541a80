"""`Selector`: `select` with hysteresis, for planner loops that call it every cycle (numpy + onnxruntime).

A stateless selection re-ranks every cycle, so an agent near the budget's edge enters and leaves the
predicted set from one cycle to the next, and the planner's view of it jumps between a conditional
and a marginal prediction. `Selector` keeps the set stable with these rules, applied once a cycle
to the scores and the top-``budget`` ranking of ``cbp_prio.select`` (B = budget, theta = the lowest
score in this cycle's top B, the *entry threshold*):

1. an agent that vanished from the scene (no score this cycle) leaves at once;
2. an incumbent (selected last cycle) in this cycle's top B stays, its out-count reset to 0;
3. an incumbent outside the top B stays while its score is at least ``theta - margin`` and it has
   been outside for at most ``max_cycles_out`` consecutive cycles, where
   ``margin = max(margin_min, margin_fraction * |theta|)`` (the score's own units: nats for ``mi``,
   metres for ``distance``); otherwise it leaves;
4. free places (B minus the staying incumbents) go to this cycle's top-B agents in rank order: an
   agent enters only when it ranks in the top B;
5. if the budget shrank below the staying incumbents, the best-scored of them are kept.

The set is returned best score first (ties: this cycle's rank, then the previous set's order). With
``max_cycles_out = 0`` the selection is exactly `select`'s. The state is the set and the out-counts;
it is deterministic given the sequence of calls. `reset` forgets it (a new episode).

`Selector.select` runs `select` once and returns a `Selection` whose ``selected_ids`` are the stable
set. Marginals are reused where `select` computed them (an agent the selector moves between the
selected and the context agents keeps the marginal `select` predicted for it); only agents that have
none (entering from the context while `select` computed no context marginals) cost one extra marginal
call, counted in ``query_rows["final"]``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.runtime import Predictor
from cbp_prio.scene import Scene
from cbp_prio.selection import Selection, SelectionConfig, select


@dataclass(frozen=True)
class SelectorConfig:
    """Hysteresis of `Selector` (defaults for a 5 Hz planner loop).

    Attributes:
        margin_fraction: an incumbent outside the top budget stays while its score is at least the
            entry threshold minus this fraction of the threshold's magnitude (0.25: a quarter).
        margin_min: the margin is at least this, in the score's units (0: none beyond the fraction).
        max_cycles_out: an incumbent outside the top budget stays at most this many consecutive
            cycles (5 = 1 s at 5 Hz); 0 makes the selector stateless.

    Raises:
        ValueError: a negative value.
    """

    margin_fraction: float = 0.25
    margin_min: float = 0.0
    max_cycles_out: int = 5

    def __post_init__(self) -> None:
        if self.margin_fraction < 0 or self.margin_min < 0 or self.max_cycles_out < 0:
            raise ValueError(f"SelectorConfig: values must be >= 0, got margin_fraction={self.margin_fraction}, "
                             f"margin_min={self.margin_min}, max_cycles_out={self.max_cycles_out}")


DEFAULT_SELECTOR: Final = SelectorConfig()
"""The documented defaults."""
_DEFAULT_SELECTION: Final = SelectionConfig()


class Selector:
    """`select` with hysteresis (the module docstring).

    Args:
        strategy: the strategy passed to `select` (a `cbp_prio.selection.STRATEGIES` key; None: the
            predictor's default, `cbp_prio.selection.default_strategy`).
        predictor: the model; None uses the shipped one.
        seed: seed of the MI estimate.
        config: the `select` knobs.
        hysteresis: the selector's rules.
    """

    def __init__(
        self,
        strategy: str | None = None,
        *,
        predictor: Predictor | None = None,
        seed: int = 0,
        config: SelectionConfig = _DEFAULT_SELECTION,
        hysteresis: SelectorConfig = DEFAULT_SELECTOR,
    ) -> None:
        self.strategy = strategy
        self.predictor = predictor
        self.seed = seed
        self.config = config
        self.hysteresis = hysteresis
        self._selected: tuple[int, ...] = ()
        self._out: dict[int, int] = {}

    @property
    def selected(self) -> tuple[int, ...]:
        """The ids selected by the last call, best first."""
        return self._selected

    def reset(self) -> None:
        """Forget the selected set (start of a new episode)."""
        self._selected, self._out = (), {}

    def update(self, scores: Mapping[int, float], top: Sequence[int], budget: int) -> tuple[int, ...]:
        """One cycle of the rules on given scores.

        Args:
            scores: id -> score of every agent present this cycle (higher = more important).
            top: this cycle's top-``budget`` ids, best first (`Selection.selected_ids`).
            budget: agents to select at most (>= 0).

        Returns:
            The selected ids, best first.

        Raises:
            ValueError: a negative budget, or a ``top`` id without a score.
        """
        if budget < 0:
            raise ValueError(f"Selector.update: budget must be >= 0, got {budget}")
        ranked = [int(i) for i in top][:budget]
        if any(i not in scores for i in ranked):
            raise ValueError("Selector.update: every id of `top` needs a score")
        rank = {i: r for r, i in enumerate(ranked)}
        prev = {i: r for r, i in enumerate(self._selected)}
        h = self.hysteresis
        theta = min((float(scores[i]) for i in ranked), default=float("-inf"))
        margin = max(h.margin_min, h.margin_fraction * abs(theta)) if np.isfinite(theta) else 0.0
        kept: list[int] = []
        out: dict[int, int] = {}
        for i in self._selected:
            if i not in scores:  # rule 1
                continue
            if i in rank:  # rule 2
                kept.append(i)
                continue
            n = self._out.get(i, 0) + 1
            if float(scores[i]) >= theta - margin and n <= h.max_cycles_out:  # rule 3
                kept.append(i)
                out[i] = n

        def key(i: int) -> tuple[float, int, int]:
            return -float(scores[i]), rank.get(i, len(rank)), prev.get(i, len(prev))

        kept = sorted(kept, key=key)[:budget]  # rule 5
        out = {i: n for i, n in out.items() if i in kept}
        chosen = set(kept)
        for i in ranked:  # rule 4
            if len(kept) >= budget:
                break
            if i not in chosen:
                kept.append(i)
                chosen.add(i)
        self._selected = tuple(sorted(kept, key=key))
        self._out = out
        return self._selected

    def select(self, scene: Scene, budget: int) -> Selection:
        """`select` on the scene, then one cycle of the rules.

        Args:
            scene: the current scene.
            budget: agents to predict at most (>= 0).

        Returns:
            `select`'s result with the stable set as ``selected_ids`` (best first), the other scored agents
            as ``context_ids``, and the marginals (and context marginals, when `select` computed them)
            aligned with those.
        """
        t0 = time.perf_counter()
        sel = select(scene, budget, strategy=self.strategy, predictor=self.predictor, seed=self.seed,
                     config=self.config)
        ids = self.update(sel.scores, [int(i) for i in sel.selected_ids], budget)
        if ids == tuple(int(i) for i in sel.selected_ids):
            return sel
        pool: dict[int, TrajectoryGMM] = {int(i): sel.marginals[j] for j, i in enumerate(sel.selected_ids)}
        if sel.context_marginals is not None:
            pool.update({int(i): sel.context_marginals[j] for j, i in enumerate(sel.context_ids)})
        missing = [i for i in ids if i not in pool]
        rows = dict(sel.query_rows)
        timings = dict(sel.timings_ms)
        pred = Predictor.default() if self.predictor is None else self.predictor
        if missing:
            t1 = time.perf_counter()
            encoded = sel.encoded if sel.encoded is not None else pred.encode(scene)
            extra = pred.to_world(encoded, pred.marginal(encoded, encoded.indices_of(np.asarray(missing))))
            pool.update({i: extra[j] for j, i in enumerate(missing)})
            rows["final"] = rows.get("final", 0) + len(missing)
            timings["final"] = timings.get("final", 0.0) + 1e3 * (time.perf_counter() - t1)
        chosen = set(ids)
        context = [int(i) for i in sel.scores if int(i) not in chosen]  # scores are in candidate order

        def gather(which: Sequence[int]) -> TrajectoryGMM:
            return TrajectoryGMM.stack([pool[i] for i in which]) if which else pred.empty_gmm((0,))

        timings["total"] = 1e3 * (time.perf_counter() - t0)
        return dataclasses.replace(
            sel, selected_ids=np.asarray(ids, dtype=np.int64), context_ids=np.asarray(context, dtype=np.int64),
            marginals=gather(ids), context_marginals=None if sel.context_marginals is None else gather(context),
            query_rows=rows, timings_ms=timings,
        )
