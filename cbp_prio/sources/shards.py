"""Sharded scene storage: the only way the trainer and the evaluation read generated data.

A data folder holds ``index.json`` and ``shard-00000.npz``, ``shard-00001.npz``, ... Each shard is
one zip of ``.npy`` members: scene i of the shard is stored with `scene_to_npz_dict` under the key
prefix ``s{i:04d}/`` (so ``np.load`` also reads it). Shards are written atomically (temp file +
``os.replace``) and byte-identically for the same scenes: fixed member order, fixed member dates,
no compression. The index is the source of truth: a shard counts only once the index lists it.

Index (JSON object, written atomically by `write_index`): at least ``"shards"``, a list of objects
with ``"file"`` (name inside the folder) and ``"num_scenes"``; generators add ``"sha256"`` (of the
shard's bytes), ``"agents_per_scene"`` and their own fields, and extension files of a shard as
``<name>_file`` / ``<name>_sha256`` pairs (``counterfactual_file``, `record_files`).

Readers verify what the index promises. `read_shard` (and so `iter_scenes` and every reader built
on them) checks a shard that the index of its folder lists against its record before using it: the
sha256 of its bytes (when recorded; an index without it, such as one written by hand, is checked on
counts only), the number of scenes and the agents per scene; a difference raises `DataFolderError`
naming the folder, the file and what differs. The sha256 is always computed in full: hashing a
typical shard (500 SUMO scenes, 9 MB) takes 11 ms, under 1 % of the 1.3 s its scenes take to read
and validate, so a reader has no cheaper check worth the risk. A shard file that the index does not
list (a scene file, a shard copied out of its folder) is read unchecked.
"""

from __future__ import annotations

import io
import json
import os
import re
import threading
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.io_utils import sha256_bytes, sha256_file, write_bytes_atomic
from cbp_prio.scene import Scene, SceneError, read_npz_arrays, scene_from_npz_dict, scene_to_npz_dict

INDEX_NAME: Final = "index.json"
SHARD_PATTERN: Final = "shard-{:05d}.npz"
_ZIP_DATE: Final = (1980, 1, 1, 0, 0, 0)
_PREFIX_RE: Final = re.compile(r"^(s\d{4,})/")


class ShardError(OSError):
    """A shard or index file is missing or corrupt; the message names the file."""


class DataFolderError(ShardError, ValueError):
    """A file of a data folder differs from what its ``index.json`` records (bytes, scene or agent counts).

    The message names the folder, the file and what differs.
    """


def record_files(rec: Mapping[str, Any]) -> list[tuple[str, str, Any]]:
    """Every file of a shard record: ``(key prefix, file name, recorded sha256 or None)``.

    The shard itself has prefix ``""`` (``file`` / ``sha256``); an extension has the prefix of its
    ``<name>_file`` / ``<name>_sha256`` pair (``"counterfactual_"``).

    Args:
        rec: an index record.

    Returns:
        The files, the shard first.
    """
    pairs = [("", str(rec["file"]), rec.get("sha256"))]
    for key in sorted(rec):
        if key.endswith("_file") and key != "file":
            prefix = key[: -len("file")]
            pairs.append((prefix, str(rec[key]), rec.get(prefix + "sha256")))
    return pairs


def listed_record(path: str | os.PathLike[str]) -> tuple[dict[str, Any], str] | None:
    """The index record that lists a file of a data folder, with the file's key prefix (see `record_files`).

    Args:
        path: a file in a data folder.

    Returns:
        ``(record, prefix)``, or None when the folder has no index or the index does not list the file.

    Raises:
        ShardError: the folder's index is corrupt.
    """
    p = Path(path)
    index_path = p.parent / INDEX_NAME
    try:
        data = index_path.read_bytes()
    except FileNotFoundError:
        return None
    return _files_of_index(str(index_path), data, sha256_bytes(data)).get(p.name)


_INDEX_FILES: dict[str, dict[str, tuple[dict[str, Any], str]]] = {}
"""sha256 of an index's bytes -> its `_files_of_index`, for the last few indexes read: a reader that opens
every shard of a large folder by path hashes its index per shard instead of parsing it (the index of
2000 shards, 1M scenes, is 8.9 MB: 12 ms to hash, 0.43 s to parse, against 1.3 s to read one shard)."""
_INDEX_FILES_LOCK: Final = threading.Lock()


