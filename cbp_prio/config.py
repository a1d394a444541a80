"""Defaults of the whole package, kept in one place as frozen dataclasses (units in names)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, unique
from typing import Final

DT_S: Final = 0.2
"""Model time step (5 Hz)."""
HISTORY_STEPS: Final = 6
"""History states including the current one (1 s at 5 Hz)."""
FUTURE_STEPS: Final = 40
"""Future steps predicted (8 s at 5 Hz)."""
TOP_MODES: Final = 6
"""Modes kept for metrics and the MI estimate, per the paper."""
MI_REFERENCE: Final = "query_mixture"
"""What `select`'s MI compares the conditionals with by default (`cbp_prio.interactivity.MI_REFERENCES`): their
average over the ego's modes, the marginal the model's own conditionals imply (0 for an agent no ego plan moves;
measured against the marginal head on the causal benchmark: docs/interactivity.md)."""
FAST_KL_STRIDE: Final = 4
"""The fast MI's KL uses every 4th future step by default (`SelectionConfig.kl_stride`; agreement: docs/runtime.md)."""


@unique
class AgentType(IntEnum):
    """Agent types, following the Waymo Open Motion enum."""

    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


@unique
class TrafficLightState(IntEnum):
    """Traffic-light state of a lane (``Scene.lane_tl_state``)."""

    NONE = 0  # lane not signalised
    GREEN = 1
    YELLOW = 2
    RED = 3


@dataclass(frozen=True)
class FeatureConfig:
    """How a `Scene` becomes fixed-size, ego-frame model inputs.

    Attributes:
        history_steps: H, states per agent including the current one.
        future_steps: F, predicted steps.
        dt_s: time step of history and future.
        max_agents: A cap; the nearest agents to the ego are kept (ego always first).
        max_lanes: L cap; lane polylines nearest to the ego are kept.
        lane_points: P, points each lane polyline is resampled to.
        lane_radius_m: lanes with no point within this distance of the ego are dropped.
        lane_segment_m: lanes longer than this are cut into pieces of at most this length.
        position_scale_m: positions are divided by this before entering the network.
        velocity_scale_mps: velocities are divided by this before entering the network.
    """

    history_steps: int = HISTORY_STEPS
    future_steps: int = FUTURE_STEPS
    dt_s: float = DT_S
    max_agents: int = 128
    max_lanes: int = 64
    lane_points: int = 16
    lane_radius_m: float = 80.0
    lane_segment_m: float = 30.0
    position_scale_m: float = 50.0
    velocity_scale_mps: float = 15.0
