"""Model and training configuration: frozen dataclasses, units in comments, one place."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from cbp_prio.config import FeatureConfig


class Fusion(str, Enum):
    """Where the conditional query enters the network (the paper's Table I)."""

    NONE = "none"  # non-conditional: the query is ignored
    EARLY = "early"  # fused into every target embedding before the first decoding
    LATE = "late"  # fed only to the GNN refinement step
    EARLY_LATE = "early_late"  # both


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the CBP network.

    Attributes:
        hidden: width of embeddings and attention.
        lstm_hidden: LSTM state size of the history encoder (64 per the paper).
        heads: attention heads.
        encoder_blocks: rounds of (agent→lane, agent→agent) attention in the encoder.
        num_modes: K, trajectory modes per predicted agent.
        poly_degree: degree of the polynomial the mode means are expressed in (10 per the paper).
        sigma_degree: degree of the polynomial the per-step log-sigmas and correlation follow.
        fusion: where the conditional query is fed.
        query_stride: subsampling of the query trajectory before its encoder (steps).
        log_sigma_min: lower bound of per-step log standard deviations [log m].
        log_sigma_max: upper bound of per-step log standard deviations [log m].
        query_relative: the query encoder also sees, per query step, the query's position relative
            to the target's constant-velocity position at the same time (time-aligned gap) and the
            query's deviation from its own constant velocity, both in the target's frame
            (False: the legacy encoding of the Table I fusion runs).
        query_offset_lags: number of lags (0, 1 s, 2 s, ...) of the query's along-path progress
            deviation that each mode's along-track mean may copy with decoded gains (0: the legacy
            decoder of the Table I fusion runs).
    """

    hidden: int = 96
    lstm_hidden: int = 64
    heads: int = 4
    encoder_blocks: int = 2
    num_modes: int = 6
    poly_degree: int = 10
    sigma_degree: int = 4
    fusion: Fusion = Fusion.EARLY
    query_stride: int = 2
    log_sigma_min: float = -2.0
    log_sigma_max: float = 4.0
    query_relative: bool = True
    query_offset_lags: int = 3


@dataclass(frozen=True)
class LossConfig:
    """Loss weights.

    Attributes:
        overlap_weight: weight of the paper's overlap loss between predicted agents.
        overlap_alpha_m2: alpha of the overlap loss [m²].
        overlap_stride: time subsampling of the overlap loss (steps).
        first_decoding_weight: weight of the NLL of the decoding before GNN refinement.
        step_mean: the closest mode's trajectory NLL is averaged over valid steps instead of
            summed, so the mode-probability term is not outweighed 40:1 (False: the
            legacy loss of the Table I fusion runs).
    """

    overlap_weight: float = 0.0
    overlap_alpha_m2: float = 2.0
    overlap_stride: int = 4
    first_decoding_weight: float = 0.5
    step_mean: bool = True


@dataclass(frozen=True)
class TrainConfig:
    """Training loop settings.

    Attributes:
        batch_size: scenes per step (per process under torchrun).
        steps: optimiser steps in total.
        learning_rate: peak Adam learning rate.
        weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up steps; cosine decay afterwards.
        grad_clip: gradient-norm clip, at the scale of the step-mean loss's measured gradient norms
            (docs/model.md).
        max_targets: predicted vehicles per sample (nearest the ego), per the paper 20.
        conditional_fraction: with one query per scene, the share of samples with a ground-truth
            query (95% per the paper).
        queries_per_scene: query-head rows per encoded scene; above 1, row 0 is the marginal query
            and the others conditional ones.
        ego_query_fraction: share of conditional rows whose query is the ego (the deployment query).
        interacting_query_fraction: share of the other conditional rows whose query is drawn among
            vehicles that lead, follow or cross a target (`cbp_prio.model.pairs`); the rest uniform.
        interventional_fraction: share of every batch drawn from the interventional data
            (counterfactual ego-plan branches); 0 trains on ordinary scenes only.
        checkpoint_every: steps between atomic checkpoints.
        log_every: steps between metrics-log lines.
        seed: seed of parameters and sampling.
        threads: torch intra-op threads per process (0 = torch default).
    """

    batch_size: int = 32
    steps: int = 4000
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    grad_clip: float = 50.0
    max_targets: int = 20
    conditional_fraction: float = 0.95
    queries_per_scene: int = 4
    ego_query_fraction: float = 0.5
    interacting_query_fraction: float = 0.5
    interventional_fraction: float = 0.0
    checkpoint_every: int = 250
    log_every: int = 25
    seed: int = 0
    threads: int = 0


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything a run needs, stored with every checkpoint."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested dict."""
        out = dataclasses.asdict(self)
        out["model"]["fusion"] = self.model.fusion.value
        return out

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ExperimentConfig:
        """Inverse of `to_dict` (unknown keys are an error; keys a checkpoint predates take `LEGACY` values)."""
        model = {**LEGACY["model"], **d["model"]}
        model["fusion"] = Fusion(model["fusion"])
        return ExperimentConfig(
            model=ModelConfig(**model),
            loss=LossConfig(**{**LEGACY["loss"], **d["loss"]}),
            train=TrainConfig(**{**LEGACY["train"], **d["train"]}),
            features=FeatureConfig(**d["features"]),
        )


LEGACY: dict[str, dict[str, Any]] = {
    "model": {
        "query_relative": False,
        "query_offset_lags": 0,
    },
    "loss": {"step_mean": False},
    "train": {
        "queries_per_scene": 1,
        "ego_query_fraction": 0.0,
        "interacting_query_fraction": 0.0,
        "interventional_fraction": 0.0,
    },
}
"""Values of the fields added with the current recipe that reproduce checkpoints written before them
(the Table I fusion runs, ``--legacy-recipe``)."""
