"""Deployment export: a checkpoint -> ``cbp_encoder.onnx``, ``cbp_query_head.onnx``, ``manifest.json``.

Run ``python -m export --checkpoint RUN/model.pt`` from the repository root: it writes ``models/``, the folder
for your own models (``--out DIR`` for another; ``--out cbp_prio/shipped_model`` replaces the shipped model).
``export`` is a repo-level tool, not part of the installed wheel. Needs torch, onnx and onnxscript
(the ``train`` extra); the runtime that reads the result (`cbp_prio.runtime`) needs neither.
"""

from __future__ import annotations

from typing import Any

__all__ = ["ExportVerificationError", "export_model", "verify_export"]


def __getattr__(name: str) -> Any:
    if name == "ExportVerificationError":
        from export import onnx_graph

        return onnx_graph.ExportVerificationError
    if name in __all__:
        from export import onnx_export

        return getattr(onnx_export, name)
    raise AttributeError(f"module 'export' has no attribute {name!r}")
