"""The training loop: seeded, resumable exactly, checkpointed atomically, data-parallel under torchrun.

Each step draws its batch from ``numpy.random.default_rng([seed, rank, step])``, so a resumed run
sees exactly the batches the interrupted one would have. Under ``torchrun --nproc_per_node W``
(gloo backend) every rank draws its own batch and gradients are averaged by DDP; rank 0 writes
checkpoints and the metrics log.
"""

from __future__ import annotations

import datetime
import functools
import inspect
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, ParamSpec

import numpy as np
import torch
from torch import Tensor

from cbp_prio.features import ENCODER_INPUTS
from cbp_prio.io_utils import folder_lock, read_jsonl, remove_leftovers, write_text_atomic
from cbp_prio.model.checkpoint import (
    CHECKPOINT_NAME,
    MODEL_NAME,
    config_from_checkpoint,
    data_summary,
    load_model,
    load_weights_only,
    save_atomic,
)
from cbp_prio.model.config import ExperimentConfig
from cbp_prio.model.data import FeatureArrays, concat_batches, sample_batch
from cbp_prio.model.losses import closest_mode_nll, overlap_loss
from cbp_prio.model.network import CBPModel, GMMTensors
from cbp_prio.scene import Scene

METRICS_NAME = "metrics.jsonl"
MODEL_INPUT_NAMES = (
    *ENCODER_INPUTS,
    "agent_speed",
    "query_xy",
    "query_agent",
    "predict_index",
    "predict_valid",
)


