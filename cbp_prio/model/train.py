"""The training loop: seeded, resumable exactly, checkpointed atomically, data-parallel under torchrun.

Each step draws its batch from ``numpy.random.default_rng([seed, rank, step])``, so a resumed run
sees exactly the batches the interrupted one would have. Under ``torchrun --nproc_per_node W``
(gloo backend) every rank draws its own batch and gradients are averaged by DDP; rank 0 writes
checkpoints and the metrics log.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cbp_prio.features import ENCODER_INPUTS
from cbp_prio.io_utils import atomic_path
from cbp_prio.model.config import ExperimentConfig
from cbp_prio.model.data import FeatureArrays, sample_batch
from cbp_prio.model.losses import closest_mode_nll, overlap_loss
from cbp_prio.model.network import CBPModel, GMMTensors

CHECKPOINT_NAME = "checkpoint.pt"
MODEL_NAME = "model.pt"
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


def _gmm_nll(gmm: GMMTensors, target_xy: Tensor, target_valid: Tensor) -> tuple[Tensor, Tensor]:
    B, Q, N, K, F, _ = gmm.means.shape
    nll, _ = closest_mode_nll(
        gmm.logits.reshape(-1, K),
        gmm.means.reshape(-1, K, F, 2),
        gmm.log_sigmas.reshape(-1, K, F, 2),
        gmm.rho.reshape(-1, K, F),
        target_xy.reshape(-1, F, 2),
        target_valid.reshape(-1, F),
    )
    rows = (target_valid.reshape(-1, F).sum(-1) > 0).to(nll.dtype)
    return nll.sum() / rows.sum().clamp(min=1.0), rows.sum()


def compute_loss(
    model: torch.nn.Module, batch: dict[str, Tensor], config: ExperimentConfig
) -> tuple[Tensor, dict[str, float]]:
    """Total loss of one batch and its parts.

    Args:
        model: a `CBPModel` (or a DDP wrapper of one).
        batch: tensors from `sample_batch`.
        config: the experiment (loss weights).

    Returns:
        Scalar loss and a dict of logged floats.
    """
    refined, first = model(*(batch[k] for k in MODEL_INPUT_NAMES))
    assert first is not None
    tgt_xy = batch["target_xy"][:, None]
    tgt_valid = batch["target_valid"][:, None]
    nll2, _ = _gmm_nll(refined, tgt_xy, tgt_valid)
    nll1, _ = _gmm_nll(first, tgt_xy, tgt_valid)
    lc = config.loss
    B, Q, N, K, F, _ = refined.means.shape
    ov = overlap_loss(
        refined.logits.reshape(B * Q, N, K),
        refined.means.reshape(B * Q, N, K, F, 2),
        batch["predict_valid"][:, None].expand(B, Q, N).reshape(B * Q, N),
        lc.overlap_alpha_m2,
        lc.overlap_stride,
    )
    loss = nll2 + lc.first_decoding_weight * nll1 + lc.overlap_weight * ov
    with torch.no_grad():
        probs = torch.softmax(refined.logits, -1)
        err = torch.linalg.vector_norm(refined.means - tgt_xy[..., None, :, :], dim=-1)  # (B,Q,N,K,F)
        valid = tgt_valid[..., None, :]
        ade = (err * valid).sum(-1) / valid.sum(-1).clamp(min=1.0)
        rows = (tgt_valid.sum(-1) > 0).to(ade.dtype)
        wade = ((probs * ade).sum(-1) * rows).sum() / rows.sum().clamp(min=1.0)
        minade = (ade.min(-1).values * rows).sum() / rows.sum().clamp(min=1.0)
    return loss, {
        "loss": float(loss.detach()),
        "nll": float(nll2.detach()),
        "nll_first": float(nll1.detach()),
        "overlap": float(ov.detach()),
        "wade": float(wade),
        "minade": float(minade),
    }


def _atomic_torch_save(obj: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def _lr(step: int, config: ExperimentConfig) -> float:
    tc = config.train
    if step < tc.warmup_steps:
        return tc.learning_rate * (step + 1) / tc.warmup_steps
    frac = (step - tc.warmup_steps) / max(1, tc.steps - tc.warmup_steps)
    return tc.learning_rate * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, frac))))


def data_summary(data_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """What a model was trained or evaluated on: the generator's arguments, seeds and counts.

    Args:
        data_dir: a folder written by ``cbp-prio generate``.

    Returns:
        ``{"dir", "arguments", "seed_policy", "summary"}`` from its ``index.json``.
    """
    from cbp_prio.sources.shards import load_index

    index = load_index(data_dir)
    return {
        "dir": str(data_dir),
        "arguments": index.get("arguments"),
        "seed_policy": index.get("seed_policy"),
        "summary": index.get("summary"),
    }


def build_model(config: ExperimentConfig) -> CBPModel:
    """A freshly initialised model, seeded by the training seed."""
    torch.manual_seed(config.train.seed)
    return CBPModel(config.model, config.features)


def load_model(path: str | os.PathLike[str]) -> tuple[CBPModel, ExperimentConfig, dict[str, Any]]:
    """Load a `model.pt` or `checkpoint.pt`.

    Args:
        path: the file, or a run/models folder holding ``model.pt``.

    Returns:
        The model in eval mode, its config, and the file's metadata dict.
    """
    p = Path(path)
    if p.is_dir():
        p = p / MODEL_NAME
    if not p.exists():
        raise FileNotFoundError(f"{p}: no model checkpoint")
    blob = torch.load(p, map_location="cpu", weights_only=False)
    config = ExperimentConfig.from_dict(blob["config"])
    model = CBPModel(config.model, config.features)
    model.load_state_dict(blob["model"])
    model.eval()
    return model, config, blob.get("meta", {})


def train(
    data_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: ExperimentConfig,
    *,
    resume: bool = False,
    init_from: str | os.PathLike[str] | None = None,
    max_scenes: int | None = None,
    progress: bool = True,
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

    Returns:
        Path of ``model.pt``.
    """
    from tqdm import tqdm

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("gloo")
    tc = config.train
    if tc.threads > 0:
        torch.set_num_threads(tc.threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / CHECKPOINT_NAME

    data = FeatureArrays.load(data_dir, config.features, max_scenes=max_scenes, progress=progress and rank == 0)
    n_val = max(1, min(256, data.num_scenes // 100))
    train_scenes = data.num_scenes - n_val
    if train_scenes < 1:
        raise ValueError(f"{data_dir}: {data.num_scenes} scenes is too few to train on")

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
        if not ckpt_path.exists():
            raise FileNotFoundError(f"{ckpt_path}: nothing to resume")
        blob = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if blob["config"] != config.to_dict():
            raise ValueError(f"{ckpt_path}: config differs from the one given; resume with the same arguments")
        model.load_state_dict(blob["model"])
        optim.load_state_dict(blob["optimizer"])
        start, elapsed = int(blob["step"]), float(blob["elapsed_s"])
    net: torch.nn.Module = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model)

    metrics_path = out / METRICS_NAME
    if rank == 0:
        (out / "config.json").write_text(json.dumps(config.to_dict(), indent=2))
        kept = []
        if resume and metrics_path.exists():
            kept = [ln for ln in metrics_path.read_text().splitlines() if ln and json.loads(ln)["step"] <= start]
        metrics_path.write_text("".join(ln + "\n" for ln in kept))

    def val_loss() -> dict[str, float]:
        model.eval()
        rng = np.random.default_rng([tc.seed, 999_999])
        idx = np.arange(train_scenes, data.num_scenes)
        sums: dict[str, float] = {}
        with torch.no_grad():
            for i in range(0, idx.size, tc.batch_size):
                b = to_tensors(
                    sample_batch(data, idx[i : i + tc.batch_size], rng, tc.max_targets, tc.conditional_fraction)
                )
                _, m = compute_loss(model, b, config)
                for k, v in m.items():
                    sums[k] = sums.get(k, 0.0) + v * len(idx[i : i + tc.batch_size])
        model.train()
        return {f"val_{k}": v / idx.size for k, v in sums.items()}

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
            **prior,
        }
        _atomic_torch_save(
            {
                "config": config.to_dict(),
                "model": model.state_dict(),
                "optimizer": optim.state_dict(),
                "step": step,
                "elapsed_s": elapsed,
            },
            ckpt_path,
        )
        _atomic_torch_save({"config": config.to_dict(), "model": model.state_dict(), "meta": meta}, out / MODEL_NAME)

    model.train()
    bar = tqdm(total=tc.steps, initial=start, desc="train", disable=not progress or rank != 0, smoothing=0.05)
    running: dict[str, float] = {}
    for step in range(start, tc.steps):
        t0 = time.perf_counter()
        rng = np.random.default_rng([tc.seed, rank, step])
        batch = to_tensors(
            sample_batch(
                data, rng.integers(0, train_scenes, tc.batch_size), rng, tc.max_targets, tc.conditional_fraction
            )
        )
        for group in optim.param_groups:
            group["lr"] = _lr(step, config)
        loss, m = compute_loss(net, batch, config)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        optim.step()
        elapsed += time.perf_counter() - t0
        for k, v in m.items():
            running[k] = running.get(k, 0.0) + v
        done = step + 1
        if rank == 0:
            bar.update(1)
            if done % tc.log_every == 0 or done == tc.steps:
                n = tc.log_every if done % tc.log_every == 0 else done % tc.log_every
                row: dict[str, float] = {"step": done, "lr": _lr(step, config), "time_s": round(elapsed, 2)}
                row.update({k: round(v / n, 4) for k, v in running.items()})
                if done % tc.checkpoint_every == 0 or done == tc.steps:
                    row.update({k: round(v, 4) for k, v in val_loss().items()})
                bar.set_postfix(loss=row["loss"], wade=row["wade"])
                with metrics_path.open("a") as fh:
                    fh.write(json.dumps(row) + "\n")
            if done % tc.checkpoint_every == 0 or done == tc.steps:
                save(done)
        if done % tc.log_every == 0:
            running = {}
    bar.close()
    if world > 1:
        torch.distributed.barrier()
    return out / MODEL_NAME


def with_overrides(config: ExperimentConfig, **train_overrides: Any) -> ExperimentConfig:
    """Config with some `TrainConfig` fields replaced."""
    return replace(config, train=replace(config.train, **train_overrides))
