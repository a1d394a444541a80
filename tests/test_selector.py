"""`Selector`: hysteresis on scripted score sequences (exact sets per cycle), and on the tiny model (no torch)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

import cbp_prio
from cbp_prio.runtime import Predictor
from cbp_prio.selection import SelectionConfig, select
from cbp_prio.selector import Selector, SelectorConfig
from cbp_prio.sources.synthetic import synthetic_scene

pytestmark = pytest.mark.runtime


def _top(scores: dict[int, float], budget: int) -> list[int]:
    """The stateless top ``budget``: descending score, ties by id."""
    return sorted(scores, key=lambda i: (-scores[i], i))[:budget]


def _run(selector: Selector, cycles: Sequence[dict[int, float]], budget: int) -> list[tuple[int, ...]]:
    return [selector.update(s, _top(s, budget), budget) for s in cycles]


def test_flicker_at_the_budget_edge_is_held() -> None:
    # 3 and 4 swap the second place every cycle by a hair; 1 leads throughout
    cycles = [{1: 9.0, 3: 5.0, 4: 4.9}, {1: 9.0, 3: 4.9, 4: 5.0}] * 3
    stateless = _run(Selector(hysteresis=SelectorConfig(max_cycles_out=0)), cycles, 2)
    assert stateless == [(1, 3), (1, 4)] * 3  # max_cycles_out = 0 is select's own choice
    held = _run(Selector(hysteresis=SelectorConfig(max_cycles_out=2)), cycles, 2)
    assert held == [(1, 3)] * 6  # 3 is never out two cycles in a row, and within the margin


def test_an_incumbent_leaves_after_max_cycles_out() -> None:
    cycles = [{1: 9.0, 3: 5.0, 4: 4.9}] + [{1: 9.0, 3: 4.9, 4: 5.0}] * 3
    # 3 stays its first and second cycle out, leaves at its third: 4 enters
    assert _run(Selector(hysteresis=SelectorConfig(max_cycles_out=2)), cycles, 2) == [(1, 3), (1, 3), (1, 3), (1, 4)]


@pytest.mark.parametrize(
    ("score_3", "expected"),
    [
        (3.8, (1, 3)),  # 3.8 >= 5.0 - 0.25 * 5.0 = 3.75: within the margin, stays
        (3.7, (1, 4)),  # below the threshold by more than the margin: leaves at once
    ],
    ids=["within-margin", "beyond-margin"],
)
def test_margin_below_the_entry_threshold(score_3: float, expected: tuple[int, ...]) -> None:
    sel = Selector()
    sel.update({1: 9.0, 3: 6.0, 4: 2.0}, [1, 3], 2)
    scores = {1: 9.0, 3: score_3, 4: 5.0}
    assert sel.update(scores, _top(scores, 2), 2) == expected


def test_absolute_margin_for_scores_near_zero() -> None:
    sel = Selector(hysteresis=SelectorConfig(margin_fraction=0.0, margin_min=0.5))
    sel.update({1: 1.0, 2: 0.3, 3: 0.0}, [1, 2], 2)
    assert sel.update({1: 1.0, 2: 0.0, 3: 0.4}, [1, 3], 2) == (1, 2)  # 0.0 >= 0.4 - 0.5
    assert sel.update({1: 1.0, 2: 0.0, 3: 0.6}, [1, 3], 2) == (1, 3)  # 0.0 < 0.6 - 0.5


def test_vanished_agents_leave_at_once_and_newcomers_fill_the_place() -> None:
    sel = Selector()
    assert sel.update({1: 3.0, 2: 2.0, 5: 1.0}, [1, 2], 2) == (1, 2)
    assert sel.update({1: 3.0, 5: 1.0, 6: 0.5}, [1, 5], 2) == (1, 5)  # 2 is gone: 5 enters at once
    assert sel.selected == (1, 5)


def test_entrants_wait_for_a_free_place_and_the_set_is_sorted_by_score() -> None:
    sel = Selector(hysteresis=SelectorConfig(max_cycles_out=1))
    sel.update({1: 3.0, 2: 2.0, 7: 0.0}, [1, 2], 2)
    # 7 jumps to the top; 2 is out for the first cycle, within the margin (2.5 >= 3.0 - 0.75), and stays:
    # no place is free, so 7 waits
    assert sel.update({1: 3.0, 2: 2.5, 7: 4.0}, [7, 1], 2) == (1, 2)
    assert sel.update({1: 3.0, 2: 2.5, 7: 4.0}, [7, 1], 2) == (7, 1)  # 2's second cycle out: it leaves


def test_budget_changes_and_reset() -> None:
    sel = Selector()
    scores = {1: 3.0, 2: 2.9, 3: 2.8}
    sel.update(scores, [1, 2, 3], 3)
    assert sel.update(scores, [1, 2], 2) == (1, 2)  # 3 is within the margin, but the budget shrank
    assert sel.update(scores, [], 0) == ()
    sel.update({1: 3.0, 2: 2.0}, [1, 2], 2)
    sel.reset()
    assert sel.selected == () and sel.update({1: 1.0, 2: 2.0}, [2], 1) == (2,)
    with pytest.raises(ValueError, match="budget"):
        sel.update({}, [], -1)
    with pytest.raises(ValueError, match="score"):
        sel.update({1: 1.0}, [9], 1)
    with pytest.raises(ValueError, match=">= 0"):
        SelectorConfig(max_cycles_out=-1)


def test_deterministic_given_the_calls() -> None:
    rng = np.random.default_rng(3)
    cycles = [{i: float(rng.normal()) for i in range(8) if rng.random() > 0.1} for _ in range(30)]
    assert _run(Selector(), cycles, 3) == _run(Selector(), cycles, 3)


@pytest.fixture(scope="module")
def predictor(tiny_model_dir: Path) -> Predictor:
    """The committed tiny model's predictor."""
    return Predictor.load(tiny_model_dir)


