"""``python -m export.migrate [DIR ...] [--checkpoint FILE ...]``: upgrade models folders and checkpoints once.

A models folder: its manifest is rewritten in the current format (graphs untouched) and its ``model.pt``,
if any, is upgraded like a checkpoint; the manifest's ``checkpoint.sha256`` follows the new bytes. Format 1
manifests (feature constants repeated at the top level) are read through `cbp_prio.manifest.upgrade_v1`,
which refuses one whose repeated constants disagree, and written back in format
`cbp_prio.manifest.MODEL_FORMAT_VERSION`. The result is checked by loading the folder with
`cbp_prio.runtime.Predictor.load` (and its checkpoint with `cbp_prio.model.checkpoint.load_model`).

A checkpoint (``model.pt``/``checkpoint.pt``, e.g. of a run folder): config fields of retired experiments
are dropped by `cbp_prio.model.checkpoint.migrate_checkpoint` where their value is the one the current
network computes, and the file is refused where it used a retired module. Needs torch (the ``train`` extra).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path

from cbp_prio.errors import ModelFileError
from cbp_prio.io_utils import sha256_file, write_json_atomic
from cbp_prio.manifest import MANIFEST_FILE, Manifest, read_manifest


def migrate(models_dir: str | Path) -> Manifest:
    """Rewrite ``models_dir/manifest.json`` in the current format, upgrade its checkpoint, check that it loads.

    Args:
        models_dir: the models folder.

    Returns:
        The manifest written.

    Raises:
        ModelFileError: the old manifest is malformed, its checkpoint is not the one it lists or cannot be
            upgraded, or the folder does not load afterwards.
    """
    from cbp_prio.runtime import Predictor

    root = Path(models_dir)
    manifest = read_manifest(root)
    spec = manifest.checkpoint
    ckpt = root / spec.file if spec is not None and (root / spec.file).is_file() else None
    if spec is not None and ckpt is not None:
        if sha256_file(ckpt) != spec.sha256:
            raise ModelFileError(f"{ckpt}: sha256 differs from checkpoint.sha256 of its manifest; not upgraded")
        from cbp_prio.model.checkpoint import migrate_checkpoint

        if migrate_checkpoint(ckpt):
            manifest = dataclasses.replace(manifest, checkpoint=dataclasses.replace(spec, sha256=sha256_file(ckpt)))
    write_json_atomic(root / MANIFEST_FILE, manifest.to_dict())
    Predictor.load(root, warm_up=True)
    if ckpt is not None:
        from cbp_prio.model.checkpoint import load_model

        load_model(ckpt)  # against the checkpoint.sha256 just written
    return manifest


def migrate_checkpoints(paths: Sequence[str | Path]) -> dict[str, list[str]]:
    """Upgrade checkpoint files in place (`cbp_prio.model.checkpoint.migrate_checkpoint`) and load each.

    Args:
        paths: ``model.pt`` / ``checkpoint.pt`` files (or folders holding ``model.pt``).

    Returns:
        File -> the retired fields dropped, for the files that changed.

    Raises:
        ModelFileError: a file cannot be upgraded or does not load afterwards, or a manifest beside it lists
            it (upgrade that models folder instead, so its ``checkpoint.sha256`` follows).
    """
    from cbp_prio.model.checkpoint import checkpoint_file, load_model, migrate_checkpoint

    changed = {}
    for path in paths:
        p = checkpoint_file(path)
        beside = p.parent / MANIFEST_FILE
        if beside.is_file() and (spec := read_manifest(p.parent).checkpoint) is not None and spec.file == p.name:
            raise ModelFileError(f"{p}: listed by {beside}; upgrade the folder: python -m export.migrate {p.parent}")
        dropped = migrate_checkpoint(p)
        load_model(p)
        if dropped:
            changed[str(path)] = dropped
    return changed


def main(argv: Sequence[str] | None = None) -> int:
    """Migrate the folders and checkpoints given on the command line.

    Args:
        argv: arguments without the program name.

    Returns:
        Exit code 0.
    """
    parser = argparse.ArgumentParser(prog="python -m export.migrate", description=__doc__.splitlines()[0])
    parser.add_argument("models_dirs", nargs="*", help="models folders (each with manifest.json)")
    parser.add_argument(
        "--checkpoint", action="append", default=[], help="a model.pt / checkpoint.pt to upgrade (repeatable)"
    )
    args = parser.parse_args(argv)
    if not args.models_dirs and not args.checkpoint:
        parser.error("give a models folder or --checkpoint FILE")
    for d in args.models_dirs:
        m = migrate(d)
        print(f"{Path(d) / MANIFEST_FILE}: format {m.format_version}, model_version {m.model_version}")
    changed = migrate_checkpoints(args.checkpoint)
    for path in args.checkpoint:
        dropped = changed.get(str(path))
        print(f"{path}: " + (f"dropped {', '.join(dropped)}" if dropped else "already current"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
