"""Checkpoint -> two ONNX graphs + ``manifest.json``, verified against torch before anything counts.

The graphs (torch dynamo exporter, onnxscript, opset 18) are the two halves of `CBPModel`:

- ``cbp_encoder.onnx``: `ENCODER_INPUTS` (batch 1, dynamic A agents and L lanes, L may be 0)
  -> ``agent_emb`` (1, A, D);
- ``cbp_query_head.onnx``: ``agent_emb, agent_xy, agent_heading, agent_speed`` (1, A, ...),
  ``query_xy`` (1, Q, F, 2), ``query_agent`` (1, Q) int64 (-1 marginal), ``predict_index`` (1, N)
  int64, ``predict_valid`` (1, N) -> the refined ``logits`` (1, Q, N, K), ``means`` (1, Q, N, K, F, 2),
  ``log_sigmas`` (1, Q, N, K, F, 2), ``rho`` (1, Q, N, K, F), ego frame.

Both are traced with example sizes that are >= 2 and differ from each other (A=7, L=5, Q=3, N=4)
so that no dimension is frozen. After writing, `verify_export` runs ``onnx.checker`` (full check)
and compares onnxruntime with torch on generated and AV2 scenes at several sizes (one agent, no
lanes, 200 agents, padded rows, 1 and 64 queries), in two ways:

- **graph parity**: each graph against its torch module on the same inputs (the query head fed
  torch's embedding); a mean difference above `MEANS_TOLERANCE_M` fails the export;
- **end to end** (onnxruntime's encoder feeding its query head, as the runtime runs them) against
  the same model in float64: onnxruntime's float32 error may not exceed
  ``max(MEANS_TOLERANCE_M, E2E_ERROR_FACTOR x torch float32's error)``. The absolute 1e-4 m cannot be
  the end-to-end bar: the query head amplifies the encoder's last-bit rounding, and torch's own
  float32 result is 2-6e-4 m from float64 on the AV2 and 200-agent cases of the shipped models.

Any non-finite output fails too (`ExportVerificationError`, naming the case and the difference).
Everything is written into a staging folder beside the destination and moved into it only after
the verification passed, so a failed export leaves an existing models folder as it was.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import warnings
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import onnx
import torch
from torch import Tensor, nn

from cbp_prio.config import FeatureConfig
from cbp_prio.features import ENCODER_INPUTS, build_features, stack_features
from cbp_prio.io_utils import sha256_bytes, write_bytes_atomic, write_json_atomic
from cbp_prio.manifest import (
    CHECKPOINT_FILE,
    ENCODER_FILE,
    ENCODER_OUTPUTS,
    MANIFEST_FILE,
    QUERY_HEAD_FILE,
    QUERY_HEAD_OUTPUTS,
    CheckpointSpec,
    GraphSpec,
    Manifest,
    Verification,
    VerificationCase,
    check_consistency,
    read_manifest,
)
from cbp_prio.model.checkpoint import load_model
from cbp_prio.model.config import ExperimentConfig
from cbp_prio.model.network import CBPModel
from cbp_prio.runtime import MARGINAL
from cbp_prio.scene import Scene
from cbp_prio.sources.synthetic import synthetic_scene
from export.onnx_graph import MAX_DIM, MEANS_TOLERANCE_M, OPSET, ExportVerificationError, export_graph, io_spec

E2E_ERROR_FACTOR: Final = 2.0
"""End to end, onnxruntime's float32 error (vs float64) may be this many times torch float32's."""
EXAMPLE_SIZES: Final = {"A": 7, "L": 5, "Q": 3, "N": 4}
"""Sizes of the example inputs the graphs are traced with (>= 2 and pairwise different)."""


class EncoderGraph(nn.Module):
    """`CBPModel.encode` as a module whose inputs are `ENCODER_INPUTS` and output ``agent_emb``."""

    def __init__(self, model: CBPModel) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        agent_history: Tensor,
        agent_history_valid: Tensor,
        agent_valid: Tensor,
        agent_xy: Tensor,
        agent_heading: Tensor,
        lane_points: Tensor,
        lane_valid: Tensor,
    ) -> Tensor:
        """Run the encoder.

        Args:
            agent_history: (1, A, H, AGENT_FEATURES).
            agent_history_valid: (1, A, H) float mask.
            agent_valid: (1, A) float mask.
            agent_xy: (1, A, 2) current positions, ego frame [m].
            agent_heading: (1, A) current headings [rad].
            lane_points: (1, L, P, LANE_FEATURES), L may be 0.
            lane_valid: (1, L, P) float mask.

        Returns:
            (1, A, D) agent embeddings.
        """
        return self.model.encode(
            agent_history, agent_history_valid, agent_valid, agent_xy, agent_heading, lane_points, lane_valid
        )


class QueryHeadGraph(nn.Module):
    """`CBPModel.query_head` returning only the refined GMM as four tensors."""

    def __init__(self, model: CBPModel) -> None:
        super().__init__()
        self.model = model

    def forward(
        self,
        agent_emb: Tensor,
        agent_xy: Tensor,
        agent_heading: Tensor,
        agent_speed: Tensor,
        query_xy: Tensor,
        query_agent: Tensor,
        predict_index: Tensor,
        predict_valid: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Run the query head.

        Args:
            agent_emb: (1, A, D) from the encoder.
            agent_xy: (1, A, 2) current positions, ego frame [m].
            agent_heading: (1, A) current headings [rad].
            agent_speed: (1, A) current speeds [m/s].
            query_xy: (1, Q, F, 2) query trajectories, ego frame [m].
            query_agent: (1, Q) int64 query agent index, -1 = marginal.
            predict_index: (1, N) int64 agents to predict.
            predict_valid: (1, N) float mask.

        Returns:
            Refined logits (1, Q, N, K), means (1, Q, N, K, F, 2), log_sigmas (1, Q, N, K, F, 2),
            rho (1, Q, N, K, F), ego frame.
        """
        refined, _ = self.model.query_head(
            agent_emb,
            agent_xy,
            agent_heading,
            agent_speed,
            query_xy,
            query_agent,
            predict_index,
            predict_valid,
            with_first=False,
        )
        return refined.logits, refined.means, refined.log_sigmas, refined.rho