def _files_of_index(path: str, data: bytes, digest: str) -> dict[str, tuple[dict[str, Any], str]]:
    """File name -> (record, key prefix) of every file an index lists (records shared: read them only)."""
    with _INDEX_FILES_LOCK:
        files = _INDEX_FILES.get(digest)
    if files is None:
        index = _parse_index(Path(path), data)
        files = {name: (rec, prefix) for rec in index["shards"] for prefix, name, _ in record_files(rec)}
        with _INDEX_FILES_LOCK:
            while len(_INDEX_FILES) >= 4:
                _INDEX_FILES.pop(next(iter(_INDEX_FILES)))
            _INDEX_FILES[digest] = files
    return files


def verify_file(path: str | os.PathLike[str], record: Mapping[str, Any], prefix: str = "") -> None:
    """Check a file's bytes against the sha256 its index record holds (nothing to check when it holds none).

    Args:
        path: the file (in its data folder).
        record: its index record.
        prefix: the file's key prefix in the record (``""`` for the shard, see `record_files`).

    Raises:
        ShardError: the file is missing.
        DataFolderError: its sha256 differs from the record's.
    """
    p = Path(path)
    want = record.get(prefix + "sha256")
    if want is None:
        return
    got = file_sha256(p)
    if got != want:
        raise DataFolderError(
            f"{p.parent}: {p.name}: sha256 {got[:16]}... differs from {prefix}sha256 {str(want)[:16]}... in "
            f"{INDEX_NAME} (the file was replaced or damaged after it was written, or the index was edited)"
        )


def verify_counts(path: str | os.PathLike[str], record: Mapping[str, Any], what: str, counts: Sequence[int],
                  count_key: str, per_item_key: str | None = None) -> None:
    """Check the items read from a file against the counts its index record holds.

    Args:
        path: the file (for the message).
        record: its index record.
        what: the items, for the message (``"scenes"``).
        counts: per item read, its size (e.g. agents per scene).
        count_key: the record's count of items (``"num_scenes"``).
        per_item_key: the record's list of per-item sizes (``"agents_per_scene"``), checked when present.

    Raises:
        DataFolderError: a count differs (the message names the folder, the file and both values).
    """
    p = Path(path)
    want = record.get(count_key)
    if want is not None and int(want) != len(counts):
        raise DataFolderError(
            f"{p.parent}: {p.name}: holds {len(counts)} {what}, {INDEX_NAME} says {count_key} = {want}"
        )
    listed = record.get(per_item_key) if per_item_key is not None else None
    if listed is not None and [int(v) for v in listed] != [int(c) for c in counts]:
        first = next((i for i, (a, b) in enumerate(zip(listed, counts, strict=False)) if int(a) != int(b)),
                     min(len(listed), len(counts)))
        raise DataFolderError(
            f"{p.parent}: {p.name}: {per_item_key} differs from the file's at item {first} "
            f"({list(counts)[first] if first < len(counts) else None} in the file, "
            f"{listed[first] if first < len(listed) else None} in {INDEX_NAME})"
        )


def shard_name(index: int) -> str:
    """File name of shard ``index``.

    Args:
        index: shard number (>= 0).

    Returns:
        ``shard-{index:05d}.npz``.
    """
    return SHARD_PATTERN.format(index)


def shard_bytes(scenes: Sequence[Scene]) -> bytes:
    """Serialise scenes to the shard zip format (deterministic bytes).

    Args:
        scenes: the scenes, in order (at most 10,000).

    Returns:
        The zip file content.
    """
    if len(scenes) > 10_000:
        raise ValueError(f"a shard holds at most 10000 scenes, got {len(scenes)}")
    members: dict[str, np.ndarray[Any, Any]] = {}
    for i, scene in enumerate(scenes):
        members.update(scene_to_npz_dict(scene, prefix=f"s{i:04d}/"))
    return arrays_zip_bytes(members)


