"""The fused select graph at run time: MI scores of every candidate in ONE onnxruntime run (numpy + onnxruntime).

A models folder may hold a third graph, ``cbp_select.onnx`` (written by ``export.select_graph``,
listed in ``manifest.json`` as ``graphs.select`` with its sha256). It chains encoder -> marginal
of every agent -> the ego's top modes -> conditionals of every candidate -> closed-form MI
(variational KL over every k-th future step, k the graph's ``kl_stride``) -> the marginal of the
best S candidates, so `cbp_prio.select` needs one graph call instead of four with numpy in between.
`FusedSelect.load` checks the file against the manifest's sha256 and creates its session once
(immutable afterwards, thread-safe); `FusedSelect.run` runs it on the batched arrays of
`cbp_prio.features.stack_features`.

Shapes: A agents (ego first), C = A - 1 candidates, S final slots, K modes, F future steps,
D embedding width.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat32, NDArrayFloat64, NDArrayInt
from cbp_prio.errors import ModelFileError
from cbp_prio.features import ENCODER_INPUTS
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.interactivity import MI_REFERENCES
from cbp_prio.io_utils import resolve_inside, sha256_bytes

SELECT_FILE: Final = "cbp_select.onnx"
SELECT_KEY: Final = "select"
"""Key of the fused graph in the manifest's ``graphs``."""
SELECT_EXTRA_INPUTS: Final = ("agent_speed", "select_slots")
"""Inputs of the fused graph after `cbp_prio.features.ENCODER_INPUTS`."""
SELECT_OUTPUTS: Final = (
    "agent_emb",
    "marginal_logits",
    "marginal_means",
    "marginal_log_sigmas",
    "marginal_rho",
    "scores",
    "order",
    "final_logits",
    "final_means",
    "final_log_sigmas",
    "final_rho",
)
METADATA_TOP_MODES: Final = "cbp_select.top_modes"
"""ONNX metadata key: ego modes used as conditional queries."""
METADATA_KL: Final = "cbp_select.kl"
"""ONNX metadata key: the KL estimator inside the graph (`KL_NAME`)."""
METADATA_MODEL_VERSION: Final = "cbp_select.model_version"
"""ONNX metadata key: the model version of the weights in the graph."""
METADATA_KL_STRIDE: Final = "cbp_select.kl_stride"
"""ONNX metadata key: the KL's step stride (`cbp_prio.interactivity.kl_step_indices`; absent: 1, all steps)."""
METADATA_MI_REFERENCE: Final = "cbp_select.mi_reference"
"""ONNX metadata key: the MI's reference (`cbp_prio.interactivity.MI_REFERENCES`; absent: ``"marginal"``)."""
KL_NAME: Final = "variational"
"""The graph's KL: `cbp_prio.interactivity`'s ``"variational"`` estimator (closed form, the stride's steps)."""
_MANIFEST_FILE: Final = "manifest.json"


@dataclass(frozen=True, eq=False)
class FusedResult:
    """Outputs of one fused run, ego frame.

    Attributes:
        agent_emb: (1, A, D) float32 agent embeddings (the encoder's output).
        marginal: (A,) marginal of every agent (ego = 0), all agents predicted together.
        scores: (C,) float64 MI [nats] of candidates 1..A-1 with the ego.
        order: (S,) int64 candidate positions (0-based, into 1..A-1) of the S best scores, best first.
        final: (S,) marginal of those S candidates, predicted with only them in the predicted set.
    """

    agent_emb: NDArrayFloat32
    marginal: TrajectoryGMM
    scores: NDArrayFloat64
    order: NDArrayInt
    final: TrajectoryGMM