# ---------------------------------------------------------------------- example inputs
def _example_encoder_inputs(config: ExperimentConfig) -> dict[str, Tensor]:
    A, L = EXAMPLE_SIZES["A"], EXAMPLE_SIZES["L"]
    feats = build_features(synthetic_scene(A, num_lanes=L, seed=1, config=config.features), config.features)
    arrays = stack_features([feats], num_agents=A, num_lanes=L)
    return {k: torch.from_numpy(arrays[k]) for k in ENCODER_INPUTS}


def _example_query_inputs(config: ExperimentConfig, model: CBPModel) -> dict[str, Tensor]:
    A, Q, N = EXAMPLE_SIZES["A"], EXAMPLE_SIZES["Q"], EXAMPLE_SIZES["N"]
    F = config.features.future_steps
    enc = _example_encoder_inputs(config)
    with torch.no_grad():
        emb = model.encode(*(enc[k] for k in ENCODER_INPUTS))
    rng = np.random.default_rng(2)
    return {
        "agent_emb": emb,
        "agent_xy": enc["agent_xy"],
        "agent_heading": enc["agent_heading"],
        "agent_speed": torch.rand(1, A) * 10.0,
        "query_xy": torch.from_numpy(rng.normal(0.0, 20.0, (1, Q, F, 2)).astype(np.float32)),
        "query_agent": torch.tensor([[0, MARGINAL, 2]], dtype=torch.int64),
        "predict_index": torch.tensor([[1, 3, 4, 6]], dtype=torch.int64),
        "predict_valid": torch.ones(1, N),
    }


def _dims() -> dict[str, Any]:
    Dim = torch.export.Dim
    return {
        "A": Dim("A", min=1, max=MAX_DIM),
        "L": Dim("L", min=0, max=MAX_DIM),
        "Q": Dim("Q", min=1, max=MAX_DIM),
        "N": Dim("N", min=1, max=MAX_DIM),
    }


