"""cbp-prio: Conditional Behavior Prediction for agent prioritisation.

The runtime needs only numpy and onnxruntime; torch, casadi and SUMO are never imported here.
Heavier names (``select``, ``Selector``, ``predict_conditional``, ``influence``, ``Predictor``) are resolved lazily
so that ``import cbp_prio`` stays cheap.
"""

from __future__ import annotations

from typing import Any

from cbp_prio.config import AgentType, FeatureConfig, TrafficLightState
from cbp_prio.scene import Scene, SceneError, load_scene, save_scene

__version__ = "0.1.0"

_LAZY = {
    "select": "cbp_prio.selection",
    "Selection": "cbp_prio.selection",
    "predict_conditional": "cbp_prio.selection",
    "influence": "cbp_prio.selection",
    "Predictor": "cbp_prio.runtime",
    "Selector": "cbp_prio.selector",
    "SelectorConfig": "cbp_prio.selector",
    "TrajectoryGMM": "cbp_prio.gmm",
}

__all__ = [
    "AgentType",
    "FeatureConfig",
    "Predictor",
    "Scene",
    "SceneError",
    "Selection",
    "Selector",
    "SelectorConfig",
    "TrafficLightState",
    "TrajectoryGMM",
    "influence",
    "load_scene",
    "predict_conditional",
    "save_scene",
    "select",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'cbp_prio' has no attribute {name!r}")
