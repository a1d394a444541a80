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

import hashlib
import io
import json
import os
import re
import tempfile
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.scene import Scene, SceneError, scene_from_npz_dict, scene_to_npz_dict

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


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".tmp-{path.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def shard_bytes(scenes: Sequence[Scene]) -> bytes:
    """Serialise scenes to the shard zip format (deterministic bytes).

    Args:
        scenes: the scenes, in order (at most 10,000).

    Returns:
        The zip file content.
    """
    if len(scenes) > 10_000:
        raise ValueError(f"a shard holds at most 10000 scenes, got {len(scenes)}")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for i, scene in enumerate(scenes):
            for key, arr in scene_to_npz_dict(scene, prefix=f"s{i:04d}/").items():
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
    _atomic_write_bytes(Path(path), data)
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: str | os.PathLike[str]) -> str:
    """sha256 of a file.

    Args:
        path: the file.

    Returns:
        Hex digest.

    Raises:
        ShardError: the file is missing.
    """
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except FileNotFoundError as e:
        raise ShardError(f"{path}: shard file is missing") from e
    return h.hexdigest()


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
        with zipfile.ZipFile(p) as zf:
            groups: dict[str, dict[str, np.ndarray[Any, Any]]] = {}
            for name in zf.namelist():
                m = _PREFIX_RE.match(name)
                if m is None or not name.endswith(".npy"):
                    raise ShardError(f"{p}: unexpected member {name!r}; not a cbp-prio shard")
                with zf.open(name) as fh:
                    arr = np.lib.format.read_array(fh, allow_pickle=False)
                groups.setdefault(m.group(1), {})[name[:-4]] = arr
            scenes = []
            for prefix in sorted(groups):
                try:
                    scenes.append(scene_from_npz_dict(groups[prefix], prefix=prefix + "/"))
                except SceneError as e:
                    raise ShardError(f"{p}: scene {prefix}: {e}") from e
            return scenes
    except FileNotFoundError as e:
        raise ShardError(f"{p}: shard file is missing") from e
    except (zipfile.BadZipFile, ValueError, EOFError, KeyError, OSError) as e:
        if isinstance(e, ShardError):
            raise
        raise ShardError(f"{p}: corrupt shard ({type(e).__name__}: {e})") from e


def write_index(data_dir: str | os.PathLike[str], index: dict[str, Any]) -> Path:
    """Write ``index.json`` atomically.

    Args:
        data_dir: the data folder.
        index: JSON-serialisable index (with a ``"shards"`` list).

    Returns:
        The index path.
    """
    path = Path(data_dir) / INDEX_NAME
    _atomic_write_bytes(path, (json.dumps(index, indent=1, sort_keys=True) + "\n").encode())
    return path


def load_index(data_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Read ``index.json`` of a data folder.

    Args:
        data_dir: the data folder.

    Returns:
        The index.

    Raises:
        ShardError: the index is missing or not a valid index (message names the file).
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


def iter_scenes(
    data_dir: str | os.PathLike[str], shards: Sequence[int] | None = None
) -> Iterator[Scene]:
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