ENCODER_DYNAMIC: Final = {
    "agent_history": "A",
    "agent_history_valid": "A",
    "agent_valid": "A",
    "agent_xy": "A",
    "agent_heading": "A",
    "lane_points": "L",
    "lane_valid": "L",
}
QUERY_HEAD_DYNAMIC: Final = {
    "agent_emb": "A",
    "agent_xy": "A",
    "agent_heading": "A",
    "agent_speed": "A",
    "query_xy": "Q",
    "query_agent": "Q",
    "predict_index": "N",
    "predict_valid": "N",
}


def _export_one(
    module: nn.Module, inputs: dict[str, Tensor], dynamic: dict[str, str], output_names: Sequence[str]
) -> onnx.ModelProto:
    return export_graph(module, inputs, _dims(), dynamic, output_names)


# ---------------------------------------------------------------------- verification
CaseResult = VerificationCase
"""Max abs differences onnxruntime - torch of one verification case (`cbp_prio.manifest.VerificationCase`)."""


@dataclass(frozen=True)
class _Case:
    name: str
    scene: Scene
    features: FeatureConfig
    queries: str  # "marginal", "ego_modes", "mixed64"
    pad_agents: int = 0
    pad_lanes: int = 0
    pad_predict: int = 0


def _torch_run(module: nn.Module, feeds: dict[str, np.ndarray], float64: bool = False) -> list[np.ndarray]:
    """Run a graph module on numpy feeds (float32 feeds cast to float64 with ``float64``)."""
    cast = (lambda v: v.astype(np.float64) if v.dtype == np.float32 else v) if float64 else (lambda v: v)
    with torch.no_grad():
        out = module(*(torch.from_numpy(cast(v)) for v in feeds.values()))
    outs = out if isinstance(out, tuple) else (out,)
    return [o.numpy() for o in outs]


