"""Stateful selection in the planner loop: `cbp_prio.Selector` behind the prediction providers.

``<strategy>_stateful`` (``fast_stateful``, ``mi_stateful``, ``distance_stateful``, ...) is the provider
of ``<strategy>`` whose top tier comes from a `cbp_prio.Selector` (hysteresis, `cbp_prio.SelectorConfig`
defaults) instead of a fresh `cbp_prio.select` every cycle. The selector's state lives in the provider:
`StatefulCbpProvider.reset` forgets it, and `planner_demo.closed_loop.run_episode` calls it at the
start of every episode, so an episode's result does not depend on the episodes run before it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

from cbp_prio.scene import Scene
from planner_demo.predictions import CbpProvider, PredictionProvider, ProviderUnavailableError, register_provider

if TYPE_CHECKING:
    from cbp_prio.selector import SelectorConfig

STATEFUL_SUFFIX: Final = "_stateful"
"""Suffix of a stateful strategy's name."""
SELECTORS: Final = ("stateless", "stateful")
"""Values of the command lines' ``--selector``."""
STATEFUL_BASES: Final = ("fast", "mi", "distance", "hybrid", "combined")
"""Strategies that have a stateful variant."""


def base_strategy(strategy: str) -> str:
    """The strategy without the stateful suffix.

    Args:
        strategy: a strategy name.

    Returns:
        ``"mi"`` for ``"mi_stateful"``; other names unchanged.
    """
    return strategy.removesuffix(STATEFUL_SUFFIX)


def provider_name(strategy: str, selector: str) -> str:
    """The provider a strategy runs as with a ``--selector`` choice.

    Args:
        strategy: a strategy name.
        selector: one of `SELECTORS`.

    Returns:
        ``<strategy>_stateful`` for a selection strategy with ``"stateful"``, else ``strategy``.

    Raises:
        ValueError: an unknown selector.
    """
    if selector not in SELECTORS:
        raise ValueError(f"selector: expected one of {SELECTORS}, got {selector!r}")
    if selector == "stateful" and base_strategy(strategy) in STATEFUL_BASES:
        return base_strategy(strategy) + STATEFUL_SUFFIX
    return strategy


@dataclass
class StatefulCbpProvider(CbpProvider):
    """`CbpProvider` whose selection is a `cbp_prio.Selector`'s.

    Attributes:
        hysteresis: the selector's rules (None: `cbp_prio.SelectorConfig` defaults).
    """

    hysteresis: SelectorConfig | None = None

    def __post_init__(self) -> None:
        super().__post_init__()  # raises ProviderUnavailableError without the runtime
        try:
            from cbp_prio.selector import DEFAULT_SELECTOR, Selector
        except ImportError as exc:  # pragma: no cover - the runtime imported above
            raise ProviderUnavailableError(f"strategy {self.name!r} needs cbp_prio.Selector: {exc}") from exc
        h = DEFAULT_SELECTOR if self.hysteresis is None else self.hysteresis
        self._selector = Selector(self.strategy, predictor=self._predictor, config=self._config, hysteresis=h)
        self._select = self._stateful_select
        self.version += f"+stateful(f={h.margin_fraction:g},min={h.margin_min:g},k={h.max_cycles_out})"

    def _stateful_select(self, scene: Scene, budget: int, **_: Any) -> Any:
        return self._selector.select(scene, budget)

    @property
    def selected(self) -> tuple[int, ...]:
        """The ids the last cycle selected, best first."""
        return self._selector.selected

    def reset(self) -> None:
        """Forget the selected set (a new episode)."""
        self._selector.reset()


def reset_provider(provider: PredictionProvider) -> None:
    """Start a provider's state afresh (a new episode); stateless providers have none.

    Args:
        provider: the provider.
    """
    if isinstance(provider, StatefulCbpProvider):
        provider.reset()


def _factory(strategy: str) -> Any:
    def make(cheap: str) -> PredictionProvider:
        return StatefulCbpProvider(strategy=strategy, cheap=cheap, name=strategy + STATEFUL_SUFFIX)

    return make


for _s in STATEFUL_BASES:
    register_provider(_s + STATEFUL_SUFFIX)(_factory(_s))
