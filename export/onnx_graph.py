"""What every exported graph shares: the opset, the dynamo export call, dimension names, stripped metadata, I/O specs.

`export.onnx_export` (encoder + query head) and `export.select_graph` (the fused select graph) both export
through `export_graph`, so the two kinds of graph are built with the same exporter settings, carry the
manifest's names for their dynamic axes and no exporter debug metadata, and are described in the
manifest by `io_spec`.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any, Final

import numpy as np
import onnx
import torch
from torch import Tensor, nn

from cbp_prio.manifest import TensorSpec

OPSET: Final = 18
"""ONNX opset of every exported graph."""
MAX_DIM: Final = 1 << 16
"""Upper bound of the dynamic dimensions given to the exporter."""
MEANS_TOLERANCE_M: Final = 1e-4
"""Largest allowed |onnxruntime - torch| of predicted means [m]."""


class ExportVerificationError(RuntimeError):
    """onnxruntime and torch disagree (or produce non-finite values) on a verification case."""


def export_graph(
    module: nn.Module,
    inputs: Mapping[str, Tensor],
    dims: Mapping[str, Any],
    dynamic: Mapping[str, str],
    output_names: Sequence[str],
) -> onnx.ModelProto:
    """Export a module with the torch dynamo exporter at `OPSET`, axis 1 of the named inputs dynamic.

    Args:
        module: the graph module (eval mode).
        inputs: example inputs by name, in the graph's input order.
        dims: axis name -> ``torch.export.Dim``.
        dynamic: input name -> the name of its dynamic axis 1 (a key of ``dims``).
        output_names: the graph's output names.

    Returns:
        The ONNX model, dynamic axes named (`name_dynamic_dims`), debug metadata stripped
        (`strip_debug_metadata`).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            module,
            tuple(inputs.values()),
            dynamo=True,
            dynamic_shapes={name: {1: dims[axis]} for name, axis in dynamic.items()},
            opset_version=OPSET,
            input_names=list(inputs),
            output_names=list(output_names),
            verbose=False,
        )
    assert program is not None
    proto = program.model_proto
    name_dynamic_dims(proto, dynamic)
    strip_debug_metadata(proto)
    return proto


def strip_debug_metadata(proto: onnx.ModelProto) -> None:
    """Drop the exporter's per-node debug metadata (stack traces, fx names, local paths; ~3/4 of a small graph).

    Args:
        proto: the model, changed in place.
    """
    for node in proto.graph.node:
        del node.metadata_props[:]
        node.doc_string = ""
    for value in (*proto.graph.value_info, *proto.graph.input, *proto.graph.output):
        del value.metadata_props[:]


def name_dynamic_dims(proto: onnx.ModelProto, dynamic: Mapping[str, str]) -> None:
    """Give the graph inputs' dynamic axis 1 the manifest's name (A, L, Q, N, S).

    Args:
        proto: the model, changed in place.
        dynamic: input name -> axis name.
    """
    for value in proto.graph.input:
        axis = dynamic.get(value.name)
        if axis is None:
            continue
        dim = value.type.tensor_type.shape.dim[1]
        if dim.HasField("dim_param") or not dim.HasField("dim_value"):
            dim.dim_param = axis


def _shape_of(value: onnx.ValueInfoProto) -> list[int | str]:
    out: list[int | str] = []
    for d in value.type.tensor_type.shape.dim:
        out.append(d.dim_value if d.HasField("dim_value") else (d.dim_param or "?"))
    return out


def io_spec(proto: onnx.ModelProto) -> tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]:
    """The manifest's description of a graph's inputs and outputs.

    Args:
        proto: the model.

    Returns:
        (inputs, outputs): name, shape (ints and axis names) and numpy dtype name of each.
    """

    def one(v: onnx.ValueInfoProto) -> TensorSpec:
        elem = onnx.helper.tensor_dtype_to_np_dtype(v.type.tensor_type.elem_type)
        return TensorSpec(v.name, tuple(_shape_of(v)), str(np.dtype(elem)))

    return tuple(one(v) for v in proto.graph.input), tuple(one(v) for v in proto.graph.output)
