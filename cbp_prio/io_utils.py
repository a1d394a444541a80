"""File output helpers: atomic writes (temp file in the same folder + rename) and sha256 digests.

Every file the package writes goes through `atomic_path` (directly or via `open_atomic`,
`write_bytes_atomic`, `write_text_atomic`, `write_json_atomic`), every folder that must appear
complete through `atomic_directory`, so a reader sees the old content or the whole new one,
never a part, and an interrupted write leaves no partial file under the final name. Every digest
is `sha256_bytes` or `sha256_file`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO, Final

import numpy as np

TEMP_PREFIX: Final = ".tmp-"
"""Name prefix of the temp files and folders (a crashed writer's leftovers can be found by it)."""

_SHARED_FILE_MODE: Final = 0o644  # mkstemp creates 0600; results are meant to be shared
_SHARED_DIR_MODE: Final = 0o755
_HASH_BLOCK_BYTES: Final = 1 << 20


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temp path beside ``path`` that becomes ``path`` when the block exits without error.

    The temp path has a unique name in ``path``'s folder and ``path``'s suffix, so writers that
    pick a format from the suffix (``np.savez``, ``fig.savefig``, SUMO tools) behave as for the
    final name; it does not exist when the block starts, so a tool that fails to write is noticed
    (``FileNotFoundError`` naming both paths). On an exception the temp file is removed and
    ``path`` is left untouched.

    Args:
        path: destination (parent folders are created).

    Yields:
        The temp path to write to.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_str = tempfile.mkstemp(dir=out.parent, prefix=TEMP_PREFIX, suffix=out.suffix)
    os.close(fd)
    tmp = Path(tmp_str)
    tmp.unlink()  # the name is reserved only to be unique; the writer creates the file
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"{out}: the writer produced no file (temp file {tmp.name} missing)")
        os.chmod(tmp, _SHARED_FILE_MODE)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def open_atomic(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """A binary file handle whose content replaces ``path`` when the block exits without error.

    The data is flushed and fsynced before the rename (see `atomic_path`).

    Args:
        path: destination (parent folders are created).

    Yields:
        The open file (mode ``wb``).
    """
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        yield fh
        fh.flush()
        os.fsync(fh.fileno())


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write bytes so that readers see the old file or the whole new one, never a part.

    Args:
        path: destination (parent folders are created).
        data: content.

    Returns:
        The path written.
    """
    with open_atomic(path) as fh:
        fh.write(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 text atomically (see `write_bytes_atomic`).

    Args:
        path: destination.
        text: content.

    Returns:
        The path written.
    """
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike[str], obj: Any, indent: int = 2) -> Path:
    """Write JSON atomically (see `write_bytes_atomic`), with a trailing newline.

    Args:
        path: destination.
        obj: JSON-serialisable object.
        indent: indentation.

    Returns:
        The path written.
    """
    return write_text_atomic(path, json.dumps(obj, indent=indent) + "\n")


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temp folder beside ``path`` that replaces ``path`` (folder) when the block exits without error.

    An existing folder at ``path`` is removed just before the rename (the only moment a reader can
    find neither; readers that need the old one must hold it open). On an exception the temp
    folder is removed and ``path`` is left untouched.

    Args:
        path: destination folder (parent folders are created).

    Yields:
        The temp folder to fill.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=TEMP_PREFIX))
    try:
        yield tmp
        os.chmod(tmp, _SHARED_DIR_MODE)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of some bytes.

    Args:
        data: the bytes.

    Returns:
        The 64-character hex digest.
    """
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's content, read in 1 MiB blocks.

    Args:
        path: the file.

    Returns:
        The 64-character hex digest.

    Raises:
        FileNotFoundError: the file does not exist (callers wrap it with their own error type).
    """
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(_HASH_BLOCK_BYTES), b""):
            h.update(block)
    return h.hexdigest()


def json_safe(obj: Any) -> Any:
    """NaN/inf to None and numpy scalars/arrays to Python, recursively (strict JSON).

    Args:
        obj: nested dicts/lists/tuples of numbers, numpy scalars and arrays.

    Returns:
        The same structure with only JSON types (non-finite floats become None, keys become str).
    """
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        v = float(obj)
        return v if np.isfinite(v) else None
    return obj
