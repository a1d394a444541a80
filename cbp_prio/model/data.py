"""Training data: scene shards → cached feature arrays → sampled (query, targets) batches.

Features come from `cbp_prio.features.build_features` / `stack_features` (the runtime's own code
path). They are cached under ``DATA_DIR/features-<hash of the feature config>/``, then held in
memory in compact dtypes:

- ``<shard stem>-<sha256[:16] of the shard>.npz``: the features of one source shard (atomic writes,
  so an interrupted build resumes shard by shard);
- ``all-<n>-<key>/``: the first n shards of the index concatenated, one ``.npy`` per array
  (memory-mapped by every reader), and ``cache.json``: the cache format, the feature config, per
  source shard its file, sha256, size and mtime, per array its file, sha256, size, mtime, shape
  and dtype. ``<key>`` hashes the format, the config and the sources' sha256, so a cache is found
  only for the shards it was built from.

`FeatureArrays.load` checks what it reuses. Sources: a shard whose index sha256 changed (the
folder was regenerated or a shard replaced and re-indexed) has another key, so its cache is built
again, with a message, and the stale one removed; a shard whose bytes no longer match the index
is refused (`cbp_prio.sources.shards.DataFolderError`). Arrays: a missing, truncated or changed
array is refused with `FeatureCacheError` naming its file (delete the ``all-*`` folder to rebuild),
and a build whose arrays are not finite is refused naming the source shard. Checks are fast by
default: a file whose size and mtime (ns) equal those recorded at write time is taken as written,
any other is hashed in full; ``verify="full"`` (and ``cbp-prio fsck DATA_DIR``) hashes every file.
Hashing runs at ~0.8 GB/s here (a 9 MB shard of 500 SUMO scenes in 11 ms); the cached arrays take
54 kB per scene, so a full check of 100,000 scenes hashes 5.4 GB, about 7 s, which the fast check
saves on every start. An index without sha256 (a folder written by hand) keys the cache by the
shards' own sha256, computed on every load.

Designated query agent. A shard whose index record lists ``query_index`` (one scene agent index per
scene: the agent whose future is an exogenous plan, e.g. agent j's own plan in the branch scenes of
`cbp_prio.model.interventional` with ``agent_plans``) gets a ``query_agent`` array: per scene the
feature index of that agent, -1 where the features do not keep it. Scenes of the other shards of
such a folder get 0 (the ego); a folder without ``query_index`` has no such array, and its cache is
the one it always was. `sample_batch` queries the designated agent where it would query the ego.

Shapes: S scenes, A agents (padded), H history, L lanes, P points, F future steps, B batch,
N targets per sample.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import zipfile
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from glob import escape as glob_escape
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np

from cbp_prio.config import AgentType, FeatureConfig
from cbp_prio.features import build_features, stack_features
from cbp_prio.io_utils import atomic_directory, folder_lock, open_atomic, remove_leftovers, sha256_bytes, sha256_file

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
CACHE_FORMAT: Final = 2
"""Version of the cache layout (bumped when the same shards would give other arrays or files)."""
CACHE_MANIFEST: Final = "cache.json"
QUERY_KEY: Final = "query_agent"
"""Cached (S,) int64 feature index of each scene's designated query agent (module docstring)."""
Verify = Literal["fast", "full"]
"""``fast``: trust a file whose size and mtime are those recorded at write time; ``full``: hash every file."""


class FeatureCacheError(ValueError):
    """A feature cache file is missing, damaged or changed after it was built; the message names the file."""


def _cache_dir(data_dir: Path, features: FeatureConfig) -> Path:
    key = sha256_bytes(json.dumps(asdict(features), sort_keys=True).encode())[:10]
    return data_dir / f"features-{key}"


def _settings(features: FeatureConfig) -> dict[str, Any]:
    """Everything besides the sources that decides the cached arrays."""
    return {
        "format": CACHE_FORMAT,
        "features": asdict(features),
        "max_agents": TRAIN_MAX_AGENTS,
        "max_lanes": TRAIN_MAX_LANES,
        "compact": {k: np.dtype(v).str for k, v in sorted(_COMPACT.items())},
    }


