"""Training data: scene shards → cached feature arrays → sampled (query, targets) batches.

Features come from `cbp_prio.features.build_features` / `stack_features` (the runtime's own code
path). They are cached once per shard under ``DATA_DIR/features-<hash>/`` (atomic writes, so an
interrupted build resumes), then held in memory in compact dtypes.

Shapes: S scenes, A agents (padded), H history, L lanes, P points, F future steps, B batch,
N targets per sample.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cbp_prio.config import AgentType, FeatureConfig
from cbp_prio.features import build_features, stack_features
from cbp_prio.io_utils import atomic_directory, open_atomic, sha256_bytes

_COMPACT = {
    "agent_history": np.float16,
    "agent_history_valid": np.bool_,
    "agent_valid": np.bool_,
    "lane_points": np.float16,
    "lane_valid": np.bool_,
    "future_valid": np.bool_,
    "agent_type": np.int8,
}
TRAIN_MAX_AGENTS = 64
TRAIN_MAX_LANES = 64


def _cache_dir(data_dir: Path, features: FeatureConfig) -> Path:
    key = sha256_bytes(json.dumps(asdict(features), sort_keys=True).encode())[:10]
    return data_dir / f"features-{key}"


def _build_one(args: tuple[str, str, FeatureConfig]) -> str:
    from cbp_prio.sources.shards import read_shard

    shard, out, features = args
    scenes = read_shard(Path(shard))
    feats = [build_features(s, features) for s in scenes]
    arrays = stack_features(feats, num_agents=TRAIN_MAX_AGENTS, num_lanes=TRAIN_MAX_LANES)
    compact = {k: v.astype(_COMPACT.get(k, v.dtype)) for k, v in arrays.items()}
    with open_atomic(out) as fh:
        np.savez(fh, **compact)  # type: ignore[arg-type]
    return out


def _merge(parts: Sequence[Path], merged: Path) -> None:
    """Concatenate per-shard caches into one ``.npy`` per array (memory-mapped by every reader).

    Written key by key into a temp folder that is renamed at the end, so a reader never sees a
    partial merge; several training processes then share one copy in the page cache.
    """
    with atomic_directory(merged) as tmp:
        with np.load(parts[0]) as first:
            keys = list(first.files)
        for key in keys:
            chunks = []
            for part in parts:
                with np.load(part) as data:
                    chunks.append(data[key])
            np.save(tmp / f"{key}.npy", np.concatenate(chunks))
            del chunks
        (tmp / "complete").write_text("ok\n")


@dataclass(frozen=True, eq=False)
class FeatureArrays:
    """All scenes of a data folder as stacked compact arrays (keys as `stack_features`).

    Attributes:
        arrays: name -> (S, ...) array.
        interacting: scene index -> (A',) bool, which agents lead, follow or cross one of the
            scene's targets; filled by `sample_batch` the first time a scene needs it (it depends on
            the scene alone, and recomputing it was a third of a training step); recomputed when a
            batch pads the scene to more agents than A'.
    """

    arrays: dict[str, np.ndarray]
    interacting: dict[int, np.ndarray] = field(default_factory=dict, repr=False)

    @property
    def num_scenes(self) -> int:
        """S."""
        return int(self.arrays["agent_valid"].shape[0])

    @staticmethod
    def load(
        data_dir: str | os.PathLike[str],
        features: FeatureConfig,
        workers: int = 2,
        max_scenes: int | None = None,
        progress: bool = True,
    ) -> FeatureArrays:
        """Build (or reuse) the per-shard feature cache of a data folder and load it.

        Args:
            data_dir: folder written by ``cbp-prio generate``.
            features: feature configuration (the cache is keyed by it).
            workers: processes building missing cache files.
            max_scenes: keep only the first scenes (shards in order; only the shards needed are built).
            progress: show a progress bar.

        Returns:
            The stacked arrays.
        """
        from tqdm import tqdm

        from cbp_prio.sources.shards import list_shards, load_index

        root = Path(data_dir)
        shards = list_shards(root)
        if not shards:
            raise FileNotFoundError(f"{root}: no scene shards (run `cbp-prio generate --out {root}` first)")
        if max_scenes is not None:  # only the leading shards that hold the first max_scenes are built
            counts = np.cumsum([int(r["num_scenes"]) for r in load_index(root)["shards"]])
            shards = shards[: int(np.searchsorted(counts, max_scenes)) + 1]
        cache = _cache_dir(root, features)
        cache.mkdir(exist_ok=True)
        targets = [cache / s.name for s in shards]
        todo = [(str(s), str(t), features) for s, t in zip(shards, targets, strict=True) if not t.exists()]
        if todo:
            with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
                list(tqdm(pool.map(_build_one, todo), total=len(todo), desc="features", disable=not progress))
        merged = cache / f"all-{len(shards)}"  # the first len(shards) shards of the index
        if not (merged / "complete").exists():
            _merge(targets, merged)
        arrays = {p.stem: np.load(p, mmap_mode="r") for p in sorted(merged.glob("*.npy"))}
        if max_scenes is not None:
            arrays = {k: v[:max_scenes] for k, v in arrays.items()}
        return FeatureArrays(arrays)


def _interacting(
    xy: np.ndarray, heading: np.ndarray, fut: np.ndarray, fut_valid: np.ndarray, targets: np.ndarray
) -> np.ndarray:
    """(A,) bool: agents that lead, follow or cross one of ``targets`` (`cbp_prio.model.pairs`).

    Only the targets' rows of the crossing test are computed (the same values as the full matrix's).
    """
    from cbp_prio.model.pairs import PairConfig, crossing_rows, leader_matrix

    cfg = PairConfig(path_stride=4)
    leads = leader_matrix(xy, heading, fut, fut_valid, cfg)
    related = leads[targets] | leads[:, targets].T | crossing_rows(xy, fut, fut_valid, leads, targets, cfg)
    return np.asarray(related.any(axis=0), bool)


def sample_batch(
    data: FeatureArrays,
    scene_index: Sequence[int] | np.ndarray,
    rng: np.random.Generator,
    max_targets: int,
    conditional_fraction: float,
    queries_per_scene: int = 1,
    ego_query_fraction: float = 0.0,
    interacting_query_fraction: float = 0.0,
) -> dict[str, np.ndarray]:
    """One training batch: per scene Q query rows (marginal or a query agent) and up to ``max_targets`` targets.

    With ``queries_per_scene`` Q = 1 the row is conditional with probability
    ``conditional_fraction``; with Q > 1 row 0 is the marginal query and rows 1.. are conditional,
    all decoded from one encoding of the scene. A conditional row's query agent is a vehicle whose
    whole future is known: the ego with probability ``ego_query_fraction`` (when its future is
    known), otherwise with probability ``interacting_query_fraction`` one that leads, follows or
    crosses a target (when there is one), otherwise a uniform one; its ground-truth future is the
    query. Targets are the vehicles nearest the ego (features are sorted by distance, ego first)
    with at least one valid future step; a row's own query agent is masked out of its targets.

    Args:
        data: cached features.
        scene_index: (B,) scenes to use.
        rng: random generator (seeded per step for exact resume).
        max_targets: N.
        conditional_fraction: share of conditional samples when Q = 1.
        queries_per_scene: Q.
        ego_query_fraction: share of conditional rows querying the ego.
        interacting_query_fraction: share of the non-ego conditional rows querying an interacting agent.

    Returns:
        float32 model inputs trimmed to the batch's largest A and L, plus ``agent_speed``,
        ``query_xy`` (B, Q, F, 2), ``query_agent`` (B, Q), ``predict_index`` (B, N),
        ``predict_valid`` (B, N), ``target_xy`` (B, N, F, 2), ``target_valid`` (B, Q, N, F).
    """
    if queries_per_scene < 1:
        raise ValueError(f"queries_per_scene must be >= 1, got {queries_per_scene}")
    idx = np.asarray(scene_index)
    arr = data.arrays
    agent_valid = arr["agent_valid"][idx]
    lane_any = arr["lane_valid"][idx].any(axis=2)
    A = max(1, int(agent_valid.sum(1).max()))
    L = int(lane_any.sum(1).max())
    out: dict[str, np.ndarray] = {}
    for k in ("agent_history", "agent_history_valid", "agent_valid", "agent_xy", "agent_heading", "agent_speed"):
        out[k] = arr[k][idx][:, :A].astype(np.float32)
    out["lane_points"] = arr["lane_points"][idx][:, :L].astype(np.float32)
    out["lane_valid"] = arr["lane_valid"][idx][:, :L].astype(np.float32)
    fut = arr["future_xy"][idx][:, :A]
    fut_valid = arr["future_valid"][idx][:, :A]
    types = arr["agent_type"][idx][:, :A]
    B, F, Q = idx.shape[0], fut.shape[2], queries_per_scene

    vehicle = (types == AgentType.VEHICLE) & agent_valid[:, :A]
    query_xy = np.zeros((B, Q, F, 2), np.float32)
    query_agent = np.full((B, Q), -1, np.int64)
    predict_index = np.zeros((B, max_targets), np.int64)
    predict_valid = np.zeros((B, max_targets), np.float32)
    for b in range(B):
        cand = np.flatnonzero(vehicle[b] & fut_valid[b].any(axis=1))[:max_targets]
        predict_index[b, : cand.size] = cand
        predict_valid[b, : cand.size] = 1.0
        full = np.flatnonzero(vehicle[b] & fut_valid[b].all(axis=1))
        if not full.size:
            continue
        related: np.ndarray | None = None
        for r in range(Q):
            if Q == 1:
                if rng.random() >= conditional_fraction:
                    continue
            elif r == 0:
                continue
            u = rng.random()
            if u < ego_query_fraction and full[0] == 0:
                q = 0
            else:
                pool = full
                if rng.random() < interacting_query_fraction and cand.size:
                    if related is None:  # a function of the scene alone: computed once, then remembered
                        related = data.interacting.get(int(idx[b]))
                        if related is None or related.size < A:  # (pairwise values: a longer padding A
                            # changes none of the scene's own entries)
                            related = _interacting(
                                out["agent_xy"][b], out["agent_heading"][b], fut[b], fut_valid[b], cand
                            )
                            data.interacting[int(idx[b])] = related
                    inter = full[related[full]]
                    pool = inter if inter.size else full
                q = int(rng.choice(pool))
            query_agent[b, r] = q
            query_xy[b, r] = fut[b, q]
    rows = np.arange(B)[:, None]
    out["query_xy"] = query_xy
    out["query_agent"] = query_agent
    out["predict_index"] = predict_index
    out["predict_valid"] = predict_valid
    out["target_xy"] = fut[rows, predict_index].astype(np.float32)
    tv = fut_valid[rows, predict_index] & (predict_valid[..., None] > 0)  # (B, N, F)
    not_query = predict_index[:, None, :] != query_agent[:, :, None]  # (B, Q, N)
    out["target_valid"] = (tv[:, None] & not_query[..., None]).astype(np.float32)
    return out


_AGENT_AXIS_KEYS = ("agent_history", "agent_history_valid", "agent_valid", "agent_xy", "agent_heading", "agent_speed")
_LANE_AXIS_KEYS = ("lane_points", "lane_valid")


def concat_batches(batches: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Join batches of `sample_batch` (same Q and N) along the scene axis, zero-padding A and L.

    Args:
        batches: batches, each trimmed to its own largest A and L.

    Returns:
        One batch (padding is invalid: masks are 0 there; agent indices are unchanged).
    """
    if len(batches) == 1:
        return dict(batches[0])
    A = max(b["agent_valid"].shape[1] for b in batches)
    L = max(b["lane_valid"].shape[1] for b in batches)
    out: dict[str, np.ndarray] = {}
    for key in batches[0]:
        parts = []
        for b in batches:
            v = b[key]
            pad = [(0, 0)] * v.ndim
            if key in _AGENT_AXIS_KEYS:
                pad[1] = (0, A - v.shape[1])
            elif key in _LANE_AXIS_KEYS:
                pad[1] = (0, L - v.shape[1])
            parts.append(np.pad(v, pad))
        out[key] = np.concatenate(parts)
    return out