def session_options(threads: int = 1, inter_op_threads: int = 1) -> Any:
    """The onnxruntime options every deployment session uses (the runtime's graphs and the fused graph).

    Args:
        threads: intra-op threads (at least 1).
        inter_op_threads: inter-op threads (at least 1).

    Returns:
        An ``onnxruntime.SessionOptions``: sequential execution, all graph optimisations, warnings off.
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = max(1, int(threads))
    options.inter_op_num_threads = max(1, int(inter_op_threads))
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    return options


def load_select_graph(root: Path, entry: Mapping[str, Any], threads: int = 1) -> FusedSelect:
    """Open a models folder's fused graph from its manifest entry, after checking the file's sha256.

    Args:
        root: the models folder.
        entry: the manifest's ``graphs.select`` object (``file``, ``sha256``).
        threads: onnxruntime intra-op threads.

    Returns:
        The loaded graph.

    Raises:
        ModelFileError: malformed entry, file missing or outside the folder (a symlink to a file
            elsewhere included), sha256 mismatch, or a bad interface (see `FusedSelect.from_session`).
    """
    import onnxruntime as ort

    where = f"{root / _MANIFEST_FILE} graphs.{SELECT_KEY}"
    file, sha = entry.get("file"), entry.get("sha256")
    if not isinstance(file, str) or not isinstance(sha, str) or resolve_inside(root, file) is None:
        raise ModelFileError(
            f"{where}: needs a sha256 and a file name inside the models folder {root} (once symlinks are "
            f"resolved), got file={file!r}, sha256={sha!r}"
        )
    path = root / file
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ModelFileError(f"{path}: cannot read the fused select graph ({where}.file): {e}") from e
    digest = sha256_bytes(data)
    if digest != sha:
        raise ModelFileError(
            f"{path}: sha256 {digest[:16]}... does not match {where}.sha256 {sha[:16]}... "
            "(corrupt or mismatched graph file; re-export)"
        )
    options = session_options(threads)
    try:
        session = ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise ModelFileError(f"{path}: onnxruntime cannot load the graph ({e})") from e
    return FusedSelect.from_session(session, where=str(path))


class FusedSelect:
    """The fused select graph of a models folder, ready to run (immutable; thread-safe like its session).

    Attributes:
        top_modes: ego modes the graph uses as conditional queries.
        model_version: model version of the weights in the graph ("" when unknown).
        where: the graph file (or a label), for messages.
    """

    def __init__(
        self,
        session: Any,
        top_modes: int,
        model_version: str = "",
        where: str = SELECT_FILE,
        kl_stride: int = 1,
        mi_reference: str = "marginal",
    ) -> None:
        """Wrap something that runs the graph (an onnxruntime session, or the torch-eager twin).

        Args:
            session: has onnxruntime's ``run(output_names, input_feed)``.
            top_modes: the graph's ego modes.
            model_version: the model version of its weights.
            where: label for messages.
            kl_stride: the graph's KL step stride.
            mi_reference: the graph's MI reference.
        """
        self._session = session
        self.top_modes = int(top_modes)
        self.kl_stride = int(kl_stride)
        self.mi_reference = str(mi_reference)
        self.model_version = str(model_version)
        self.where = where

    @classmethod
    def from_session(cls, session: Any, where: str = SELECT_FILE) -> FusedSelect:
        """Wrap an onnxruntime session of ``cbp_select.onnx`` after checking its interface and metadata.

        Args:
            session: an ``onnxruntime.InferenceSession``.
            where: the graph file, for messages.

        Returns:
            The wrapped graph.

        Raises:
            ModelFileError: the graph's inputs/outputs are not the ones this runtime feeds and
                reads, or its metadata lacks the top modes or names another KL.
        """
        inputs = tuple(i.name for i in session.get_inputs())
        outputs = tuple(o.name for o in session.get_outputs())
        if inputs != (*ENCODER_INPUTS, *SELECT_EXTRA_INPUTS) or outputs != SELECT_OUTPUTS:
            raise ModelFileError(f"{where}: graph inputs {inputs} / outputs {outputs} differ from the runtime's")
        meta = dict(session.get_modelmeta().custom_metadata_map)
        try:
            top_modes = int(meta[METADATA_TOP_MODES])
        except (KeyError, ValueError) as e:
            raise ModelFileError(f"{where}: metadata {METADATA_TOP_MODES!r} missing or not an int ({e})") from e
        if meta.get(METADATA_KL) != KL_NAME:
            got = meta.get(METADATA_KL)
            raise ModelFileError(f"{where}: metadata {METADATA_KL!r} is {got!r}, expected {KL_NAME!r}")
        try:
            kl_stride = int(meta.get(METADATA_KL_STRIDE, "1"))
        except ValueError as e:
            raise ModelFileError(f"{where}: metadata {METADATA_KL_STRIDE!r} is not an int ({e})") from e
        if kl_stride < 1:
            raise ModelFileError(f"{where}: metadata {METADATA_KL_STRIDE!r} is {kl_stride}, expected >= 1")
        mi_reference = meta.get(METADATA_MI_REFERENCE, "marginal")
        if mi_reference not in MI_REFERENCES:
            raise ModelFileError(f"{where}: metadata {METADATA_MI_REFERENCE!r} is {mi_reference!r}, expected one "
                                 f"of {MI_REFERENCES}")
        return cls(session, top_modes, str(meta.get(METADATA_MODEL_VERSION, "")), where, kl_stride, mi_reference)

    @classmethod
    def load(cls, models_dir: str | os.PathLike[str], threads: int = 1) -> FusedSelect:
        """Load the fused graph of a models folder (its manifest must list ``graphs.select``).

        Args:
            models_dir: the models folder.
            threads: onnxruntime intra-op threads.

        Returns:
            The loaded graph.

        Raises:
            ModelFileError: no such entry, or see `load_select_graph`.
        """
        root = Path(models_dir)
        manifest_path = root / _MANIFEST_FILE
        try:
            manifest = json.loads(manifest_path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ModelFileError(f"{manifest_path}: cannot read the manifest ({e})") from e
        graphs = manifest.get("graphs") if isinstance(manifest, dict) else None
        entry = graphs.get(SELECT_KEY) if isinstance(graphs, dict) else None
        if not isinstance(entry, dict):
            raise ModelFileError(
                f"{manifest_path}: no graphs.{SELECT_KEY} entry (add the fused graph with "
                f"`python -m export.select_graph --models {root}`)"
            )
        return load_select_graph(root, entry, threads)

    def run(self, inputs: Mapping[str, np.ndarray], slots: int) -> FusedResult:
        """One fused run.

        Args:
            inputs: the batched (B = 1) arrays of `cbp_prio.features.stack_features` (A >= 2).
            slots: S, candidates whose final marginal is predicted (1 <= S <= A - 1).

        Returns:
            The outputs (ego frame).

        Raises:
            ValueError: A < 2 or ``slots`` out of range (never sent to the graph).
        """
        num_agents = int(inputs["agent_xy"].shape[1])
        if num_agents < 2 or not 1 <= slots <= num_agents - 1:
            raise ValueError(f"fused select needs A >= 2 and 1 <= slots <= A - 1, got A={num_agents}, slots={slots}")
        feeds = {k: inputs[k] for k in (*ENCODER_INPUTS, "agent_speed")}
        feeds["select_slots"] = np.ones((1, int(slots)), dtype=np.float32)
        out = self._session.run(list(SELECT_OUTPUTS), feeds)
        emb, m_logits, m_means, m_ls, m_rho, scores, order, f_logits, f_means, f_ls, f_rho = out
        return FusedResult(
            agent_emb=np.asarray(emb),
            marginal=TrajectoryGMM(m_logits[0, 0], m_means[0, 0], m_ls[0, 0], m_rho[0, 0]),
            scores=np.asarray(scores[0], dtype=np.float64),
            order=np.asarray(order[0], dtype=np.int64),
            final=TrajectoryGMM(f_logits[0, 0], f_means[0, 0], f_ls[0, 0], f_rho[0, 0]),
        )

    def __repr__(self) -> str:
        return (f"FusedSelect(top_modes={self.top_modes}, kl_stride={self.kl_stride}, "
                f"mi_reference={self.mi_reference!r}, "
                f"model_version={self.model_version!r}, where={self.where!r})")
