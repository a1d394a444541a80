"""Synthetic scenes and tiny configs for the model tests (real math, small sizes)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cbp_prio.config import AgentType
from cbp_prio.model.config import ExperimentConfig, ModelConfig, TrainConfig
from cbp_prio.scene import Scene


def tiny_config(**train: object) -> ExperimentConfig:
    """A small, fast experiment config."""
    base = ExperimentConfig()
    return replace(
        base,
        model=ModelConfig(hidden=32, lstm_hidden=16, heads=2, encoder_blocks=1, num_modes=3),
        train=replace(
            TrainConfig(
                batch_size=8, steps=30, warmup_steps=5, checkpoint_every=10, log_every=5, learning_rate=3e-3, threads=1
            ),
            **train,
        ),  # type: ignore[arg-type]
    )


def following_scene(rng: np.random.Generator, num_agents: int = 6, num_lanes: int = 4) -> Scene:
    """Vehicles on parallel lanes at constant speed (so the future is learnable), with lanes."""
    H, F, dt = 6, 40, 0.2
    lane_y = rng.choice([-3.5, 0.0, 3.5], size=num_agents)
    lane_y[0] = 0.0
    x0 = rng.uniform(-40, 40, size=num_agents)
    x0[0] = 0.0
    speed = rng.uniform(3, 15, size=num_agents)
    t_hist = (np.arange(H) - (H - 1)) * dt
    t_fut = np.arange(1, F + 1) * dt
    hist = np.stack([x0[:, None] + speed[:, None] * t_hist, np.repeat(lane_y[:, None], H, 1)], -1)
    fut = np.stack([x0[:, None] + speed[:, None] * t_fut, np.repeat(lane_y[:, None], F, 1)], -1)
    lanes = np.stack([np.stack([np.linspace(-60, 60, 16), np.full(16, y)], -1) for y in (-3.5, 0.0, 3.5, 7.0)])
    return Scene(
        ids=np.arange(100, 100 + num_agents, dtype=np.int64),
        types=np.full(num_agents, int(AgentType.VEHICLE), np.int64),
        history_xy=hist,
        history_heading=np.zeros((num_agents, H)),
        history_velocity=np.stack([np.repeat(speed[:, None], H, 1), np.zeros((num_agents, H))], -1),
        history_valid=np.ones((num_agents, H), bool),
        size_lw=np.tile([4.5, 1.9], (num_agents, 1)),
        ego_index=0,
        lane_xy=lanes[:num_lanes],
        lane_valid=np.ones((num_lanes, 16), bool),
        dt_s=dt,
        future_xy=fut,
        future_valid=np.ones((num_agents, F), bool),
    )
