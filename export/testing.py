"""A tiny untrained model exported once per test session (tests must not depend on ``models/``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Final

from cbp_prio.config import FeatureConfig
from cbp_prio.runtime import CHECKPOINT_FILE, MANIFEST_FILE

TINY_EVAL: Final = {"conditional": {"wade6": 1.5}, "marginal": {"wade6": 1.7}, "scenes": 3}
"""The fake ``cbp-prio evaluate`` output stored in the tiny model's manifest."""
TINY_MAX_AGENTS: Final = 24
"""Agent cap of the tiny model's features (small, so tests can exceed it cheaply)."""


def tiny_models_dir(root: Path, fusion: str = "early") -> Path:
    """Create (once) a tiny untrained checkpoint under ``root/ckpt`` and export it to ``root/models``.

    Args:
        root: a scratch folder (e.g. pytest's session base temp); reused when already exported.
        fusion: the model's query fusion (`cbp_prio.model.config.Fusion` value; "none" ignores queries).

    Returns:
        The models folder (graphs, manifest with `TINY_EVAL`, checkpoint copy).
    """
    import torch

    from cbp_prio.model.config import ExperimentConfig, Fusion, ModelConfig
    from cbp_prio.model.train import build_model
    from export.onnx_export import export_model

    out = root / "models"
    if (out / MANIFEST_FILE).is_file():
        return out
    config = ExperimentConfig(
        model=ModelConfig(hidden=32, lstm_hidden=16, heads=2, encoder_blocks=1, fusion=Fusion(fusion)),
        features=FeatureConfig(max_agents=TINY_MAX_AGENTS),
    )
    model = build_model(config)
    ckpt = root / "ckpt" / CHECKPOINT_FILE
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "config": config.to_dict(),
            "model": model.state_dict(),
            "meta": {"steps": 0, "train_scenes": 0, "note": "untrained test model"},
        },
        ckpt,
    )
    eval_json = root / "eval.json"
    eval_json.write_text(json.dumps(TINY_EVAL))
    export_model(ckpt, out, eval_json=eval_json, verify=False)
    return out