def _queries(
    kind: str,
    feeds_enc: dict[str, np.ndarray],
    emb_t: np.ndarray,
    qh: nn.Module,
    F: int,
    A: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    if kind == "marginal":
        return np.zeros((1, 1, F, 2), np.float32), np.full((1, 1), MARGINAL, np.int64)
    if kind == "ego_modes":
        feeds = _query_feeds(
            feeds_enc,
            emb_t,
            np.zeros((1, 1, F, 2), np.float32),
            np.full((1, 1), MARGINAL, np.int64),
            np.zeros((1, 1), np.int64),
        )
        _, means, _, _ = _torch_run(qh, feeds)
        modes = means[0, 0, 0]  # (K, F, 2) the ego's marginal modes
        q_xy = np.concatenate([np.zeros((1, F, 2), np.float32), modes])[None]
        q_agent = np.array([[MARGINAL] + [0] * modes.shape[0]], np.int64)
        return q_xy.astype(np.float32), q_agent
    if kind == "mixed64":
        q_agent = rng.integers(-1, A, size=(1, 64)).astype(np.int64)
        start = feeds_enc["agent_xy"][0][np.maximum(q_agent[0], 0)]
        steps = np.arange(1, F + 1)[None, :, None]
        vel = rng.normal(0.0, 6.0, (64, 1, 2))
        q_xy = start[:, None, :] + vel * steps * 0.2
        return q_xy[None].astype(np.float32), q_agent
    raise ValueError(kind)


def _query_feeds(
    enc: dict[str, np.ndarray],
    emb: np.ndarray,
    query_xy: np.ndarray,
    query_agent: np.ndarray,
    predict_index: np.ndarray,
    predict_valid: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    pv = np.ones(predict_index.shape, np.float32) if predict_valid is None else predict_valid
    return {
        "agent_emb": emb,
        "agent_xy": enc["agent_xy"],
        "agent_heading": enc["agent_heading"],
        "agent_speed": enc["agent_speed"],
        "query_xy": query_xy,
        "query_agent": query_agent,
        "predict_index": predict_index,
        "predict_valid": pv,
    }


def default_cases(features: FeatureConfig, av2_dir: Path | None, data_dir: Path | None) -> list[_Case]:
    """The verification cases: generated scenes at several sizes, AV2 and SUMO scenes when available.

    Args:
        features: the model's feature config.
        av2_dir: an AV2 scenario folder (skipped when None or unreadable).
        data_dir: a generated data folder whose first scenes are added (skipped when None/absent).

    Returns:
        The cases.
    """
    wide = dataclasses.replace(features, max_agents=max(features.max_agents, 200))
    cases = [
        _Case(
            "ego_only_no_lanes",
            synthetic_scene(1, num_lanes=0, seed=10, config=features),
            features,
            "marginal",
        ),
        _Case(
            "generated_no_lanes",
            synthetic_scene(6, num_lanes=0, seed=11, config=features),
            features,
            "ego_modes",
        ),
        _Case(
            "generated_padded",
            synthetic_scene(9, num_lanes=3, seed=12, config=features),
            features,
            "ego_modes",
            pad_agents=3,
            pad_lanes=2,
            pad_predict=2,
        ),
        _Case("generated_2_agents_1_query", synthetic_scene(2, seed=13, config=features), features, "marginal"),
        _Case(
            "generated_16_agents_64_queries",
            synthetic_scene(16, seed=14, config=features),
            features,
            "mixed64",
        ),
        _Case(
            "generated_200_agents",
            synthetic_scene(200, num_lanes=12, seed=15, config=wide),
            wide,
            "ego_modes",
        ),
    ]
    if data_dir is not None and (data_dir / "index.json").is_file():
        from itertools import islice

        from cbp_prio.sources.shards import iter_scenes

        for i, scene in enumerate(islice(iter_scenes(data_dir), 2)):
            cases.append(_Case(f"sumo_{i}_ego_modes", scene, features, "ego_modes"))
    if av2_dir is not None:
        try:
            from cbp_prio.sources.av2 import load_scenario

            scene = load_scenario(av2_dir, features)
        except (ImportError, FileNotFoundError) as e:
            warnings.warn(f"AV2 verification skipped: {e}", stacklevel=2)
        else:
            cases.append(_Case("av2_marginal", scene, features, "marginal"))
            cases.append(_Case("av2_ego_modes", scene, features, "ego_modes"))
            cases.append(_Case("av2_64_queries", scene, features, "mixed64"))
    return cases


def verify_export(
    model: CBPModel,
    out_dir: Path,
    cases: Iterable[_Case],
    tolerance_m: float = MEANS_TOLERANCE_M,
) -> list[CaseResult]:
    """Check the written graphs and compare onnxruntime with torch on every case.

    Args:
        model: the torch model the graphs were exported from (eval mode).
        out_dir: folder holding the two graphs.
        cases: verification cases (`default_cases`).
        tolerance_m: largest allowed max abs difference of the means [m].

    Returns:
        One result per case; ``diffs`` holds each output's graph-parity difference (same inputs),
        ``means_end_to_end`` (onnxruntime's encoder and head vs torch's), and the end-to-end float32
        errors against float64, ``means_float32_error_onnxruntime`` / ``means_float32_error_torch`` [m].

    Raises:
        ExportVerificationError: a graph fails ``onnx.checker``, an output is non-finite, the means
            differ by more than ``tolerance_m`` on the same inputs, or onnxruntime's end-to-end error
            exceeds ``max(tolerance_m, E2E_ERROR_FACTOR x torch's)`` (the message names the case).
    """
    import copy

    import onnxruntime as ort

    sessions = {}
    for name in (ENCODER_FILE, QUERY_HEAD_FILE):
        path = out_dir / name
        try:
            onnx.checker.check_model(onnx.load(str(path)), full_check=True)
        except onnx.checker.ValidationError as e:
            raise ExportVerificationError(f"{path}: onnx.checker failed: {e}") from e
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        sessions[name] = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    enc_t, qh_t = EncoderGraph(model).eval(), QueryHeadGraph(model).eval()
    model64 = copy.deepcopy(model).double().eval()
    enc_64, qh_64 = EncoderGraph(model64).eval(), QueryHeadGraph(model64).eval()
    F = model.features.future_steps
    results = []
    for case in cases:
        rng = np.random.default_rng(zlib.crc32(case.name.encode()))
        feats = build_features(case.scene, case.features)
        A_real = feats.num_agents
        arrays = stack_features(
            [feats],
            num_agents=A_real + case.pad_agents,
            num_lanes=feats.lane_points.shape[0] + case.pad_lanes,
        )
        A = A_real + case.pad_agents
        enc_feeds = {k: arrays[k] for k in ENCODER_INPUTS}
        (emb_o,) = sessions[ENCODER_FILE].run(list(ENCODER_OUTPUTS), enc_feeds)
        (emb_t,) = _torch_run(enc_t, enc_feeds)
        q_xy, q_agent = _queries(case.queries, arrays, emb_t, qh_t, F, A_real, rng)
        predict = np.arange(A_real, dtype=np.int64)
        valid = np.ones(A_real, np.float32)
        if case.pad_predict:
            predict = np.concatenate([predict, np.zeros(case.pad_predict, np.int64)])
            valid = np.concatenate([valid, np.zeros(case.pad_predict, np.float32)])
        feeds_t = _query_feeds(arrays, emb_t, q_xy, q_agent, predict[None], valid[None])
        out_o = sessions[QUERY_HEAD_FILE].run(list(QUERY_HEAD_OUTPUTS), feeds_t)
        out_e2e = sessions[QUERY_HEAD_FILE].run(list(QUERY_HEAD_OUTPUTS), dict(feeds_t, agent_emb=emb_o))
        out_t = _torch_run(qh_t, feeds_t)
        (emb_64,) = _torch_run(enc_64, enc_feeds, float64=True)
        out_64 = _torch_run(qh_64, dict(feeds_t, agent_emb=emb_64), float64=True)
        diffs = {"agent_emb": float(np.abs(emb_o - emb_t).max()) if emb_o.size else 0.0}
        for name, o, o_e2e, t in zip(QUERY_HEAD_OUTPUTS, out_o, out_e2e, out_t, strict=True):
            if not (np.isfinite(o).all() and np.isfinite(o_e2e).all()):
                raise ExportVerificationError(f"case {case.name}: onnxruntime output {name} is not finite")
            diffs[name] = float(np.abs(o - t).max())
        if not np.isfinite(emb_o).all():
            raise ExportVerificationError(f"case {case.name}: onnxruntime agent_emb is not finite")
        i_means = QUERY_HEAD_OUTPUTS.index("means")
        means_e2e, means_t, means_64 = out_e2e[i_means], out_t[i_means], out_64[i_means]
        diffs["means_end_to_end"] = float(np.abs(means_e2e - means_t).max())
        diffs["means_float32_error_onnxruntime"] = float(np.abs(means_e2e - means_64).max())
        diffs["means_float32_error_torch"] = float(np.abs(means_t - means_64).max())
        sizes = {
            "A": A,
            "L": int(arrays["lane_valid"].shape[1]),
            "Q": int(q_xy.shape[1]),
            "N": int(predict.size),
        }
        results.append(CaseResult(case.name, sizes, diffs))
        if not diffs["means"] <= tolerance_m:
            raise ExportVerificationError(
                f"case {case.name} {sizes}: max |means onnxruntime - torch| = {diffs['means']:.3g} m "
                f"> {tolerance_m:g} m on the same inputs (all diffs: {diffs})"
            )
        e2e_bar = max(tolerance_m, E2E_ERROR_FACTOR * diffs["means_float32_error_torch"])
        if not diffs["means_float32_error_onnxruntime"] <= e2e_bar:
            raise ExportVerificationError(
                f"case {case.name} {sizes}: end to end, max |means onnxruntime - float64| = "
                f"{diffs['means_float32_error_onnxruntime']:.3g} m > {e2e_bar:.3g} m = max({tolerance_m:g}, "
                f"{E2E_ERROR_FACTOR:g} x torch float32's {diffs['means_float32_error_torch']:.3g} m) "
                f"(all diffs: {diffs})"
            )
    return results


# ---------------------------------------------------------------------- the export
def export_model(
    checkpoint: str | Path,
    out_dir: str | Path,
    eval_json: str | Path | None = None,
    av2_dir: str | Path | None = None,
    data_dir: str | Path | None = None,
    model_version: str | None = None,
    verify: bool = True,
    select_graph: bool = True,
) -> Manifest:
    """Export a checkpoint to a models folder and verify it.

    Args:
        checkpoint: ``model.pt`` (or a folder holding it).
        out_dir: destination folder (created); the checkpoint is copied there. Its files are replaced
            only once everything is written and verified.
        eval_json: optional output of ``cbp-prio evaluate`` stored as the manifest's ``evaluation``.
        av2_dir: AV2 scenario folder for the verification (None: skip that case).
        data_dir: generated data folder whose first scenes join the verification (None: skip).
        model_version: the manifest's model version (default: ``meta.model_version`` of the
            checkpoint, else ``cbp-<first 12 hex of the checkpoint's sha256>``).
        verify: run `verify_export` (the manifest is only written when it passes).
        select_graph: also export the fused select graph (`export.select_graph`, ``graphs.select``),
            verified against the two graphs when ``verify``.

    Returns:
        The manifest written (format `cbp_prio.manifest.MODEL_FORMAT_VERSION`).

    Raises:
        ExportVerificationError: verification failed (``out_dir`` is left as it was).
        ModelFileError: the checkpoint does not match the manifest beside it, or the exported model
            disagrees with the runtime's constants (`cbp_prio.manifest.check_consistency`).
    """
    import os
    import shutil

    ckpt = Path(checkpoint)
    if ckpt.is_dir():
        ckpt = ckpt / CHECKPOINT_FILE
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.export-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        _export_into(ckpt, stage, eval_json, av2_dir, data_dir, model_version, verify, select_graph)
        out.mkdir(exist_ok=True)
        # graphs and checkpoint first, the manifest that names them last (each move atomic)
        for path in sorted(stage.iterdir(), key=lambda f: f.name == MANIFEST_FILE):
            os.replace(path, out / path.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return read_manifest(out)


def _export_into(
    ckpt: Path,
    out: Path,
    eval_json: str | Path | None,
    av2_dir: str | Path | None,
    data_dir: str | Path | None,
    model_version: str | None,
    verify: bool,
    select_graph: bool,
) -> Manifest:
    """`export_model`'s work, written into the (staging) folder ``out``."""
    import json

    ckpt_bytes = ckpt.read_bytes()
    ckpt_sha = sha256_bytes(ckpt_bytes)
    model, config, meta = load_model(ckpt)
    model.eval()

    enc_proto = _export_one(
        EncoderGraph(model).eval(), _example_encoder_inputs(config), ENCODER_DYNAMIC, ENCODER_OUTPUTS
    )
    qh_proto = _export_one(
        QueryHeadGraph(model).eval(),
        _example_query_inputs(config, model),
        QUERY_HEAD_DYNAMIC,
        QUERY_HEAD_OUTPUTS,
    )
    graphs: dict[str, GraphSpec] = {}
    for key, file, proto in (("encoder", ENCODER_FILE, enc_proto), ("query_head", QUERY_HEAD_FILE, qh_proto)):
        data = proto.SerializeToString()
        write_bytes_atomic(out / file, data)
        inputs, outputs = io_spec(proto)
        graphs[key] = GraphSpec(file, sha256_bytes(data), len(data), inputs, outputs)
    write_bytes_atomic(out / CHECKPOINT_FILE, ckpt_bytes)

    results: list[CaseResult] = []
    if verify:
        cases = default_cases(config.features, Path(av2_dir) if av2_dir else None, Path(data_dir) if data_dir else None)
        results = verify_export(model, out, cases)

    evaluation = None
    if eval_json is not None:
        evaluation = json.loads(Path(eval_json).read_text())
    elif isinstance(meta.get("evaluation"), dict):
        evaluation = meta["evaluation"]
    manifest = Manifest(
        model_version=model_version or str(meta.get("model_version") or f"cbp-{ckpt_sha[:12]}"),
        created_utc=dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        opset=OPSET,
        encoder=graphs["encoder"],
        query_head=graphs["query_head"],
        feature_config=config.features,
        num_modes=config.model.num_modes,
        hidden=config.model.hidden,
        model_config=config.to_dict()["model"],
        training=meta,
        evaluation=evaluation,
        checkpoint=CheckpointSpec(CHECKPOINT_FILE, ckpt_sha),
        verification=Verification(MEANS_TOLERANCE_M, tuple(results)),
        exporter={"torch": torch.__version__, "onnx": onnx.__version__, "dynamo": True},
    )
    check_consistency(manifest, str(out / MANIFEST_FILE))
    write_json_atomic(out / MANIFEST_FILE, manifest.to_dict())
    if select_graph:
        from export.select_graph import add_to_models_dir

        add_to_models_dir(out, data_dir, model=model, verify=verify)
        manifest = read_manifest(out)
    return manifest
