"""Sharded scene storage: the only way the trainer and the evaluation read generated data.

A data folder holds ``index.json`` and ``shard-00000.npz``, ``shard-00001.npz``, ... Each shard is
one zip of ``.npy`` members: scene i of the shard is stored with `scene_to_npz_dict` under the key
prefix ``s{i:04d}/`` (so ``np.load`` also reads it). Shards are written atomically (temp file +
``os.replace``) and byte-identically for the same scenes: fixed member order, fixed member dates,
no compression. The index is the source of truth: a shard counts only once the index lists it.

Index (JSON object, written atomically by `write_index`): at least ``"shards"``, a list of objects
with ``"file"`` (name inside the folder) and ``"num_scenes"``; generators add their own fields.
"""

from __future__ import annotations

import io
import json
import os
import re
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


def read_shard(path: str | os.PathLike[str]) -> list[Scene]:
    """Read all scenes of a shard.

    Args:
        path: a shard file.

    Returns:
        The validated scenes, in stored order.

    Raises:
        ShardError: the file is missing, not a zip, or holds a malformed scene (message names it).
    """
    p = Path(path)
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
    """
    path = Path(data_dir) / INDEX_NAME
    try:
        index = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise ShardError(f"{path}: index is missing (not a generated data folder?)") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ShardError(f"{path}: corrupt index ({e})") from e
    if not isinstance(index, dict) or not isinstance(index.get("shards"), list):
        raise ShardError(f"{path}: corrupt index (no 'shards' list)")
    for i, rec in enumerate(index["shards"]):
        if not isinstance(rec, dict) or "file" not in rec or "num_scenes" not in rec:
            raise ShardError(f"{path}: corrupt index (shard entry {i} lacks 'file'/'num_scenes')")
        name, count = rec["file"], rec["num_scenes"]
        if not isinstance(name, str) or not name or Path(name).name != name or name in (".", ".."):
            raise ShardError(f"{path}: corrupt index (shard entry {i}: file {name!r} is not a file name in the folder)")
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ShardError(f"{path}: corrupt index (shard entry {i}: num_scenes {count!r} is not a count)")
    return index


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
    """
    paths = list_shards(data_dir)
    chosen = paths if shards is None else [paths[i] for i in shards]
    for path in chosen:
        yield from read_shard(path)
