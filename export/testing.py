"""Tiny untrained models for the torch-side tests, exported once per code version and shared.

An ONNX export of even a tiny model costs tens of CPU seconds (the dynamo exporter and onnxscript's
rewriter), so the tests never export the same model twice: `cached_tiny_models` exports the early-fusion
model (and its default fused select graph) once into a cache folder keyed by the sha256 of every source
file of ``cbp_prio/`` and ``export/`` and the versions of torch, onnx, onnxscript and onnxruntime. Any
change of the code gives a new key, so a cached model is always what the current code exports.
Concurrent test processes (``pytest -n 2``) share it through a file lock. The other fusions and select
options are the committed `export.tiny_model.TINY_VARIANTS`.

The cached folders are read-only by contract: every file's sha256 is recorded when the variant is
written and checked each time it is handed out, and a test that changed one fails naming the file
(root ignores file modes, so the check cannot be left to ``chmod``). A test that needs to change a
folder copies it first.

The torch-free tests use the committed copies under ``tests/data`` instead (`export.tiny_model`,
same weights and sizes).
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Final

from cbp_prio.io_utils import sha256_file
from export.tiny_model import (
    TINY_EVAL,
    TINY_MAX_AGENTS,
    TINY_VARIANTS,
    TINY_VARIANTS_DIR,
    SelectGraphOptions,
    variant_name,
    write_tiny_model,
    write_tiny_variant,
)

__all__ = [
    "CACHE_ENV",
    "TINY_EVAL",
    "TINY_MAX_AGENTS",
    "SelectGraphOptions",
    "cached_tiny_models",
    "verify_handed_out",
]

CACHE_ENV: Final = "CBP_PRIO_TEST_CACHE"
"""Environment variable naming the cache folder (default: ``.cache/test-models`` in the repository)."""
REPO_ROOT: Final = Path(__file__).resolve().parents[1]
SOURCE_PACKAGES: Final = ("cbp_prio", "export")
"""Packages whose sources key the cache: a change in any of their files gives a new key."""
KEYED_DISTRIBUTIONS: Final = ("torch", "onnx", "onnxscript", "onnxruntime", "numpy")
KEPT_KEYS: Final = 6
"""Code keys kept in the cache (the newest by modification time); older ones are removed."""
FILES_RECORD: Final = ".files.json"
COMMITTED_VARIANTS: Final = REPO_ROOT / "tests" / "data" / TINY_VARIANTS_DIR
_RECORDED: dict[Path, dict[str, str]] = {}
"""sha256 of every file of each folder this process handed out, as recorded when it was written or first
handed out (checked again by `verify_handed_out`)."""
"""sha256 of every file of a cached variant, written last (its presence marks the variant complete)."""


@functools.cache
def code_key() -> str:
    """The cache key of the current code: sha256 of the sources and the exporter's library versions.

    Computed once per process: a process runs the code it imported.

    Returns:
        16 hex digits.
    """
    digest = hashlib.sha256()
    for package in SOURCE_PACKAGES:
        for path in sorted((REPO_ROOT / package).rglob("*.py")):
            digest.update(path.relative_to(REPO_ROOT).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    for name in KEYED_DISTRIBUTIONS:
        try:
            version = metadata.version(name)
        except metadata.PackageNotFoundError:
            version = "absent"
        digest.update(f"{name}={version}\0".encode())
    return digest.hexdigest()[:16]


def cache_root() -> Path:
    """The cache folder (`CACHE_ENV`, else ``.cache/test-models`` under the repository root)."""
    return Path(os.environ.get(CACHE_ENV) or REPO_ROOT / ".cache" / "test-models")


@contextmanager
def _locked(lock_file: Path) -> Iterator[None]:
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_file, "a+b") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _file_hashes(folder: Path) -> dict[str, str]:
    return {
        path.relative_to(folder).as_posix(): sha256_file(path)
        for path in sorted(folder.rglob("*"))
        if path.is_file() and path.name != FILES_RECORD
    }


def _check_unchanged(folder: Path) -> None:
    recorded = _RECORDED[folder]
    now = _file_hashes(folder)
    if now != recorded:
        changed = sorted(name for name in set(now) | set(recorded) if now.get(name) != recorded.get(name))
        raise RuntimeError(
            f"the shared tiny test model {folder} was changed by a test ({', '.join(changed)}): a test that "
            "changes a model folder must work on a copy of it"
        )


def _build(folder: Path, fusion: str, select: SelectGraphOptions | None) -> None:
    """Write one variant atomically: build beside ``folder``, record the hashes, rename into place."""
    tmp = Path(tempfile.mkdtemp(prefix=f".build-{folder.name}-", dir=folder.parent))
    try:
        out = tmp / "models"
        if select is None:
            write_tiny_model(out, fusion, keep_checkpoint=True, verify=False)
        else:  # the select graph is verified against the two-graph path, as an export does
            write_tiny_variant(out, cached_tiny_models(fusion), select)
            (out / FILES_RECORD).unlink()
        (out / FILES_RECORD).write_text(json.dumps(_file_hashes(out), indent=1, sort_keys=True))
        os.replace(out, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _prune_old_keys(root: Path) -> None:
    """Keep the `KEPT_KEYS` newest code keys (other checkouts or test runs may still use recent ones)."""
    keys = sorted(
        (child for child in root.iterdir() if child.is_dir() and not child.name.startswith(".")),
        key=lambda child: child.stat().st_mtime,
        reverse=True,
    )
    for child in keys[KEPT_KEYS:]:
        shutil.rmtree(child, ignore_errors=True)
    for lock in root.glob(".*.lock"):
        if not any(lock.name.startswith(f".{child.name}-") for child in keys[:KEPT_KEYS]):
            lock.unlink(missing_ok=True)


def committed_variant(fusion: str, select: SelectGraphOptions | None) -> Path | None:
    """The committed folder of a variant of `export.tiny_model.TINY_VARIANTS`, or None if it is not one."""
    if (fusion, select) not in TINY_VARIANTS:
        return None
    return COMMITTED_VARIANTS / variant_name(fusion, select)


def cached_tiny_models(fusion: str = "early", select: SelectGraphOptions | None = None) -> Path:
    """A tiny untrained model folder (graphs, manifest with `TINY_EVAL`, ``model.pt``), read-only.

    The early-fusion model, without or with the fused select graph of the default options, is what the
    current code exports (exported once per code key into the cache); every other variant is one of the
    committed `export.tiny_model.TINY_VARIANTS` (``tests/export/test_tiny_variants.py`` checks them against
    the current network code).

    Args:
        fusion: the model's query fusion (`cbp_prio.model.config.Fusion` value; "none" ignores queries).
        select: also the fused select graph, built with these options (None: no select graph).

    Returns:
        The shared, read-only models folder (copy it before changing anything).

    Raises:
        ValueError: the variant is neither exported per run nor committed.
        RuntimeError: a test changed the folder (the file is named).
    """
    committed = committed_variant(fusion, select)
    if committed is not None:
        if committed not in _RECORDED:
            _RECORDED[committed] = _file_hashes(committed)
            return committed
        folder = committed
    elif fusion == "early" and select in (None, SelectGraphOptions()):
        folder = _exported(fusion, select)
    else:
        raise ValueError(
            f"tiny model variant {variant_name(fusion, select)!r} is neither exported per test run nor committed: "
            "add it to export.tiny_model.TINY_VARIANTS and run python -m export.tiny_model --variants-only"
        )
    _check_unchanged(folder)
    return folder


def _exported(fusion: str, select: SelectGraphOptions | None) -> Path:
    root = cache_root()
    key = code_key()
    folder = root / key / variant_name(fusion, select)
    with _locked(root / f".{key}-{folder.name}.lock"):
        if not (folder / FILES_RECORD).is_file():
            if folder.exists():
                shutil.rmtree(folder)
            folder.parent.mkdir(parents=True, exist_ok=True)
            for leftover in folder.parent.glob(f".build-{folder.name}-*"):  # of a killed build (we hold its lock)
                shutil.rmtree(leftover, ignore_errors=True)
            _build(folder, fusion, select)
            _prune_old_keys(root)
    _RECORDED[folder] = json.loads((folder / FILES_RECORD).read_text())
    return folder


def verify_handed_out() -> None:
    """Check that no test changed a cached folder handed out in this process (pytest calls it at the end).

    Raises:
        RuntimeError: a folder changed (named with its files).
    """
    for folder in sorted(_RECORDED):
        if folder.is_dir():
            _check_unchanged(folder)


def main() -> int:
    """``python -m export.testing``: export what the test run needs (`cached_tiny_models` of the early model
    with its default select graph) into the cache; the test session starts it in the background.

    Returns:
        Exit code 0.
    """
    print(cached_tiny_models("early", SelectGraphOptions()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
