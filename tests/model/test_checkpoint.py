"""Checkpoint files: retired config fields are refused on load and upgraded once by the migration."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch
from model_helpers import tiny_config

from cbp_prio.errors import ModelFileError
from cbp_prio.io_utils import sha256_file, write_json_atomic
from cbp_prio.manifest import MANIFEST_FILE
from cbp_prio.model.checkpoint import (
    CHECKPOINT_NAME,
    MODEL_NAME,
    RETIRED_FIELDS,
    CheckpointMigrationError,
    load_model,
    migrate_checkpoint,
)
from cbp_prio.model.network import CBPModel

OLD_VALUES: dict[tuple[str, str], Any] = {**RETIRED_FIELDS, ("train", "new_module_lr_scale"): 10.0}
"""The retired fields as a checkpoint of the last version that had them wrote them (a warm start's lr scale)."""


def _write(path: Path, config: dict[str, Any], state: dict[str, torch.Tensor], **extra: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": config, "model": state, **extra}, path)
    return path


def _old_config(config: dict[str, Any], **overrides: Any) -> dict[str, Any]:
    """``config`` with every retired field added (``section__field=value`` overrides their values)."""
    out = json.loads(json.dumps(config))
    for (sec, name), value in OLD_VALUES.items():
        out[sec][name] = overrides.get(f"{sec}__{name}", value)
    return out


@pytest.fixture(scope="module")
def plain() -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """A tiny model's current config dict and weights."""
    cfg = tiny_config()
    torch.manual_seed(0)
    return cfg.to_dict(), CBPModel(cfg.model, cfg.features).state_dict()


def test_retired_fields_are_refused_with_the_upgrade_command(plain: Any, tmp_path: Path) -> None:
    config, state = plain
    old = _write(tmp_path / MODEL_NAME, _old_config(config), state, meta={})
    with pytest.raises(ModelFileError, match=r"model\.mode_compat.*python -m export\.migrate --checkpoint"):
        load_model(old)


def test_migration_drops_the_retired_fields_once_and_keeps_weights_and_state(plain: Any, tmp_path: Path) -> None:
    config, state = plain
    extra = {"optimizer": {"state": {}, "param_groups": []}, "step": 7, "elapsed_s": 1.5}
    old = _write(tmp_path / CHECKPOINT_NAME, _old_config(config), state, **extra)
    assert migrate_checkpoint(old) == [f"{sec}.{name}" for sec, name in RETIRED_FIELDS]
    blob = torch.load(old, weights_only=True)
    assert blob["config"] == config and blob["step"] == 7 and blob["optimizer"] == extra["optimizer"]
    model, cfg, _ = load_model(old)
    assert cfg.to_dict() == config
    assert all(torch.equal(model.state_dict()[k], v) for k, v in state.items())
    before = sha256_file(old)
    assert migrate_checkpoint(old) == [] and sha256_file(old) == before  # current: untouched


@pytest.mark.parametrize(
    "field", ["model__mode_compat", "model__query_conflict", "model__query_pair_gate", "loss__surprise_weight"]
)
def test_a_checkpoint_that_used_a_retired_experiment_is_refused_untouched(
    plain: Any, tmp_path: Path, field: str
) -> None:
    config, state = plain
    on = 1.0 if field.startswith("loss") else True
    old = _write(tmp_path / MODEL_NAME, _old_config(config, **{field: on}), state, meta={})
    before = sha256_file(old)
    with pytest.raises(CheckpointMigrationError, match=field.replace("__", ".")):
        migrate_checkpoint(old)
    assert sha256_file(old) == before


def test_export_migrate_upgrades_a_models_folder_and_its_manifest_checksum(
    tiny_model_dir: Path, tmp_path: Path
) -> None:
    """The committed tiny model's folder with an old-style ``model.pt`` of its weights (as exported before
    the fields were retired): ``python -m export.migrate DIR`` upgrades the checkpoint, its manifest's
    ``checkpoint.sha256`` follows, and the checkpoint then loads against it; ``--checkpoint`` on a file
    that a manifest lists is refused (the checksum would be left behind)."""
    from export.migrate import main
    from export.tiny_model import TINY_SEED
    from export.tiny_model import tiny_config as export_tiny_config

    models = Path(shutil.copytree(tiny_model_dir, tmp_path / "models"))
    cfg = export_tiny_config()
    torch.manual_seed(TINY_SEED)
    model = CBPModel(cfg.model, cfg.features)  # type: ignore[attr-defined]
    ckpt = _write(models / MODEL_NAME, _old_config(cfg.to_dict()), model.state_dict(), meta={"steps": 0})  # type: ignore[attr-defined]
    manifest = json.loads((models / MANIFEST_FILE).read_text())
    manifest["checkpoint"]["sha256"] = sha256_file(ckpt)
    write_json_atomic(models / MANIFEST_FILE, manifest)
    with pytest.raises(ModelFileError, match="upgrade the folder"):
        main(["--checkpoint", str(ckpt)])
    assert main([str(models)]) == 0
    after = json.loads((models / MANIFEST_FILE).read_text())
    assert after["checkpoint"]["sha256"] == sha256_file(ckpt) != manifest["checkpoint"]["sha256"]
    assert after["graphs"] == manifest["graphs"]
    _, loaded, _ = load_model(models)  # the sha256 check against the manifest passes
    assert loaded.to_dict() == cfg.to_dict()  # type: ignore[attr-defined]