def to_tensors(batch: dict[str, np.ndarray]) -> dict[str, Tensor]:
    """numpy batch → torch tensors (int64 stays int64)."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}


def _gmm_nll(gmm: GMMTensors, target_xy: Tensor, target_valid: Tensor, step_mean: bool) -> Tensor:
    """Mean closest-mode NLL over rows with a valid step; target tensors broadcast to (B, Q, N, ...)."""
    B, Q, N, K, F, _ = gmm.means.shape
    nll, _ = closest_mode_nll(
        gmm.logits.reshape(-1, K),
        gmm.means.reshape(-1, K, F, 2),
        gmm.log_sigmas.reshape(-1, K, F, 2),
        gmm.rho.reshape(-1, K, F),
        target_xy.expand(B, Q, N, F, 2).reshape(-1, F, 2),
        target_valid.expand(B, Q, N, F).reshape(-1, F),
        step_mean=step_mean,
    )
    rows = (target_valid.expand(B, Q, N, F).reshape(-1, F).sum(-1) > 0).to(nll.dtype)
    return nll.sum() / rows.sum().clamp(min=1.0)


def compute_loss(
    model: torch.nn.Module, batch: dict[str, Tensor], config: ExperimentConfig
) -> tuple[Tensor, dict[str, float]]:
    """Total loss of one batch and its parts.

    Args:
        model: a `CBPModel` (or a DDP wrapper of one).
        batch: tensors from `sample_batch` (``target_valid`` (B, Q, N, F) or (B, N, F)).
        config: the experiment (loss weights).

    Returns:
        Scalar loss and a dict of logged floats: ``loss``, ``nll``, ``nll_first``, ``overlap``,
        ``wade``, ``minade`` over all rows, ``wade_marginal`` / ``wade_conditional`` over the
        marginal / conditional rows (NaN where the batch has none).
    """
    refined, first = model(*(batch[k] for k in MODEL_INPUT_NAMES))
    assert first is not None
    tgt_xy = batch["target_xy"][:, None]
    tgt_valid = batch["target_valid"]
    if tgt_valid.dim() == 3:
        tgt_valid = tgt_valid[:, None]
    lc = config.loss
    nll2 = _gmm_nll(refined, tgt_xy, tgt_valid, lc.step_mean)
    nll1 = _gmm_nll(first, tgt_xy, tgt_valid, lc.step_mean)
    B, Q, N, K, F, _ = refined.means.shape
    loss = nll2 + lc.first_decoding_weight * nll1
    ov = torch.zeros(())
    if lc.overlap_weight > 0:
        ov = overlap_loss(
            refined.logits.reshape(B * Q, N, K),
            refined.means.reshape(B * Q, N, K, F, 2),
            batch["predict_valid"][:, None].expand(B, Q, N).reshape(B * Q, N),
            lc.overlap_alpha_m2,
            lc.overlap_stride,
        )
        loss = loss + lc.overlap_weight * ov
    with torch.no_grad():
        probs = torch.softmax(refined.logits, -1)
        err = torch.linalg.vector_norm(refined.means - tgt_xy[..., None, :, :], dim=-1)  # (B,Q,N,K,F)
        valid = tgt_valid[..., None, :]
        ade = (err * valid).sum(-1) / valid.sum(-1).clamp(min=1.0)
        rows = (tgt_valid.sum(-1) > 0).to(ade.dtype).expand(B, Q, N)
        wade_rows = (probs * ade).sum(-1)
        cond = (batch["query_agent"] >= 0).to(ade.dtype)[:, :, None].expand(B, Q, N)

        def masked_mean(v: Tensor, m: Tensor) -> float:
            n = float(m.sum())
            return float((v * m).sum()) / n if n > 0 else math.nan

        wade = masked_mean(wade_rows, rows)
        minade = masked_mean(ade.min(-1).values, rows)
    return loss, {
        "loss": float(loss.detach()),
        "nll": float(nll2.detach()),
        "nll_first": float(nll1.detach()),
        "overlap": float(ov.detach()),
        "wade": wade,
        "minade": minade,
        "wade_marginal": masked_mean(wade_rows, rows * (1 - cond)),
        "wade_conditional": masked_mean(wade_rows, rows * cond),
    }


def _batch(
    data: FeatureArrays,
    scenes: np.ndarray,
    rng: np.random.Generator,
    config: ExperimentConfig,
    interventional: bool = False,
) -> dict[str, np.ndarray]:
    """A training batch of ``scenes`` (`sample_batch` with the config's sampling fractions).

    With ``interventional`` (counterfactual-branch scenes, `cbp_prio.model.interventional`) every
    conditional row queries the scene's designated query agent (the ego in an ego-plan scene, agent
    j in a scene of j's own plan: `FeatureArrays.designated_query`) and only rows that query it are
    trained: there its future is an exogenous plan, so those rows teach p(others | do(ego plan)) and
    p(ego, others | do(agent j's plan)); a marginal row, or a row querying another agent, would teach
    that drivers brake or swerve at random, which is not the deployment marginal.
    """
    tc = config.train
    batch = sample_batch(
        data,
        scenes,
        rng,
        tc.max_targets,
        tc.conditional_fraction,
        tc.queries_per_scene,
        1.0 if interventional else tc.ego_query_fraction,
        tc.interacting_query_fraction,
    )
    if interventional:
        designated = data.designated_query(scenes)[:, None]  # -1: the designated agent is not in the features
        planned_row = ((batch["query_agent"] == designated) & (designated >= 0)).astype(np.float32)  # (B, Q)
        batch["target_valid"] = batch["target_valid"] * planned_row[:, :, None, None]
    return batch


class _Means:
    """Weighted running means of logged floats, NaN entries skipped."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.weights: dict[str, float] = {}

    def add(self, values: dict[str, float], weight: float = 1.0) -> None:
        for k, v in values.items():
            if math.isfinite(v):
                self.sums[k] = self.sums.get(k, 0.0) + v * weight
                self.weights[k] = self.weights.get(k, 0.0) + weight

    def means(self) -> dict[str, float]:
        return {k: v / self.weights[k] for k, v in self.sums.items()}


def control_metrics(
    model: CBPModel,
    scenes: Sequence[Scene],
    max_queries: int = 8,
    counterfactuals: str | os.PathLike[str] | None = None,
    counterfactual_scenes: int = 20,
) -> dict[str, float]:
    """The evaluation controls on a few scenes, as flat floats for the metrics log.

    Args:
        model: the network (evaluated in eval mode; the caller restores train mode).
        scenes: scenes with ground truth (held out, or training scenes for a learnability check).
        max_queries: query vehicles per scene.
        counterfactuals: a counterfactual folder whose first ``counterfactual_scenes`` scenes give
            ``ctrl_cf_shift_ratio`` and ``ctrl_cf_plan_gain`` (`evaluate.interventional_scores`).
        counterfactual_scenes: how many.

    Returns:
        ``ctrl_marginal_wade6``, ``ctrl_conditional_wade6``, ``ctrl_minade6`` (conditional),
        ``ctrl_cv_ade``, ``ctrl_conditional_gain`` and ``ctrl_wrong_query_gain`` (relative wADE^6
        reductions of the true and the shuffled query), ``ctrl_lf_cross_gain`` (the true query's on
        leader/follower + crossing pairs), ``ctrl_brake_shift_m`` / ``ctrl_brake_required_m``
        (medians of the brake test).
    """
    from cbp_prio.model.evaluate import interventional_scores, score_pairs, summarise

    model.eval()
    s = summarise(score_pairs(model, scenes, max_queries=max_queries, progress=False))
    bt = s["brake_test"]
    extra: dict[str, float] = {}
    if counterfactuals is not None:
        cf = interventional_scores(model, counterfactuals, counterfactual_scenes)
        extra = {
            "ctrl_cf_shift_ratio": cf.get("endpoint_shift_ratio", math.nan),
            "ctrl_cf_plan_gain": cf.get("conditional_plan_reduction", math.nan),
        }
    return {
        **extra,
        "ctrl_marginal_wade6": s["marginal"]["wade6"],
        "ctrl_conditional_wade6": s["conditional"]["wade6"],
        "ctrl_minade6": s["conditional"]["minade6"],
        "ctrl_cv_ade": s["constant_velocity"]["wade6"],
        "ctrl_conditional_gain": s["conditional_wade6_reduction"],
        "ctrl_wrong_query_gain": s["conditional_shuffled_wade6_reduction"],
        "ctrl_lf_cross_gain": s["by_pair_type"]["leader_follower+crossing"]["conditional_wade6_reduction"],
        "ctrl_brake_shift_m": bt.get("predicted_shift_m_median", math.nan),
        "ctrl_brake_required_m": bt.get("required_shift_m_median", math.nan),
    }


def _load_features_once(
    data_dir: str | os.PathLike[str],
    config: ExperimentConfig,
    rank: int,
    world: int,
    progress: bool,
    max_scenes: int | None = None,
) -> FeatureArrays:
    """`FeatureArrays.load` with the cache built by rank 0 alone; the other ranks wait, then read it.

    Without this every rank built every missing cache file (the work done ``world`` times over,
    ~10 min wasted per fresh data folder on two cores).
    """
    if world > 1 and rank != 0:
        torch.distributed.barrier()  # wait for rank 0's build
    data = FeatureArrays.load(data_dir, config.features, max_scenes=max_scenes, progress=progress and rank == 0)
    if world > 1 and rank == 0:
        torch.distributed.barrier()  # the cache is complete: release the others
    return data


def _lr(step: int, config: ExperimentConfig) -> float:
    tc = config.train
    if step < tc.warmup_steps:
        return tc.learning_rate * (step + 1) / tc.warmup_steps
    frac = (step - tc.warmup_steps) / max(1, tc.steps - tc.warmup_steps)
    return tc.learning_rate * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, frac))))


