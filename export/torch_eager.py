"""The shipped model's weights run in torch eager mode behind the runtime's graph interface.

`torch_predictor` builds a `cbp_prio.runtime.Predictor` whose two "graphs" are the checkpoint's
torch modules: same features, same selection code, same manifest checks; only the network runs
in torch instead of onnxruntime. Used by ``cbp-prio bench-select`` (loaded lazily when torch is
installed) for the onnxruntime vs torch-eager comparison. Lives in ``export/`` because it needs
torch and ``cbp_prio.model``, which the package's runtime and benchmarks never import.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from cbp_prio.features import ENCODER_INPUTS
from cbp_prio.model.checkpoint import load_model
from cbp_prio.runtime import QUERY_HEAD_INPUTS, Predictor

TORCH_VERSION_TAG = "+torch"
"""Appended to the model version of a torch-eager predictor (so results name the backend)."""


class TorchGraph:
    """A torch callable behind the `cbp_prio.runtime.GraphSession` interface (``run(names, feed)``)."""

    def __init__(self, fn: Callable[..., Any], input_names: Sequence[str]) -> None:
        """Wrap a callable.

        Args:
            fn: takes the inputs as tensors, in ``input_names`` order; returns a tensor or a tuple.
            input_names: the graph's input names.
        """
        self._fn = fn
        self._inputs = tuple(input_names)

    def run(self, output_names: Sequence[str] | None, input_feed: Mapping[str, Any]) -> list[Any]:
        """Run the callable under ``torch.inference_mode``.

        Args:
            output_names: ignored (all outputs, in the graph's order).
            input_feed: name -> numpy array.

        Returns:
            The outputs as numpy arrays.
        """
        with torch.inference_mode():
            out = self._fn(*(torch.from_numpy(np.ascontiguousarray(input_feed[k])) for k in self._inputs))
        outs = out if isinstance(out, tuple) else (out,)
        return [o.numpy() for o in outs]


def torch_predictor(checkpoint: str | os.PathLike[str], reference: Predictor, threads: int = 1) -> Predictor:
    """A predictor running the checkpoint's weights in torch eager mode.

    Args:
        checkpoint: ``model.pt`` the reference's graphs were exported from.
        reference: the onnxruntime predictor of the same models folder (its manifest is reused,
            with `TORCH_VERSION_TAG` appended to the model version).
        threads: torch intra-op threads (``torch.set_num_threads``; process-wide).

    Returns:
        The predictor.
    """
    torch.set_num_threads(max(1, int(threads)))
    model, _, _ = load_model(checkpoint)

    def head(*args: Any) -> tuple[Any, ...]:
        refined, _ = model.query_head(*args, with_first=False)  # type: ignore[misc]
        return refined.logits, refined.means, refined.log_sigmas, refined.rho

    manifest = dataclasses.replace(reference.manifest, model_version=reference.model_version + TORCH_VERSION_TAG)
    fused = None
    if reference.fused is not None:  # the same fused select computation, eager (a like-for-like comparison)
        from cbp_prio.fast_select import SELECT_EXTRA_INPUTS, FusedSelect
        from export.select_graph import SelectGraph

        top, stride, mi_ref = reference.fused.top_modes, reference.fused.kl_stride, reference.fused.mi_reference
        graph = TorchGraph(SelectGraph(model, top, stride, mi_ref).eval(), (*ENCODER_INPUTS, *SELECT_EXTRA_INPUTS))
        fused = FusedSelect(graph, top, manifest.model_version, "torch eager SelectGraph", stride, mi_ref)
    return Predictor(
        manifest, TorchGraph(model.encode, ENCODER_INPUTS), TorchGraph(head, QUERY_HEAD_INPUTS), fused=fused
    )
