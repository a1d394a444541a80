"""File helpers: atomic writes (temp file in the same folder + rename), sha256 digests, folder locks.

Every file the package writes goes through `atomic_path` (directly or via `open_atomic`,
`write_bytes_atomic`, `write_text_atomic`, `write_json_atomic`), every folder that must appear
complete through `atomic_directory`, so a reader sees the old content or the whole new one,
never a part, and an interrupted write leaves no partial file under the final name (only a
``.tmp-*`` leftover, which the next run removes with `remove_leftovers` while it holds the folder's
lock). Every digest is `sha256_bytes` or `sha256_file`.

Locks: a command that writes an output folder (generate, counterfactuals, convert, train, the
training feature cache) holds `folder_lock` on it for its whole run: a ``.cbp-prio.lock`` file
holding the owner's pid and command, locked with ``flock`` so that the kernel releases it when the
owner dies (``kill -9`` included). A second run refuses with `FolderLockedError` naming the holder;
a lock file left by a dead process is taken over. Forked children (pool workers, SUMO branches)
inherit the lock and keep the folder marked in use until they exit.

An append-only log (``metrics.jsonl``) is read back with `read_jsonl`, which drops a torn last line
(the write a kill interrupted) with a warning.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import socket
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, BinaryIO, Final

import numpy as np

TEMP_PREFIX: Final = ".tmp-"
"""Name prefix of the temp files and folders (a crashed writer's leftovers can be found by it)."""
BUILD_PREFIX: Final = ".build-"
"""Name prefix of scratch folders of external tools (netgenerate, randomTrips), also a crashed run's leftovers."""
LOCK_NAME: Final = ".cbp-prio.lock"
"""The lock file of a folder in use (`folder_lock`)."""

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


def remove_leftovers(
    folder: str | os.PathLike[str], prefixes: Sequence[str] = (TEMP_PREFIX, BUILD_PREFIX)
) -> list[Path]:
    """Remove what interrupted writers left in a folder: temp files and folders named with ``prefixes``.

    Call it only while holding the folder's `folder_lock` (another run's temp files are in use).

    Args:
        folder: the folder (its direct entries only; missing folder: nothing to do).
        prefixes: name prefixes of leftovers (default: `TEMP_PREFIX` and `BUILD_PREFIX`).

    Returns:
        The paths removed.
    """
    root = Path(folder)
    if not root.is_dir():
        return []
    removed = []
    for entry in sorted(root.iterdir()):
        if not entry.name.startswith(tuple(prefixes)):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


class FolderLockedError(RuntimeError):
    """A folder is in use by another running command; the message names the folder and the holder."""


def lock_holder(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """Who holds a folder's lock, or None when the folder is not locked (no lock file, or its owner died).

    Args:
        folder: the folder.

    Returns:
        The lock file's fields (``pid``, ``host``, ``command``, ``started_utc``; ``{}`` when unreadable)
        while a live process holds it, else None.
    """
    import fcntl

    path = Path(folder) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _lock_fields(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _lock_fields(fd: int) -> dict[str, Any]:
    try:
        fields = json.loads(os.pread(fd, 4096, 0).decode("utf-8"))
    except (OSError, ValueError):
        return {}
    return fields if isinstance(fields, dict) else {}


def describe_holder(fields: dict[str, Any]) -> str:
    """One phrase naming a lock holder.

    Args:
        fields: `lock_holder`'s fields.

    Returns:
        E.g. ``"pid 123 (cbp-prio generate on host h, since 2026-01-01T00:00:00Z)"``.
    """
    if not fields:
        return "another process (its lock file is being written)"
    pid = fields.get("pid")
    text = (
        f"pid {pid} ({fields.get('command', '?')} on host {fields.get('host', '?')}, "
        f"since {fields.get('started_utc', '?')}"
    )
    if fields.get("host") == socket.gethostname() and isinstance(pid, int) and not _pid_alive(pid):
        text += "; it has exited, a child process it started still holds the lock"
    return text + ")"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike[str], command: str) -> Iterator[Path]:
    """Hold a folder's lock for the duration of the block (see the module docstring).

    The lock file records ``pid``, ``host``, ``command`` and ``started_utc``; it is removed when the
    block exits. A lock file whose ``flock`` is free (its owner died) is taken over.

    Args:
        folder: the folder (created when missing).
        command: what holds it, for the message a second run gets (e.g. ``"cbp-prio generate"``).

    Yields:
        The lock file's path.

    Raises:
        FolderLockedError: a live process holds the lock (the message names it).
    """
    import fcntl

    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, _SHARED_FILE_MODE)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fields = _lock_fields(fd)
            os.close(fd)
            raise FolderLockedError(
                f"{root}: in use by {describe_holder(fields)}; wait for it to finish or use another folder"
            ) from None
        try:  # the file may have been removed (released) between our open and our flock: retry then
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    owner = os.getpid()
    try:
        fields = {
            "pid": owner,
            "host": socket.gethostname(),
            "command": command,
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(fields) + "\n").encode("utf-8"), 0)
        yield path
    finally:
        if os.getpid() == owner:  # never in a forked child that unwinds this frame
            with contextlib.suppress(FileNotFoundError):
                if os.fstat(fd).st_ino == os.stat(path).st_ino:
                    path.unlink()
        os.close(fd)  # releases the flock (once every inheriting child has closed it too)


def read_jsonl(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Rows of an append-only JSON-lines log; a torn last line (an interrupted append) is dropped with a warning.

    Args:
        path: the log (missing: no rows).

    Returns:
        One dict per complete line, in order.

    Raises:
        ValueError: a line other than the last is not a JSON object (the message names the file and line).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return []
    lines = text.split("\n")
    torn_tail = lines[-1] != ""  # a complete log ends with a newline
    rows: list[dict[str, Any]] = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        last = number == len(lines) or (number == len(lines) - 1 and lines[-1] == "")
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            row, error = None, str(e)
        else:
            error = "" if isinstance(row, dict) else "not a JSON object"
        if error:
            if last:
                print(f"warning: {p}: line {number} is torn (an interrupted write: {error}); dropped", file=sys.stderr)
                break
            raise ValueError(f"{p}: line {number} is not a JSON object ({error})")
        if last and torn_tail:  # parsed, yet its newline is missing: still the interrupted write's line
            print(f"warning: {p}: line {number} has no newline (an interrupted write); dropped", file=sys.stderr)
            break
        rows.append(row)
    return rows


def resolve_inside(root: str | os.PathLike[str], name: str) -> Path | None:
    """The real path of a file named in a folder's manifest, or None when it is not inside the folder.

    ``name`` must be a plain file name (no folder part, not ``.``/``..``), and the path must still be
    directly inside ``root`` once symlinks are resolved (a symlink pointing elsewhere is refused).

    Args:
        root: the folder.
        name: the file name.

    Returns:
        The resolved path, or None.
    """
    if not isinstance(name, str) or not name or Path(name).name != name or name in (".", ".."):
        return None
    resolved = (Path(root) / name).resolve()
    return resolved if resolved.parent == Path(root).resolve() else None
