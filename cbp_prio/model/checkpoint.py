"""Checkpoint files: names, safe loading, atomic saving, provenance, and the one-time upgrade of old files.

A checkpoint is a ``torch.save`` dict of tensors and plain data: ``config`` (`ExperimentConfig.to_dict`),
``model`` (the state dict) and ``meta`` (``model.pt``), or ``optimizer``, ``step`` and ``elapsed_s``
instead of ``meta`` (``checkpoint.pt``, the full training state). Files are read with
``torch.load(weights_only=True)``, so a crafted pickle cannot run code.

Config fields of experiments that were measured and not kept (`RETIRED_FIELDS`) are not read: a file
that still has them is upgraded once by `migrate_checkpoint` (``python -m export.migrate --checkpoint
FILE``), which drops them where their value is the one that computes what the current network
computes, and refuses a file that used one of the retired modules.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any, Final

import torch

from cbp_prio.errors import ModelFileError
from cbp_prio.io_utils import atomic_path, sha256_bytes
from cbp_prio.manifest import MANIFEST_FILE, read_manifest
from cbp_prio.model.config import ExperimentConfig
from cbp_prio.model.network import CBPModel

CHECKPOINT_NAME: Final = "checkpoint.pt"
"""The full training state in a run folder (``--resume`` reads it)."""
MODEL_NAME: Final = "model.pt"
"""Weights + config + meta of a run or models folder (what evaluation and export read)."""
MIGRATE_COMMAND: Final = "python -m export.migrate --checkpoint"

RETIRED_FIELDS: Final[dict[tuple[str, str], Any]] = {
    ("model", "mode_compat"): False,
    ("model", "query_conflict"): False,
    ("model", "query_pair_gate"): False,
    ("loss", "surprise_weight"): 0.0,
    ("train", "new_module_lr_scale"): None,
}
"""(config section, field) of retired experiments -> the value under which a checkpoint computes what the
current network computes (None: any value; the field only scaled the learning rate of retired modules).
Their code is in git history before the commit that retired them."""


class CheckpointMigrationError(ModelFileError):
    """A checkpoint cannot be upgraded: it used a retired module, or it does not load afterwards."""


def load_weights_only(source: str | os.PathLike[str] | io.BytesIO, path: str | os.PathLike[str]) -> Any:
    """``torch.load(weights_only=True)`` on CPU: a crafted pickle cannot run code.

    Args:
        source: the file or its bytes.
        path: the file's path, for the error message.

    Returns:
        The unpickled tensors and plain data.

    Raises:
        ModelFileError: disallowed or corrupt content (torch raises UnpicklingError / RuntimeError).
    """
    try:
        return torch.load(source, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ModelFileError(f"{path}: not a weights-only checkpoint ({type(e).__name__}: {e})") from e


def save_atomic(obj: Any, path: str | os.PathLike[str]) -> None:
    """``torch.save`` through a temp file renamed into place (readers never see a partial file).

    Args:
        obj: the checkpoint dict.
        path: destination.
    """
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def checkpoint_file(path: str | os.PathLike[str]) -> Path:
    """The checkpoint a ``--model``-style argument names: the file itself, or ``model.pt`` in a folder.

    Args:
        path: a ``model.pt``/``checkpoint.pt`` file, or a run/models folder holding ``model.pt``.

    Returns:
        The file's path.

    Raises:
        FileNotFoundError: no such checkpoint.
    """
    p = Path(path)
    if p.is_dir():
        p = p / MODEL_NAME
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no model checkpoint")
    return p


def data_summary(data_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """What a model was trained or evaluated on: the generator's arguments, seeds and counts.

    Args:
        data_dir: a folder written by ``cbp-prio generate``.

    Returns:
        ``{"dir", "arguments", "seed_policy", "summary"}`` from its ``index.json``.
    """
    from cbp_prio.sources.shards import load_index

    index = load_index(data_dir)
    return {
        "dir": str(data_dir),
        "arguments": index.get("arguments"),
        "seed_policy": index.get("seed_policy"),
        "summary": index.get("summary"),
    }


def retired_fields(config: dict[str, Any]) -> list[str]:
    """The `RETIRED_FIELDS` a checkpoint's config dict still has, as ``section.field``.

    Args:
        config: the ``config`` entry of a checkpoint.

    Returns:
        The names, in `RETIRED_FIELDS` order (empty for a current checkpoint).
    """
    return [f"{sec}.{name}" for sec, name in RETIRED_FIELDS if name in config.get(sec, {})]


def config_from_checkpoint(config: dict[str, Any], path: str | os.PathLike[str]) -> ExperimentConfig:
    """`ExperimentConfig.from_dict` of a checkpoint's config, refusing retired fields with the upgrade command.

    Args:
        config: the ``config`` entry of a checkpoint.
        path: the file, for the message.

    Returns:
        The config.

    Raises:
        ModelFileError: the config has `RETIRED_FIELDS` (run `MIGRATE_COMMAND` once) or unknown fields.
    """
    old = retired_fields(config)
    if old:
        raise ModelFileError(
            f"{path}: written with retired config fields {', '.join(old)}; upgrade it once with "
            f"`{MIGRATE_COMMAND} {path}` (a models folder: `python -m export.migrate DIR`)"
        )
    try:
        return ExperimentConfig.from_dict(config)
    except (TypeError, KeyError, ValueError) as e:
        raise ModelFileError(f"{path}: config does not match this version ({type(e).__name__}: {e})") from e


def load_model(
    path: str | os.PathLike[str], expected_sha256: str | None = None
) -> tuple[CBPModel, ExperimentConfig, dict[str, Any]]:
    """Load a `model.pt` or `checkpoint.pt` safely: tensors and plain data only, hash checked where known.

    The file is read with ``torch.load(weights_only=True)`` (a crafted pickle cannot run code). Its
    sha256 must equal ``expected_sha256`` when given, else the ``checkpoint.sha256`` of a
    ``manifest.json`` beside it that names this file (a models folder, e.g. the shipped model).

    Args:
        path: the file, or a run/models folder holding ``model.pt``.
        expected_sha256: hex sha256 the file must have (None: from a manifest beside it, if any).

    Returns:
        The model in eval mode, its config, and the file's metadata dict.

    Raises:
        FileNotFoundError: no such checkpoint.
        ModelFileError: the hash does not match, the file is not a loadable weights-only checkpoint,
            or it has retired config fields (`config_from_checkpoint`).
    """
    p = checkpoint_file(path)
    data = p.read_bytes()
    expected, source = expected_sha256, "the expected sha256"
    beside = p.parent / MANIFEST_FILE
    if expected is None and beside.is_file():
        manifest = read_manifest(p.parent)
        if manifest.checkpoint is not None and manifest.checkpoint.file == p.name:
            expected, source = manifest.checkpoint.sha256, f"checkpoint.sha256 of {beside}"
    digest = sha256_bytes(data)
    if expected is not None and digest != expected:
        raise ModelFileError(
            f"{p}: sha256 {digest[:16]}... does not match {source} {expected[:16]}... (corrupt or replaced checkpoint)"
        )
    blob = _read_blob(data, p)
    config = config_from_checkpoint(blob["config"], p)
    model = CBPModel(config.model, config.features)
    model.load_state_dict(blob["model"])
    model.eval()
    return model, config, blob.get("meta", {})


def _read_blob(data: bytes, path: Path) -> dict[str, Any]:
    """A checkpoint's dict from its bytes (weights only), checked to have ``config`` and ``model``."""
    blob = load_weights_only(io.BytesIO(data), path)
    if not isinstance(blob, dict) or "config" not in blob or "model" not in blob:
        raise ModelFileError(f"{path}: not a cbp-prio checkpoint (needs 'config' and 'model' entries)")
    return blob


