"""``cbp-prio fsck DIR``: check a data, counterfactual or model folder and print what is wrong.

A data folder (``index.json``; a counterfactual folder is one whose records list ``cf-XXXXX.npz``)
is checked the way its readers check it (`cbp_prio.sources.shards`), but every file, not up to the
first problem: each listed file exists, hashes to its recorded sha256 and holds the recorded
counts; its training feature caches (``features-*/all-*``, `cbp_prio.model.data`) still match the
index and their own ``cache.json``. A model folder (``manifest.json``) is checked the way
`cbp_prio.runtime.Predictor.load` checks it: the manifest against the runtime's constants, each
graph (the fused ``cbp_select.onnx`` included) inside the folder once symlinks are resolved and
hashing to its sha256, then the graphs' own interfaces.

Errors make a reader refuse the folder; warnings do not (an interrupted run, leftovers the next run
removes, a stale feature cache the next ``train`` rebuilds, a file no check can verify). Exit code
1 when there is an error, 0 when there is none, 2 when DIR is none of these folders.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

HELP: Final = "check a data, counterfactual or model folder against its index / manifest and print what is wrong"


@dataclass(frozen=True)
class Finding:
    """One thing wrong with a folder.

    Attributes:
        severity: ``"error"`` (a reader refuses the folder) or ``"warning"``.
        where: the file or folder concerned.
        problem: what is wrong.
    """

    severity: Literal["error", "warning"]
    where: str
    problem: str

    def line(self) -> str:
        """The finding as one printed line.

        Returns:
            ``"<severity>: <where>: <problem>"``.
        """
        return f"{self.severity}: {self.where}: {self.problem}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument("folder", type=Path, help="a data folder, a counterfactual folder or a model folder")
    parser.add_argument(
        "--fast",
        action="store_true",
        help="feature caches: take a file whose size and mtime are those recorded as unchanged (default: hash it)",
    )


def folder_kind(folder: Path) -> str | None:
    """What a folder is.

    Args:
        folder: the folder.

    Returns:
        ``"data"`` (``index.json``), ``"model"`` (``manifest.json``) or None.
    """
    from cbp_prio.manifest import MANIFEST_FILE
    from cbp_prio.sources.shards import INDEX_NAME

    if (folder / INDEX_NAME).is_file():
        return "data"
    if (folder / MANIFEST_FILE).is_file():
        return "model"
    return None


def _leftovers(folder: Path) -> Iterator[Finding]:
    from cbp_prio.io_utils import BUILD_PREFIX, TEMP_PREFIX, describe_holder, lock_holder

    holder = lock_holder(folder)
    if holder is not None:
        yield Finding("warning", str(folder), f"in use by {describe_holder(holder)}: its files may change meanwhile")
    for sub in (folder, folder / "_networks"):
        if not sub.is_dir():
            continue
        for entry in sorted(sub.iterdir()):
            if entry.name.startswith((TEMP_PREFIX, BUILD_PREFIX)):
                yield Finding("warning", str(entry), "left by an interrupted run (its command's next run removes it)")


def check_data_folder(folder: Path, verify: Literal["fast", "full"] = "full") -> list[Finding]:
    """Every problem of a data or counterfactual folder (see the module docstring).

    Args:
        folder: the folder.
        verify: how feature-cache files are checked (`cbp_prio.model.data.Verify`).

    Returns:
        The findings (empty for a clean folder).
    """
    from cbp_prio.sources.shards import ShardError, load_index, read_shard, record_files

    try:
        index = load_index(folder)
    except ShardError as e:
        return [Finding("error", str(folder), str(e))]
    found = list(_leftovers(folder))
    if index.get("complete") is False:
        found.append(Finding("warning", str(folder), "incomplete: a run was interrupted or is still running "
                                                      "(rerun its command with the same arguments to finish it)"))
    listed = {name for rec in index["shards"] for _, name, _ in record_files(rec)}
    for rec in index["shards"]:
        for prefix, name, sha in record_files(rec):
            if sha is None:
                found.append(Finding("warning", str(folder / name), f"no {prefix}sha256 in index.json: its bytes "
                                                                    "cannot be verified (counts are)"))
        try:
            if "counterfactual_file" in rec:
                from cbp_prio.sources.sumo.counterfactual import iter_counterfactuals

                for _ in iter_counterfactuals(folder, {"shards": [rec]}):
                    pass
            else:
                read_shard(folder / str(rec["file"]), rec)
        except (ShardError, ValueError) as e:  # DataFolderError is both
            found.append(Finding("error", str(folder / str(rec["file"])), str(e)))
    for pattern in ("shard-*.npz", "cf-*.npz"):
        for path in sorted(folder.glob(pattern)):
            if path.name not in listed:
                found.append(Finding("warning", str(path), "not listed in index.json (no reader uses it)"))
    found += _check_feature_caches(folder, index, verify)
    return found


def _check_feature_caches(folder: Path, index: dict[str, Any], verify: Literal["fast", "full"]) -> list[Finding]:
    from cbp_prio.model.data import FeatureCacheError, open_cache, read_cache_manifest

    found = []
    current = [(str(r["file"]), r.get("sha256")) for r in index["shards"]]
    for merged in sorted(folder.glob("features-*/all-*")):
        try:
            manifest = read_cache_manifest(merged)
        except FeatureCacheError as e:
            found.append(Finding("warning", str(merged), f"{e}: the next train rebuilds it"))
            continue
        sources = [(str(s["file"]), s["sha256"]) for s in manifest["sources"]]
        stale = [f for (f, sha), (g, want) in zip(sources, current, strict=False) if f != g or (want and sha != want)]
        if stale or len(sources) > len(current):
            found.append(Finding("warning", str(merged), f"built from other versions of {stale[:3] or 'the shards'}: "
                                                         "the next train rebuilds it"))
            continue
        try:
            open_cache(merged, manifest, verify)
        except FeatureCacheError as e:
            found.append(Finding("error", str(merged), str(e)))
    return found


def check_model_folder(folder: Path) -> list[Finding]:
    """Every problem of a model folder (see the module docstring).

    Args:
        folder: the folder.

    Returns:
        The findings (empty for a clean folder).
    """
    from cbp_prio.errors import ModelFileError
    from cbp_prio.io_utils import resolve_inside, sha256_file
    from cbp_prio.manifest import check_consistency, read_manifest
    from cbp_prio.runtime import Predictor

    where = str(folder / "manifest.json")
    try:
        manifest = read_manifest(folder)
        check_consistency(manifest, where)
    except ModelFileError as e:
        return [Finding("error", where, str(e))]
    found = list(_leftovers(folder))
    files: dict[str, tuple[Any, Any]] = {f"graphs.{k}": (g.file, g.sha256) for k, g in manifest.graphs().items()}
    files |= {f"graphs.{k}": (e.get("file"), e.get("sha256")) for k, e in manifest.extra_graphs.items()}
    if manifest.checkpoint is not None:
        files["checkpoint"] = (manifest.checkpoint.file, manifest.checkpoint.sha256)
    for label, (name, sha) in files.items():
        path = resolve_inside(folder, name) if isinstance(name, str) else None
        if path is None:
            found.append(Finding("error", where, f"{label}.file = {name!r} is not a file inside the folder "
                                                 "(once symlinks are resolved)"))
        elif not path.is_file():
            severity: Literal["error", "warning"] = "warning" if label == "checkpoint" else "error"
            found.append(Finding(severity, str(folder / name), f"missing ({label}.file)"))
        elif sha256_file(path) != sha:
            found.append(Finding("error", str(folder / name), f"sha256 differs from {label}.sha256 in manifest.json"))
    if not any(f.severity == "error" for f in found):
        try:
            Predictor.load(folder, warm_up=False)
        except ModelFileError as e:
            found.append(Finding("error", str(folder), str(e)))
    return found


def run(args: argparse.Namespace) -> int:
    """Check the folder and print one line per finding, then a summary.

    Args:
        args: parsed arguments.

    Returns:
        1 when an error was found, 0 when none, 2 when the folder is not a data or model folder.
    """
    folder: Path = args.folder
    kind = folder_kind(folder)
    if kind is None:
        print(f"cbp-prio fsck: error: {folder}: neither index.json (data folder) nor manifest.json (model folder)",
              file=sys.stderr)
        return 2
    found = check_data_folder(folder, "fast" if args.fast else "full") if kind == "data" else check_model_folder(folder)
    for finding in found:
        print(finding.line())
    errors = sum(f.severity == "error" for f in found)
    print(f"fsck: {folder} ({kind} folder): {errors} error(s), {len(found) - errors} warning(s)")
    return 1 if errors else 0