def arrays_zip_bytes(members: Mapping[str, np.ndarray[Any, Any]]) -> bytes:
    """Serialise named arrays to an uncompressed ``.npz`` zip with deterministic bytes.

    Members are written in the mapping's order with fixed dates and modes, so the same arrays give
    the same bytes (``np.load`` reads the result). Used for scene shards and their extensions.

    Args:
        members: member name (without ``.npy``) -> array.

    Returns:
        The zip file content.
    """
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for key, arr in members.items():
            member = io.BytesIO()
            # np.asarray (not ascontiguousarray) keeps 0-d arrays 0-d
            np.lib.format.write_array(member, np.asarray(arr, order="C"), allow_pickle=False)
            info = zipfile.ZipInfo(key + ".npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_STORED
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def write_shard(path: str | os.PathLike[str], scenes: Sequence[Scene]) -> str:
    """Write scenes to one shard file atomically.

    Args:
        path: destination ``.npz``.
        scenes: the scenes, in order.

    Returns:
        sha256 hex digest of the bytes written.
    """
    data = shard_bytes(scenes)
    write_bytes_atomic(path, data)
    return sha256_bytes(data)


def file_sha256(path: str | os.PathLike[str]) -> str:
    """sha256 of a file.

    Args:
        path: the file.

    Returns:
        Hex digest.

    Raises:
        ShardError: the file is missing.
    """
    try:
        return sha256_file(path)
    except FileNotFoundError as e:
        raise ShardError(f"{path}: shard file is missing") from e


def read_shard(path: str | os.PathLike[str], record: Mapping[str, Any] | None = None) -> list[Scene]:
    """Read all scenes of a shard, checked against its index record (see the module docstring).

    Args:
        path: a shard file.
        record: its index record; None looks it up in the index of the shard's folder (a shard the
            folder's index does not list, or one in a folder without an index, is read unchecked).

    Returns:
        The validated scenes, in stored order.

    Raises:
        ShardError: the file is missing, not a zip, or holds a malformed scene (message names it).
        DataFolderError: the file's sha256, scene count or agents per scene differ from the record.
    """
    p = Path(path)
    if record is None:
        found = listed_record(p)
        record = found[0] if found is not None and found[1] == "" else None
    if record is not None:
        verify_file(p, record)
    scenes = _parse_shard(p)
    if record is not None:
        verify_counts(p, record, "scenes", [s.num_agents for s in scenes], "num_scenes", "agents_per_scene")
    return scenes


def _parse_shard(p: Path) -> list[Scene]:
    try:
        arrays = read_npz_arrays(p)
    except FileNotFoundError as e:
        raise ShardError(f"{p}: shard file is missing") from e
    except SceneError as e:
        raise ShardError(f"corrupt shard: {e}") from e
    groups: dict[str, dict[str, np.ndarray[Any, Any]]] = {}
    for name, arr in arrays.items():
        m = _PREFIX_RE.match(name)
        if m is None:
            raise ShardError(f"{p}: unexpected member {name + '.npy'!r}; not a cbp-prio shard")
        groups.setdefault(m.group(1), {})[name] = arr
    scenes = []
    for prefix in sorted(groups):
        try:
            scenes.append(scene_from_npz_dict(groups[prefix], prefix=prefix + "/"))
        except SceneError as e:
            raise ShardError(f"{p}: scene {prefix}: {e}") from e
    return scenes


def write_index(data_dir: str | os.PathLike[str], index: dict[str, Any]) -> Path:
    """Write ``index.json`` atomically.

    Args:
        data_dir: the data folder.
        index: JSON-serialisable index (with a ``"shards"`` list).

    Returns:
        The index path.
    """
    path = Path(data_dir) / INDEX_NAME
    write_bytes_atomic(path, (json.dumps(index, indent=1, sort_keys=True) + "\n").encode())
    return path


def load_index(data_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Read ``index.json`` of a data folder.

    Args:
        data_dir: the data folder.

    Returns:
        The index.

    Raises:
        ShardError: the index is missing or not a valid index: no ``shards`` list, or an entry
            whose ``file`` is not a plain file name inside the folder or whose ``num_scenes`` is not
            a non-negative int (message names the file).
        DataFolderError: two entries list the same file, or ``summary.num_scenes`` is not the sum
            of the entries' ``num_scenes``.
    """
    path = Path(data_dir) / INDEX_NAME
    try:
        data = path.read_bytes()
    except FileNotFoundError as e:
        raise ShardError(f"{path}: index is missing (not a generated data folder?)") from e
    return _parse_index(path, data)


def _parse_index(path: Path, data: bytes) -> dict[str, Any]:
    """`load_index` of the bytes of ``path``."""
    try:
        index = json.loads(data.decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ShardError(f"{path}: corrupt index ({e})") from e
    if not isinstance(index, dict) or not isinstance(index.get("shards"), list):
        raise ShardError(f"{path}: corrupt index (no 'shards' list)")
    for i, rec in enumerate(index["shards"]):
        if not isinstance(rec, dict) or "file" not in rec or "num_scenes" not in rec:
            raise ShardError(f"{path}: corrupt index (shard entry {i} lacks 'file'/'num_scenes')")
        name, count = rec["file"], rec["num_scenes"]
        if not _plain_name(name):
            raise ShardError(f"{path}: corrupt index (shard entry {i}: file {name!r} is not a file name in the folder)")
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ShardError(f"{path}: corrupt index (shard entry {i}: num_scenes {count!r} is not a count)")
        for key in rec:
            if key.endswith("_file") and not _plain_name(rec[key]):
                raise ShardError(f"{path}: corrupt index (shard entry {i}: {key} {rec[key]!r} is not a file name in "
                                 "the folder)")
    seen: dict[str, int] = {}
    for i, rec in enumerate(index["shards"]):
        for _, name, _ in record_files(rec):
            if name in seen:
                raise DataFolderError(f"{path}: shard entries {seen[name]} and {i} both list {name!r}")
            seen[name] = i
    summary = index.get("summary")
    total = sum(int(rec["num_scenes"]) for rec in index["shards"])
    if isinstance(summary, dict) and isinstance(summary.get("num_scenes"), int) and summary["num_scenes"] != total:
        raise DataFolderError(
            f"{path}: summary.num_scenes = {summary['num_scenes']}, but its shard entries hold {total} scenes"
        )
    return index


def _plain_name(name: Any) -> bool:
    return isinstance(name, str) and bool(name) and Path(name).name == name and name not in (".", "..")


def list_shards(data_dir: str | os.PathLike[str]) -> list[Path]:
    """Shard files listed in the index, in index order.

    Args:
        data_dir: the data folder.

    Returns:
        Paths of the shards (complete shards only: a shard is listed once it is fully written).

    Raises:
        ShardError: the index is missing or corrupt.
    """
    return [Path(data_dir) / rec["file"] for rec in load_index(data_dir)["shards"]]


def iter_scenes(data_dir: str | os.PathLike[str], shards: Sequence[int] | None = None) -> Iterator[Scene]:
    """Iterate over the scenes of a data folder, shard by shard.

    Args:
        data_dir: the data folder.
        shards: positions in `list_shards` to read (e.g. a worker's share); None reads all.

    Yields:
        Scenes in index order.

    Raises:
        ShardError: the index or a shard is missing or corrupt.
        DataFolderError: a shard differs from its index record.
    """
    records = load_index(data_dir)["shards"]
    chosen = records if shards is None else [records[i] for i in shards]
    for rec in chosen:
        yield from read_shard(Path(data_dir) / rec["file"], rec)


def iter_stratified(data_dir: str | os.PathLike[str]) -> Iterator[Scene]:
    """Scenes of a data folder interleaved across network kinds, so any prefix is stratified.

    Shards are grouped by the ``network_kind`` of their index entry (one group if absent); the
    groups are read in parallel and one scene is taken from each in turn (round robin) until all
    are exhausted.

    Args:
        data_dir: a folder written by ``cbp-prio generate``.

    Yields:
        Scenes: kind 1's first, kind 2's first, ..., kind 1's second, ...
    """
    index = load_index(data_dir)
    paths = list_shards(data_dir)
    kinds: dict[str, list[Path]] = {}
    for rec, path in zip(index["shards"], paths, strict=True):
        kinds.setdefault(str(rec.get("network_kind", "all")), []).append(path)

    def chain(group: list[Path]) -> Iterator[Scene]:
        for p in group:
            yield from read_shard(p)

    streams = [chain(g) for _, g in sorted(kinds.items())]
    while streams:
        alive = []
        for st in streams:
            scene = next(st, None)
            if scene is not None:
                yield scene
                alive.append(st)
        streams = alive