def migrate_checkpoint(path: str | os.PathLike[str]) -> list[str]:
    """Upgrade a checkpoint file in place: drop its `RETIRED_FIELDS`, then check that it loads.

    A field whose value is not its retired value (the checkpoint used a retired module or loss) is
    refused. The file is rewritten atomically, and only when it had retired fields; its weights,
    optimiser state and metadata are kept as they are. A manifest beside it that lists the file
    needs its ``checkpoint.sha256`` updated afterwards (`export.migrate` does it).

    Args:
        path: a ``model.pt`` or ``checkpoint.pt`` (or a folder holding ``model.pt``).

    Returns:
        The fields dropped, as ``section.field`` (empty: the file was current and is untouched).

    Raises:
        CheckpointMigrationError: a retired field has another value, or the result does not load.
        ModelFileError: not a weights-only cbp-prio checkpoint.
    """
    p = checkpoint_file(path)
    blob = _read_blob(p.read_bytes(), p)
    config = {sec: dict(v) if isinstance(v, dict) else v for sec, v in blob["config"].items()}
    dropped = []
    for (sec, name), off in RETIRED_FIELDS.items():
        if name not in config.get(sec, {}):
            continue
        value = config[sec].pop(name)
        if off is not None and value != off:
            raise CheckpointMigrationError(
                f"{p}: {sec}.{name} = {value!r}; the checkpoint uses a retired experiment that this version "
                f"cannot run (only {off!r} can be upgraded)"
            )
        dropped.append(f"{sec}.{name}")
    if not dropped:
        return []
    try:
        upgraded = ExperimentConfig.from_dict(config)
        CBPModel(upgraded.model, upgraded.features).load_state_dict(blob["model"])
    except Exception as e:
        raise CheckpointMigrationError(f"{p}: does not load after dropping {dropped} ({type(e).__name__}: {e})") from e
    save_atomic({**blob, "config": config}, p)
    return dropped