def _file_entry(path: Path) -> dict[str, Any]:
    st = path.stat()
    return {"file": path.name, "sha256": sha256_file(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _unchanged(path: Path, entry: Mapping[str, Any], verify: Verify) -> bool | None:
    """Whether a file is the one recorded: None when it is missing, else size + mtime (fast) or sha256."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    if st.st_size != entry.get("size"):
        return False
    if verify == "fast" and st.st_mtime_ns == entry.get("mtime_ns"):
        return True
    return sha256_file(path) == entry.get("sha256")


def _build_one(args: tuple[str, str, FeatureConfig, dict[str, Any]]) -> str:
    from cbp_prio.sources.shards import read_shard

    shard, out, features, record = args
    scenes = read_shard(Path(shard), record)  # checked against its index record
    feats = [build_features(s, features) for s in scenes]
    arrays = stack_features(feats, num_agents=TRAIN_MAX_AGENTS, num_lanes=TRAIN_MAX_LANES)
    compact = {k: v.astype(_COMPACT.get(k, v.dtype)) for k, v in arrays.items()}
    if record.get("query_index") is not None:
        compact[QUERY_KEY] = _designated(feats, record["query_index"], shard)
    for key, value in compact.items():
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            raise FeatureCacheError(
                f"{shard}: feature {key} is not finite in {int((~np.isfinite(value)).sum())} entries "
                f"(after conversion to {value.dtype}); not cached"
            )
    with open_atomic(out) as fh:
        np.savez(fh, **compact)  # type: ignore[arg-type]
    return out


def _designated(feats: Sequence[Any], query_index: Sequence[int], shard: str) -> np.ndarray:
    """(S,) int64 feature index of each scene's ``query_index`` agent (-1 where the features drop it)."""
    if len(query_index) != len(feats):
        raise FeatureCacheError(f"{shard}: query_index lists {len(query_index)} agents for {len(feats)} scenes")
    out = np.full(len(feats), -1, np.int64)
    for s, (f, j) in enumerate(zip(feats, query_index, strict=True)):
        hit = np.flatnonzero(f.agent_index[:TRAIN_MAX_AGENTS] == int(j))
        if hit.size:
            out[s] = hit[0]
    return out


def _merge(parts: Sequence[Path], merged: Path, manifest: dict[str, Any]) -> None:
    """Concatenate per-shard caches into one ``.npy`` per array (memory-mapped by every reader).

    Written key by key into a temp folder that is renamed at the end, so a reader never sees a
    partial merge; several training processes then share one copy in the page cache. Each array's
    sha256, size and mtime go into ``cache.json`` (written last). Where some parts have a designated
    query agent (`QUERY_KEY`), the scenes of the others get the ego (0).
    """
    with atomic_directory(merged) as tmp:
        names = [set(_read_part(part)) for part in parts]
        keys = list(_read_part(parts[0]))
        if any(QUERY_KEY in n for n in names) and QUERY_KEY not in keys:
            keys.append(QUERY_KEY)
        arrays: dict[str, Any] = {}
        for key in keys:
            chunks = [
                _read_part(part, key)[key] if key in n
                else np.zeros(_read_part(part, "agent_valid")["agent_valid"].shape[0], np.int64)
                for part, n in zip(parts, names, strict=True)
            ]
            value = np.concatenate(chunks)
            del chunks
            path = tmp / f"{key}.npy"
            np.save(path, value)
            arrays[key] = _file_entry(path) | {"shape": list(value.shape), "dtype": value.dtype.str}
        (tmp / CACHE_MANIFEST).write_text(json.dumps(manifest | {"arrays": arrays}, indent=1, sort_keys=True) + "\n")


def _read_part(part: Path, key: str | None = None) -> dict[str, np.ndarray]:
    """One array (or, with no key, just the names) of a per-shard part; a damaged part is named."""
    try:
        with np.load(part) as data:
            return {k: np.empty(0) for k in data.files} if key is None else {key: data[key]}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:  # a bad CRC is BadZipFile
        raise FeatureCacheError(f"{part}: unreadable feature cache part ({type(e).__name__}: {e}); delete it") from e


def read_cache_manifest(merged: Path) -> dict[str, Any]:
    """The ``cache.json`` of a merged feature cache (module docstring).

    Args:
        merged: an ``all-<n>-<key>`` folder.

    Returns:
        Its fields (``format``, ``features``, ``sources``, ``arrays``, ...).

    Raises:
        FeatureCacheError: missing (an older cache format, or not a cache) or malformed.
    """
    path = merged / CACHE_MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise FeatureCacheError(f"{path}: missing (an older cache format, or an interrupted build)") from e
    except (OSError, ValueError) as e:
        raise FeatureCacheError(f"{path}: unreadable ({type(e).__name__}: {e})") from e
    sources = manifest.get("sources") if isinstance(manifest, dict) else None
    arrays = manifest.get("arrays") if isinstance(manifest, dict) else None
    keys = {"file", "sha256", "size", "mtime_ns"}
    if not (isinstance(sources, list) and isinstance(arrays, dict)
            and all(isinstance(e, dict) and keys <= set(e) for e in [*sources, *arrays.values()])):
        raise FeatureCacheError(f"{path}: malformed (needs 'sources' and 'arrays' entries with {sorted(keys)})")
    return dict(manifest)


def open_cache(merged: Path, manifest: Mapping[str, Any], verify: Verify) -> dict[str, np.ndarray]:
    """The arrays of a merged feature cache, each checked against its ``cache.json`` and memory-mapped.

    Args:
        merged: the ``all-<n>-<key>`` folder.
        manifest: its `read_cache_manifest`.
        verify: ``fast`` or ``full`` (module docstring).

    Returns:
        Array name -> read-only memory map.

    Raises:
        FeatureCacheError: an array is missing, truncated, changed or unreadable (the message names it).
    """
    out: dict[str, np.ndarray] = {}
    for key, entry in sorted(manifest["arrays"].items()):
        path = merged / str(entry["file"])
        ok = _unchanged(path, entry, verify)
        if ok is None:
            raise FeatureCacheError(f"{path}: missing from the feature cache; delete {merged} to rebuild it")
        if not ok:
            size = path.stat().st_size
            if size != entry["size"]:
                what = f"truncated or extended: {size} bytes, {entry['size']} when written"
            else:
                what = f"sha256 differs from {CACHE_MANIFEST}" + _nonfinite_note(path)
            raise FeatureCacheError(f"{path}: {what} (changed after the cache was built); delete {merged} to rebuild")
        try:
            value = np.load(path, mmap_mode="r")
        except (OSError, ValueError) as e:
            raise FeatureCacheError(f"{path}: unreadable ({e}); delete {merged} to rebuild it") from e
        if list(value.shape) != list(entry["shape"]) or value.dtype.str != entry["dtype"]:
            raise FeatureCacheError(
                f"{path}: {value.dtype.str} {list(value.shape)}, {CACHE_MANIFEST} says {entry['dtype']} "
                f"{entry['shape']}; delete {merged} to rebuild it"
            )
        out[key] = value
    return out


def _nonfinite_note(path: Path) -> str:
    try:
        value = np.load(path, mmap_mode="r")
        bad = int((~np.isfinite(value)).sum()) if value.dtype.kind == "f" else 0
    except (OSError, ValueError):
        return ""
    return f", and {bad} of its values are not finite" if bad else ""


def _sources(root: Path, records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """(file, sha256, scenes[, query_index]) of each source shard: the index's sha256, or the file's own without one."""
    from cbp_prio.sources.shards import file_sha256

    out = []
    for rec in records:
        entry: dict[str, Any] = {
            "file": str(rec["file"]),
            "sha256": str(rec["sha256"]) if rec.get("sha256") is not None else file_sha256(root / str(rec["file"])),
            "num_scenes": int(rec["num_scenes"]),
        }
        if rec.get("query_index") is not None:  # part of the cache key only where a record has it
            entry["query_index"] = [int(j) for j in rec["query_index"]]
        out.append(entry)
    return out


def _check_sources(root: Path, manifest: Mapping[str, Any], verify: Verify) -> None:
    """Each source shard of a reused cache still has the bytes its index (and the cache) records."""
    from cbp_prio.sources.shards import INDEX_NAME, DataFolderError, ShardError

    for entry in manifest["sources"]:
        path = root / str(entry["file"])
        ok = _unchanged(path, entry, verify)
        if ok is None:
            raise ShardError(f"{path}: shard file is missing")
        if not ok:
            raise DataFolderError(
                f"{root}: {path.name}: sha256 differs from sha256 {str(entry['sha256'])[:16]}... in {INDEX_NAME} "
                "(the file was replaced or damaged after it was written)"
            )


def _remove_stale(cache: Path, keep: Path, sources: Sequence[Mapping[str, Any]], settings: Mapping[str, Any]) -> None:
    """Remove merged caches built from other versions of these sources or settings (and say so)."""
    current = [(s["file"], s["sha256"]) for s in sources]
    for old in sorted(cache.glob("all-*")):
        if old == keep or not old.is_dir():
            continue
        try:
            manifest = read_cache_manifest(old)
            theirs = [(s["file"], s["sha256"]) for s in manifest["sources"]]
            same_settings = all(manifest.get(k) == v for k, v in settings.items())
        except FeatureCacheError:
            theirs, same_settings = [], False  # an older cache format (no cache.json) or a damaged one
        n = min(len(theirs), len(current))
        if same_settings and n and theirs[:n] == current[:n]:
            continue  # a cache of more or fewer of the same shards (another max_scenes)
        print(f"features: {old} was built from other source shards or by an older cache format; removed, "
              f"rebuilt as {keep.name}", file=sys.stderr)
        shutil.rmtree(old, ignore_errors=True)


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

    def designated_query(self, scene_index: Sequence[int] | np.ndarray) -> np.ndarray:
        """Feature index of each scene's designated query agent (module docstring): the ego, unless the data names one.

        Args:
            scene_index: (B,) scenes.

        Returns:
            (B,) int64; 0 (the ego) for a folder without designated query agents, -1 where the
            designated agent is not among the features.
        """
        idx = np.asarray(scene_index)
        values = self.arrays.get(QUERY_KEY)
        return np.zeros(idx.shape[0], np.int64) if values is None else np.asarray(values[idx], np.int64)

    @staticmethod
    def load(
        data_dir: str | os.PathLike[str],
        features: FeatureConfig,
        workers: int = 2,
        max_scenes: int | None = None,
        progress: bool = True,
        verify: Verify = "fast",
    ) -> FeatureArrays:
        """Build (or reuse, after checking it) the feature cache of a data folder and load it.

        Args:
            data_dir: folder written by ``cbp-prio generate``.
            features: feature configuration (the cache is keyed by it).
            workers: processes building missing cache files.
            max_scenes: keep only the first scenes (shards in order; only the shards needed are built).
            progress: show a progress bar.
            verify: how reused files are checked (module docstring).

        Returns:
            The stacked arrays.

        Raises:
            FileNotFoundError: no shards in the folder.
            DataFolderError: a source shard differs from its index record.
            FeatureCacheError: a cache array is missing, damaged or not finite (names the file).
            FolderLockedError: another process is building this cache.
        """
        from cbp_prio.sources.shards import load_index

        root = Path(data_dir)
        records = load_index(root)["shards"]
        if not records:
            raise FileNotFoundError(f"{root}: no scene shards (run `cbp-prio generate --out {root}` first)")
        if max_scenes is not None:  # only the leading shards that hold the first max_scenes are built
            counts = np.cumsum([int(r["num_scenes"]) for r in records])
            records = records[: int(np.searchsorted(counts, max_scenes)) + 1]
        sources = _sources(root, records)
        settings = _settings(features)
        key = sha256_bytes(json.dumps({"settings": settings, "sources": sources}, sort_keys=True).encode())[:12]
        cache = _cache_dir(root, features)
        merged = cache / f"all-{len(records)}-{key}"  # the first len(records) shards of the index
        if not (merged / CACHE_MANIFEST).exists():
            _build(root, cache, merged, records, sources, settings, features, workers, progress)
        manifest = read_cache_manifest(merged)
        _check_sources(root, manifest, verify)
        arrays = open_cache(merged, manifest, verify)
        if max_scenes is not None:
            arrays = {k: v[:max_scenes] for k, v in arrays.items()}
        return FeatureArrays(arrays)


def _build(
    root: Path,
    cache: Path,
    merged: Path,
    records: Sequence[Mapping[str, Any]],
    sources: Sequence[dict[str, Any]],
    settings: dict[str, Any],
    features: FeatureConfig,
    workers: int,
    progress: bool,
) -> None:
    """Build the missing per-shard parts and the merged cache, holding the cache folder's lock."""
    from tqdm import tqdm

    with folder_lock(cache, "cbp-prio train (feature cache)"):
        if (merged / CACHE_MANIFEST).exists():  # built by another process meanwhile
            return
        remove_leftovers(cache)
        parts = [cache / f"{Path(s['file']).stem}-{s['sha256'][:16]}.npz" for s in sources]
        for s, part in zip(sources, parts, strict=True):  # other versions of the shard, or the older layout's part
            stem = Path(s["file"]).stem
            for other in cache.glob(f"{glob_escape(stem)}*.npz"):
                if other != part and re.fullmatch(rf"{re.escape(stem)}(-[0-9a-f]{{16}})?\.npz", other.name):
                    other.unlink(missing_ok=True)
        todo = [
            (str(root / s["file"]), str(part), features, dict(rec))
            for s, part, rec in zip(sources, parts, records, strict=True)
            if s["num_scenes"] and not (part.exists() and _has_designated(part, rec))
        ]
        if todo:
            with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
                list(tqdm(pool.map(_build_one, todo), total=len(todo), desc="features", disable=not progress))
        source_entries = []
        for s in sources:  # the size and mtime the fast check compares with, of the bytes the parts came from
            entry = _file_entry(root / s["file"])
            if entry["sha256"] != s["sha256"]:
                from cbp_prio.sources.shards import INDEX_NAME, DataFolderError

                raise DataFolderError(f"{root}: {s['file']}: changed while its features were cached (sha256 "
                                      f"{entry['sha256'][:16]}..., {INDEX_NAME} {s['sha256'][:16]}...)")
            source_entries.append(s | entry)
        filled = [part for s, part in zip(sources, parts, strict=True) if s["num_scenes"]]  # no part for 0 scenes
        if not filled:
            raise FileNotFoundError(f"{root}: its shards hold no scenes")
        _merge(filled, merged, settings | {"sources": source_entries})
        _remove_stale(cache, merged, sources, settings)


def _has_designated(part: Path, record: Mapping[str, Any]) -> bool:
    """Whether a part has the designated query agents its shard's record asks for (always, where it asks for none)."""
    return record.get("query_index") is None or QUERY_KEY in _read_part(part)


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
    whole future is known: with probability ``ego_query_fraction`` the scene's designated query
    agent (`FeatureArrays.designated_query`: the ego, unless the data names another agent whose
    future is an exogenous plan) when its future is known, otherwise with probability
    ``interacting_query_fraction`` one that leads, follows or crosses a target (when there is one),
    otherwise a uniform one; its ground-truth future is the query. Targets are the vehicles nearest
    the ego (features are sorted by distance, ego first) with at least one valid future step; a
    row's own query agent is masked out of its targets.

    Args:
        data: cached features.
        scene_index: (B,) scenes to use.
        rng: random generator (seeded per step for exact resume).
        max_targets: N.
        conditional_fraction: share of conditional samples when Q = 1.
        queries_per_scene: Q.
        ego_query_fraction: share of conditional rows querying the ego (the designated query agent).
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
    designated = data.designated_query(idx)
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
            if u < ego_query_fraction and designated[b] >= 0 and (full == designated[b]).any():
                q = int(designated[b])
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