_P = ParamSpec("_P")


def build_model(config: ExperimentConfig) -> CBPModel:
    """A freshly initialised model, seeded by the training seed."""
    torch.manual_seed(config.train.seed)
    return CBPModel(config.model, config.features)


def _holding_out_dir(fn: Callable[_P, Path]) -> Callable[_P, Path]:
    """`train` holding its run folder's lock (rank 0 alone writes there), after removing a killed run's temp files."""

    @functools.wraps(fn)
    def locked(*args: _P.args, **kwargs: _P.kwargs) -> Path:
        if int(os.environ.get("RANK", "0")) != 0:
            return fn(*args, **kwargs)
        out_dir = inspect.signature(fn).bind(*args, **kwargs).arguments["out_dir"]
        with folder_lock(out_dir, "cbp-prio train"):
            remove_leftovers(out_dir)
            return fn(*args, **kwargs)

    return locked


@_holding_out_dir
def train(
    data_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: ExperimentConfig,
    *,
    resume: bool = False,
    init_from: str | os.PathLike[str] | None = None,
    max_scenes: int | None = None,
    progress: bool = True,
    control_data: str | os.PathLike[str] | None = None,
    control_scenes: int = 64,
    interventional_data: str | os.PathLike[str] | None = None,
    control_counterfactuals: str | os.PathLike[str] | None = None,
    stop_at_step: int | None = None,
) -> Path:
    """Train a CBP model.

    Args:
        data_dir: generated scenes (``cbp-prio generate``).
        out_dir: run folder: ``checkpoint.pt`` (full state), ``model.pt`` (weights + config + meta),
            ``metrics.jsonl``, ``config.json``.
        config: the experiment.
        resume: continue from ``out_dir/checkpoint.pt`` exactly.
        init_from: warm start: initial weights from this ``model.pt`` (same model config), with a
            fresh optimiser and learning-rate schedule; recorded in the meta (``init_from``, and the
            steps and time of that model added to this run's).
        max_scenes: use only the first scenes of the data.
        progress: show a progress bar (rank 0).
        control_data: a data folder whose first ``control_scenes`` scenes (stratified across network
            kinds) are scored with `control_metrics` at every checkpoint (the ``ctrl_*`` keys of the
            metrics log): held-out scenes for learning curves, training scenes for a learnability check.
        control_scenes: how many scenes of ``control_data``.
        control_counterfactuals: a counterfactual folder also scored at every checkpoint
            (``ctrl_cf_*`` keys; needs ``control_data``).
        interventional_data: a shard folder of counterfactual-branch scenes
            (`cbp_prio.model.interventional`); ``config.train.interventional_fraction`` of every
            batch is drawn from it. Keep the folder fixed for the run so ``--resume`` is exact.
        stop_at_step: stop after this step (checkpoint and ``model.pt`` written there) although the
            schedule runs to ``config.train.steps``; ``resume`` later continues exactly as if the
            run had not stopped (how a run stopped by hand is reproduced, e.g. ``training/cbp_v2``).

    Returns:
        Path of ``model.pt``.

    Raises:
        ValueError: ``stop_at_step`` below 1.
        FileNotFoundError: ``resume`` without a checkpoint in ``out_dir``.
        FolderLockedError: another run holds ``out_dir``.
    """
    if stop_at_step is not None and stop_at_step < 1:
        raise ValueError(f"stop_at_step: expected a step >= 1, got {stop_at_step}")
    from tqdm import tqdm

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1 and not torch.distributed.is_initialized():
        # rank 0 may spend minutes building the feature cache while the others wait at a barrier
        torch.distributed.init_process_group("gloo", timeout=datetime.timedelta(hours=2))
    tc = config.train
    if tc.threads > 0:
        torch.set_num_threads(tc.threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / CHECKPOINT_NAME
    if resume and not ckpt_path.exists():  # said before the feature cache is built
        raise FileNotFoundError(f"{ckpt_path}: no checkpoint to resume from (the run stopped before its first "
                                "checkpoint); start it again without --resume")

    data = _load_features_once(data_dir, config, rank, world, progress, max_scenes=max_scenes)
    n_val = max(1, min(256, data.num_scenes // 100))
    train_scenes = data.num_scenes - n_val
    if train_scenes < 1:
        raise ValueError(f"{data_dir}: {data.num_scenes} scenes is too few to train on")

    inter: FeatureArrays | None = None
    if tc.interventional_fraction > 0:
        if interventional_data is None:
            raise ValueError("interventional_fraction > 0 needs interventional_data")
        inter = _load_features_once(interventional_data, config, rank, world, progress)

    model = build_model(config)
    prior: dict[str, Any] = {}
    if init_from is not None:
        init_model, init_config, prior = load_model(init_from)
        if init_config.model != config.model:
            raise ValueError(f"{init_from}: model config differs from the one given; cannot warm start")
        model.load_state_dict(init_model.state_dict())
        prior = {
            "init_from": str(init_from),
            "prior_steps": int(prior.get("steps", 0)) + int(prior.get("prior_steps", 0)),
            "prior_train_time_s": float(prior.get("train_time_s", 0.0)) + float(prior.get("prior_train_time_s", 0.0)),
        }
    optim = torch.optim.AdamW(model.parameters(), lr=tc.learning_rate, weight_decay=tc.weight_decay)
    start, elapsed = 0, 0.0
    if resume:
        blob = load_weights_only(ckpt_path, ckpt_path)
        if config_from_checkpoint(blob["config"], ckpt_path) != config:
            raise ValueError(f"{ckpt_path}: config differs from the one given; resume with the same arguments")
        model.load_state_dict(blob["model"])
        optim.load_state_dict(blob["optimizer"])
        start, elapsed = int(blob["step"]), float(blob["elapsed_s"])
    net: torch.nn.Module = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model)

    metrics_path = out / METRICS_NAME
    if rank == 0:
        write_text_atomic(out / "config.json", json.dumps(config.to_dict(), indent=2))
        kept = [row for row in read_jsonl(metrics_path) if int(row.get("step", 0)) <= start] if resume else []
        write_text_atomic(metrics_path, "".join(json.dumps(row) + "\n" for row in kept))  # a torn last line dropped

    def val_loss() -> dict[str, float]:
        model.eval()
        rng = np.random.default_rng([tc.seed, 999_999])
        idx = np.arange(train_scenes, data.num_scenes)
        sums = _Means()
        with torch.no_grad():
            for i in range(0, idx.size, tc.batch_size):
                b = to_tensors(_batch(data, idx[i : i + tc.batch_size], rng, config))
                _, m = compute_loss(model, b, config)
                sums.add(m, len(idx[i : i + tc.batch_size]))
            out = {f"val_{k}": v for k, v in sums.means().items()}
            if control_set:
                out.update(control_metrics(model, control_set, counterfactuals=control_counterfactuals))
        model.train()
        return out

    control_set: list[Scene] = []
    if control_data is not None and rank == 0:
        from itertools import islice

        from cbp_prio.sources.shards import iter_stratified

        control_set = list(islice(iter_stratified(control_data), control_scenes))
    trained_on = data_summary(data_dir)

    def save(step: int) -> None:
        meta = {
            "steps": step,
            "train_time_s": elapsed,
            "world_size": world,
            "train_scenes": train_scenes,
            "batch_size": tc.batch_size,
            "data_dir": str(data_dir),
            "data": trained_on,
            "interventional_data": None if inter is None else data_summary(interventional_data or ""),
            "interventional_scenes": None if inter is None else inter.num_scenes,
            **prior,
        }
        # model.pt first: the checkpoint is what --resume continues from, so a kill between the two
        # files is redone by the rerun (the other order left the final model.pt a checkpoint behind)
        save_atomic({"config": config.to_dict(), "model": model.state_dict(), "meta": meta}, out / MODEL_NAME)
        save_atomic(
            {
                "config": config.to_dict(),
                "model": model.state_dict(),
                "optimizer": optim.state_dict(),
                "step": step,
                "elapsed_s": elapsed,
            },
            ckpt_path,
        )

    model.train()
    bar = tqdm(total=tc.steps, initial=start, desc="train", disable=not progress or rank != 0, smoothing=0.05)
    running = _Means()
    end = tc.steps if stop_at_step is None else min(tc.steps, stop_at_step)
    for step in range(start, end):
        t0 = time.perf_counter()
        rng = np.random.default_rng([tc.seed, rank, step])
        n_int = 0 if inter is None else int(round(tc.batch_size * tc.interventional_fraction))
        parts = [_batch(data, rng.integers(0, train_scenes, tc.batch_size - n_int), rng, config)]
        if inter is not None and n_int:
            parts.append(_batch(inter, rng.integers(0, inter.num_scenes, n_int), rng, config, interventional=True))
        batch = to_tensors(concat_batches(parts))
        for group in optim.param_groups:
            group["lr"] = _lr(step, config)
        loss, m = compute_loss(net, batch, config)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        m["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip))
        optim.step()
        elapsed += time.perf_counter() - t0
        running.add(m)
        done = step + 1
        if rank == 0:
            bar.update(1)
            checkpoint_step = done % tc.checkpoint_every == 0 or done == end
            if done % tc.log_every == 0 or checkpoint_step:  # every checkpoint gets its validation row
                row: dict[str, float] = {
                    "step": done,
                    "samples": done * tc.batch_size * world,
                    "lr": _lr(step, config),
                    "time_s": round(elapsed, 2),
                }
                row.update({k: round(v, 4) for k, v in running.means().items()})
                if checkpoint_step:
                    row.update({k: round(v, 4) for k, v in val_loss().items()})
                bar.set_postfix(loss=row["loss"], wade=row["wade"])
                with metrics_path.open("a") as fh:
                    fh.write(json.dumps(row) + "\n")
            if checkpoint_step:
                save(done)
        if done % tc.log_every == 0:
            running = _Means()
    bar.close()
    if world > 1:
        torch.distributed.barrier()
    return out / MODEL_NAME


def with_overrides(config: ExperimentConfig, **train_overrides: Any) -> ExperimentConfig:
    """Config with some `TrainConfig` fields replaced."""
    return replace(config, train=replace(config.train, **train_overrides))