@pytest.mark.parametrize("context_marginals", [True, False], ids=["with-context-marginals", "without"])
def test_select_returns_the_stable_set_with_aligned_marginals(predictor: Predictor, context_marginals: bool) -> None:
    scene = synthetic_scene(10, seed=4)
    config = SelectionConfig(context_marginals=context_marginals)
    plain = select(scene, 2, strategy="distance", predictor=predictor, config=config)
    assert cbp_prio.Selector is Selector
    first = Selector("distance", predictor=predictor, config=config).select(scene, 2)
    assert first.selected_ids.tolist() == plain.selected_ids.tolist()
    assert first.query_rows == plain.query_rows  # the same set: select's own result
    # a selector that holds an agent select does not choose (the farthest one; a huge margin keeps it)
    best, far = int(plain.selected_ids[0]), min(plain.scores, key=lambda i: plain.scores[i])
    sel = Selector("distance", predictor=predictor, config=config, hysteresis=SelectorConfig(margin_fraction=10.0))
    sel.update(plain.scores, [best, far], 2)
    held = sel.select(scene, 2)
    assert held.selected_ids.tolist() == [best, far]
    assert sorted(held.context_ids.tolist() + held.selected_ids.tolist()) == sorted(plain.scores)
    assert held.marginals.batch_shape == (2,) and np.isfinite(held.marginals.means).all()
    np.testing.assert_array_equal(held.marginals.means[0], plain.marginals.means[0])  # reused
    extra = held.query_rows["final"] - plain.query_rows["final"]
    assert extra == (0 if context_marginals else 1)  # one marginal call only when select made no context ones
    if context_marginals:
        assert plain.context_marginals is not None and held.context_marginals is not None
        j = plain.context_ids.tolist().index(far)
        np.testing.assert_array_equal(held.marginals.means[1], plain.context_marginals.means[j])
        assert held.context_marginals.batch_shape == (len(held.context_ids),)
    else:
        assert held.context_marginals is None
