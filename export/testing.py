"""Tiny untrained models exported once per test session, with their checkpoint (for the torch-side tests).

The torch-free tests use the committed copies under ``tests/data`` instead (`export.tiny_model`,
same weights and sizes).
"""

from __future__ import annotations

from pathlib import Path

from cbp_prio.manifest import MANIFEST_FILE
from export.tiny_model import TINY_EVAL, TINY_MAX_AGENTS, write_tiny_model

__all__ = ["TINY_EVAL", "TINY_MAX_AGENTS", "tiny_models_dir"]


def tiny_models_dir(root: Path, fusion: str = "early") -> Path:
    """Create (once) a tiny untrained model under ``root/models``, checkpoint kept beside the graphs.

    Args:
        root: a scratch folder (e.g. pytest's session base temp); reused when already exported.
        fusion: the model's query fusion (`cbp_prio.model.config.Fusion` value; "none" ignores queries).

    Returns:
        The models folder (graphs, manifest with `TINY_EVAL`, ``model.pt``).
    """
    out = root / "models"
    if (out / MANIFEST_FILE).is_file():
        return out
    return write_tiny_model(out, fusion, keep_checkpoint=True, verify=False)
