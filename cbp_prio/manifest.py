"""The typed, versioned ``manifest.json`` of a models folder: written by ``export/``, read by the runtime.

A models folder holds two ONNX graphs and this manifest::

    cbp_encoder.onnx      scene tensors -> per-agent embeddings (dynamic A agents, L lanes)
    cbp_query_head.onnx   embeddings + Q queries + N agents to predict -> GMM parameters
    manifest.json         `Manifest` (format `MODEL_FORMAT_VERSION`)

`Manifest.from_dict` parses the JSON with a type check per field (a wrong or missing field raises
`ModelFileError` naming it: ``manifest.json: feature_config.dt_s ...``); `Manifest.to_dict` writes it
back unchanged. Format 1 (feature constants repeated at the top level, ``batch_size``) is upgraded
on read by `upgrade_v1`, which refuses a v1 file whose repeated constants disagree.

`check_consistency` compares the manifest with the runtime's constants (`cbp_prio.config`: dt,
history and future steps, top modes, and every other `FeatureConfig` field: `RUNTIME_FEATURES`)
and with the input/output names and shapes the runtime feeds (`expected_io`); `check_session_io`
compares a loaded graph's own metadata with the manifest; `graph_path` keeps graph files inside the
models folder once symlinks are resolved. `cbp_prio.runtime.Predictor.load` runs all
of them before the first inference.

Shapes: A agents, L lanes, Q queries, N predicted agents, H history steps, F future steps,
P lane points, K modes, D embedding width.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Protocol

from cbp_prio.config import DT_S, FUTURE_STEPS, HISTORY_STEPS, TOP_MODES, FeatureConfig
from cbp_prio.errors import ModelFileError
from cbp_prio.features import AGENT_FEATURES, ENCODER_INPUTS, LANE_FEATURES
from cbp_prio.io_utils import resolve_inside

MODEL_FORMAT_VERSION: Final = 2
"""Version of the models-folder layout this package writes and reads (1 is upgraded on read)."""
MANIFEST_FILE: Final = "manifest.json"
ENCODER_FILE: Final = "cbp_encoder.onnx"
QUERY_HEAD_FILE: Final = "cbp_query_head.onnx"
CHECKPOINT_FILE: Final = "model.pt"
ENCODER_OUTPUTS: Final = ("agent_emb",)
QUERY_HEAD_INPUTS: Final = (
    "agent_emb",
    "agent_xy",
    "agent_heading",
    "agent_speed",
    "query_xy",
    "query_agent",
    "predict_index",
    "predict_valid",
)
QUERY_HEAD_OUTPUTS: Final = ("logits", "means", "log_sigmas", "rho")
GRAPH_KEYS: Final = ("encoder", "query_head")
"""Keys of ``manifest["graphs"]``."""
DYNAMIC_AXES: Final = {
    "A": "agents (ego first, >= 1)",
    "L": "lane pieces (>= 0)",
    "Q": "queries (>= 1)",
    "N": "predicted agents (>= 1)",
}
"""The graphs' dynamic axes (batch is always 1)."""
_DT_TOLERANCE_S: Final = 1e-9
RUNTIME_FEATURES: Final = FeatureConfig()
"""The features the runtime computes. A manifest's ``feature_config`` must equal it in every field (the
scales and lane settings the network was trained on cannot be changed by editing the manifest), except
``max_agents``: the deployment's agent cap, which a model folder may set lower (a smaller cap is cheaper;
the agents beyond it are reported as dropped), never higher."""

Dim = int | str
"""A tensor dimension: a fixed size or the name of a dynamic axis."""


class _NodeArg(Protocol):
    """What `check_session_io` reads of onnxruntime's ``NodeArg``."""

    @property
    def name(self) -> str: ...

    @property
    def shape(self) -> Sequence[Any]: ...

    @property
    def type(self) -> str: ...


class GraphMetadata(Protocol):
    """What `check_session_io` reads of an onnxruntime ``InferenceSession``."""

    def get_inputs(self) -> Sequence[_NodeArg]:
        """Graph inputs, in order."""
        ...

    def get_outputs(self) -> Sequence[_NodeArg]:
        """Graph outputs, in order."""
        ...


# ---------------------------------------------------------------------- typed fields
class _Reader:
    """Typed reads of one JSON object; every error names the field path (``graphs.encoder.sha256``)."""

    def __init__(self, obj: Any, path: str, where: str) -> None:
        if not isinstance(obj, dict):
            raise ModelFileError(f"{where}: {path or 'manifest'} must be a JSON object, got {type(obj).__name__}")
        self.obj: dict[str, Any] = obj
        self.path = path
        self.where = where

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str, problem: str) -> ModelFileError:
        """An error naming ``key``.

        Args:
            key: the field.
            problem: what is wrong with it.

        Returns:
            The error (to raise).
        """
        return ModelFileError(f"{self.where}: {self._name(key)} {problem}")

    def raw(self, key: str) -> Any:
        """The value of a required field.

        Args:
            key: the field.

        Returns:
            Its JSON value.
        """
        if key not in self.obj:
            raise self.fail(key, "is missing")
        return self.obj[key]

    def integer(self, key: str, minimum: int = 0) -> int:
        """A required int >= ``minimum``.

        Args:
            key: the field.
            minimum: smallest allowed value.

        Returns:
            The int.
        """
        v = self.raw(key)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, f"must be an integer, got {v!r}")
        if v < minimum:
            raise self.fail(key, f"must be >= {minimum}, got {v}")
        return v

    def number(self, key: str) -> float:
        """A required finite number.

        Args:
            key: the field.

        Returns:
            The float.
        """
        v = self.raw(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.fail(key, f"must be a finite number, got {v!r}")
        return float(v)

    def string(self, key: str) -> str:
        """A required non-empty string.

        Args:
            key: the field.

        Returns:
            The string.
        """
        v = self.raw(key)
        if not isinstance(v, str) or not v:
            raise self.fail(key, f"must be a non-empty string, got {v!r}")
        return v

    def child(self, key: str) -> _Reader:
        """A required nested object.

        Args:
            key: the field.

        Returns:
            A reader of it.
        """
        return _Reader(self.raw(key), self._name(key), self.where)

    def mapping(self, key: str, optional: bool = False) -> dict[str, Any] | None:
        """A free-form nested object (training summary, evaluation figures), copied.

        Args:
            key: the field.
            optional: None (or absent) is allowed.

        Returns:
            A deep copy, or None.
        """
        v = self.obj.get(key) if optional else self.raw(key)
        if v is None and optional:
            return None
        if not isinstance(v, dict):
            raise self.fail(key, f"must be a JSON object, got {type(v).__name__}")
        return dict(json.loads(json.dumps(v)))

    def items(self, key: str) -> list[_Reader]:
        """A required list of objects.

        Args:
            key: the field.

        Returns:
            A reader per element.
        """
        v = self.raw(key)
        if not isinstance(v, list):
            raise self.fail(key, f"must be a list, got {type(v).__name__}")
        return [_Reader(e, f"{self._name(key)}[{i}]", self.where) for i, e in enumerate(v)]


@dataclass(frozen=True)
class TensorSpec:
    """Name, shape and dtype of one graph input or output.

    Attributes:
        name: the tensor's name in the graph.
        shape: fixed sizes and dynamic axis names, e.g. ``(1, "A", 6, 13)``.
        dtype: numpy dtype name (``"float32"``, ``"int64"``).
    """

    name: str
    shape: tuple[Dim, ...]
    dtype: str

    @staticmethod
    def parse(r: _Reader) -> TensorSpec:
        """Parse ``{"name", "shape", "dtype"}``.

        Args:
            r: reader of the object.

        Returns:
            The spec.
        """
        shape = r.raw("shape")
        if not isinstance(shape, list) or not all(
            (isinstance(d, int) and not isinstance(d, bool) and d >= 0) or (isinstance(d, str) and d) for d in shape
        ):
            raise r.fail("shape", f"must be a list of sizes >= 0 or axis names, got {shape!r}")
        return TensorSpec(r.string("name"), tuple(shape), r.string("dtype"))

    def to_dict(self) -> dict[str, Any]:
        """JSON form.

        Returns:
            ``{"name", "shape", "dtype"}``.
        """
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}


@dataclass(frozen=True)
class GraphSpec:
    """One graph file of a models folder.

    Attributes:
        file: file name inside the models folder (no folders, no ``..``).
        sha256: hex sha256 of the file's bytes.
        bytes: file size.
        inputs: the graph's inputs, in order.
        outputs: the graph's outputs, in order.
    """

    file: str
    sha256: str
    bytes: int
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @staticmethod
    def parse(r: _Reader) -> GraphSpec:
        """Parse a ``graphs.<key>`` object.

        Args:
            r: reader of the object.

        Returns:
            The spec.
        """
        sha = r.string("sha256")
        if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
            raise r.fail("sha256", f"must be 64 lowercase hex digits, got {sha!r}")
        return GraphSpec(
            file=r.string("file"),
            sha256=sha,
            bytes=r.integer("bytes"),
            inputs=tuple(TensorSpec.parse(e) for e in r.items("inputs")),
            outputs=tuple(TensorSpec.parse(e) for e in r.items("outputs")),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON form.

        Returns:
            The ``graphs.<key>`` object.
        """
        return {
            "file": self.file,
            "sha256": self.sha256,
            "bytes": self.bytes,
            "inputs": [t.to_dict() for t in self.inputs],
            "outputs": [t.to_dict() for t in self.outputs],
        }


@dataclass(frozen=True)
class CheckpointSpec:
    """The torch checkpoint the graphs were exported from (kept beside them in the source tree, not installed).

    Attributes:
        file: file name inside the models folder.
        sha256: hex sha256 of its bytes (checked by `cbp_prio.model.checkpoint.load_model`).
    """

    file: str
    sha256: str


@dataclass(frozen=True)
class VerificationCase:
    """Max abs differences onnxruntime - torch of one export verification case.

    Attributes:
        name: the case.
        sizes: A, L, Q, N of the case.
        diffs: output name -> max abs difference.
    """

    name: str
    sizes: Mapping[str, int]
    diffs: Mapping[str, float]


@dataclass(frozen=True)
class Verification:
    """The export's onnxruntime-vs-torch check.

    Attributes:
        means_tolerance_m: largest allowed max abs difference of the means [m].
        cases: one entry per case (empty when the export skipped verification).
    """

    means_tolerance_m: float
    cases: tuple[VerificationCase, ...] = ()


@dataclass(frozen=True)
class Manifest:
    """A models folder's ``manifest.json`` (format `MODEL_FORMAT_VERSION`).

    Attributes:
        model_version: identifies the weights (``cbp-<12 hex of the checkpoint sha256>`` by default).
        created_utc: export time, ISO 8601.
        opset: ONNX opset of both graphs.
        encoder: the encoder graph.
        query_head: the query-head graph.
        feature_config: the features the model was trained on.
        num_modes: K, mixture modes per prediction.
        hidden: D, embedding width.
        model_config: the network's hyper-parameters (training side; informational).
        training: training run summary (steps, data summary, ...; informational).
        evaluation: evaluation figures of the model (``cbp-prio evaluate`` output), or None.
        checkpoint: the source checkpoint, or None.
        verification: the export's parity check.
        exporter: tool versions used by the export.
        extra_graphs: other ``graphs.<key>`` entries (optional graphs such as a fused select graph),
            kept verbatim as JSON; the runtime's two graphs are ``encoder`` and ``query_head``.
        format_version: always `MODEL_FORMAT_VERSION` once parsed.
    """

    model_version: str
    created_utc: str
    opset: int
    encoder: GraphSpec
    query_head: GraphSpec
    feature_config: FeatureConfig
    num_modes: int
    hidden: int
    model_config: Mapping[str, Any] = field(default_factory=dict)
    training: Mapping[str, Any] = field(default_factory=dict)
    evaluation: Mapping[str, Any] | None = None
    checkpoint: CheckpointSpec | None = None
    verification: Verification = Verification(0.0)
    exporter: Mapping[str, Any] = field(default_factory=dict)
    extra_graphs: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    format_version: int = MODEL_FORMAT_VERSION

    def graphs(self) -> dict[str, GraphSpec]:
        """The two graphs by key.

        Returns:
            ``{"encoder": ..., "query_head": ...}``.
        """
        return {"encoder": self.encoder, "query_head": self.query_head}

    @staticmethod
    def from_dict(obj: Any, where: str = MANIFEST_FILE) -> Manifest:
        """Parse a manifest (format 2, or 1 via `upgrade_v1`).

        Args:
            obj: the decoded JSON.
            where: the file, for messages.

        Returns:
            The manifest.

        Raises:
            ModelFileError: unknown format version, or a field missing or of the wrong type (named).
        """
        r = _Reader(obj, "", where)
        version = r.obj.get("format_version")
        if version == 1:
            r = _Reader(upgrade_v1(r.obj, where), "", where)
        elif version != MODEL_FORMAT_VERSION:
            raise ModelFileError(
                f"{where}: format_version {version!r}, this runtime reads {MODEL_FORMAT_VERSION} (and 1) "
                "(re-export the model with this version of cbp-prio)"
            )
        graphs = r.child("graphs")
        fc = r.child("feature_config")
        known = {f.name for f in dataclasses.fields(FeatureConfig)}
        unknown = sorted(set(fc.obj) - known)
        if unknown:
            raise fc.fail(unknown[0], "is not a FeatureConfig field")
        feature_config = FeatureConfig(
            history_steps=fc.integer("history_steps", 1),
            future_steps=fc.integer("future_steps", 1),
            dt_s=fc.number("dt_s"),
            max_agents=fc.integer("max_agents", 1),
            max_lanes=fc.integer("max_lanes", 0),
            lane_points=fc.integer("lane_points", 2),
            lane_radius_m=fc.number("lane_radius_m"),
            lane_segment_m=fc.number("lane_segment_m"),
            position_scale_m=fc.number("position_scale_m"),
            velocity_scale_mps=fc.number("velocity_scale_mps"),
        )
        ckpt_raw = r.obj.get("checkpoint")
        checkpoint = None
        if ckpt_raw is not None:
            c = r.child("checkpoint")
            checkpoint = CheckpointSpec(c.string("file"), c.string("sha256"))
        ver = r.child("verification")
        cases = tuple(
            VerificationCase(
                e.string("name"),
                {k: int(v) for k, v in (e.mapping("sizes") or {}).items()},
                {k: float(v) for k, v in (e.mapping("diffs") or {}).items()},
            )
            for e in ver.items("cases")
        )
        return Manifest(
            model_version=r.string("model_version"),
            created_utc=r.string("created_utc"),
            opset=r.integer("opset", 1),
            encoder=GraphSpec.parse(graphs.child("encoder")),
            query_head=GraphSpec.parse(graphs.child("query_head")),
            feature_config=feature_config,
            num_modes=r.integer("num_modes", 1),
            hidden=r.integer("hidden", 1),
            model_config=r.mapping("model_config") or {},
            training=r.mapping("training") or {},
            evaluation=r.mapping("evaluation", optional=True),
            checkpoint=checkpoint,
            verification=Verification(ver.number("means_tolerance_m"), cases),
            exporter=r.mapping("exporter") or {},
            extra_graphs={k: graphs.mapping(k) or {} for k in graphs.obj if k not in GRAPH_KEYS},
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON form (the layout of format `MODEL_FORMAT_VERSION`).

        Returns:
            The manifest as plain JSON types.
        """
        return {
            "format_version": self.format_version,
            "model_version": self.model_version,
            "created_utc": self.created_utc,
            "opset": self.opset,
            "graphs": {
                **{k: g.to_dict() for k, g in self.graphs().items()},
                **{k: dict(v) for k, v in self.extra_graphs.items()},
            },
            "dynamic_axes": dict(DYNAMIC_AXES),
            "feature_config": dataclasses.asdict(self.feature_config),
            "num_modes": self.num_modes,
            "hidden": self.hidden,
            "model_config": dict(self.model_config),
            "training": dict(self.training),
            "evaluation": None if self.evaluation is None else dict(self.evaluation),
            "checkpoint": None if self.checkpoint is None else dataclasses.asdict(self.checkpoint),
            "verification": {
                "means_tolerance_m": self.verification.means_tolerance_m,
                "cases": [
                    {"name": c.name, "sizes": dict(c.sizes), "diffs": dict(c.diffs)} for c in self.verification.cases
                ],
            },
            "exporter": dict(self.exporter),
        }


def upgrade_v1(obj: Mapping[str, Any], where: str = MANIFEST_FILE) -> dict[str, Any]:
    """A format-1 manifest in the format-2 layout.

    Format 1 repeated ``future_steps``, ``history_steps`` and ``dt_s`` at the top level beside
    ``feature_config`` and had a constant ``batch_size`` (1); format 2 keeps ``feature_config`` only.

    Args:
        obj: the decoded format-1 JSON.
        where: the file, for messages.

    Returns:
        The format-2 dict (not yet type-checked: `Manifest.from_dict` does that).

    Raises:
        ModelFileError: a repeated constant disagrees with ``feature_config`` or ``batch_size`` != 1.
    """
    out = dict(obj)
    fc = out.get("feature_config")
    if not isinstance(fc, dict):
        raise ModelFileError(f"{where}: feature_config must be a JSON object")
    for key in ("future_steps", "history_steps", "dt_s"):
        if key in out:
            top = out.pop(key)
            if top != fc.get(key):
                raise ModelFileError(
                    f"{where}: {key} = {top!r} disagrees with feature_config.{key} = {fc.get(key)!r} "
                    "(format 1 repeats it; the two must match)"
                )
    batch = out.pop("batch_size", 1)
    if batch != 1:
        raise ModelFileError(f"{where}: batch_size = {batch!r}, the graphs are exported with batch 1")
    out["format_version"] = MODEL_FORMAT_VERSION
    return out


def read_manifest(models_dir: str | Path) -> Manifest:
    """Read and parse ``<models_dir>/manifest.json`` (no graph is opened).

    Args:
        models_dir: the models folder.

    Returns:
        The manifest.

    Raises:
        ModelFileError: missing, not JSON, or malformed (the message names the file and field).
    """
    root = Path(models_dir)
    path = root / MANIFEST_FILE
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as e:
        raise ModelFileError(
            f"{path}: missing (export a model with `python -m export --checkpoint <model.pt> --out {root}`)"
        ) from e
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelFileError(f"{path}: not a readable JSON file ({e})") from e
    return Manifest.from_dict(obj, where=str(path))


# ---------------------------------------------------------------------- consistency checks
def expected_io(
    feature_config: FeatureConfig, num_modes: int, hidden: int
) -> dict[str, tuple[dict[str, tuple[tuple[Dim, ...], str]], dict[str, tuple[tuple[Dim, ...], str]]]]:
    """The inputs and outputs the runtime feeds and reads, per graph, with their shapes.

    Args:
        feature_config: the model's features (H, F, P).
        num_modes: K.
        hidden: D.

    Returns:
        graph key -> (inputs, outputs), each name -> (shape, dtype); axis names A, L, Q, N are dynamic.
    """
    H, F, P = feature_config.history_steps, feature_config.future_steps, feature_config.lane_points
    K, D = num_modes, hidden
    f32, i64 = "float32", "int64"
    encoder_in = {
        "agent_history": ((1, "A", H, AGENT_FEATURES), f32),
        "agent_history_valid": ((1, "A", H), f32),
        "agent_valid": ((1, "A"), f32),
        "agent_xy": ((1, "A", 2), f32),
        "agent_heading": ((1, "A"), f32),
        "lane_points": ((1, "L", P, LANE_FEATURES), f32),
        "lane_valid": ((1, "L", P), f32),
    }
    assert tuple(encoder_in) == tuple(ENCODER_INPUTS), "features.ENCODER_INPUTS changed: update expected_io"
    query_in: dict[str, tuple[tuple[Dim, ...], str]] = {
        "agent_emb": ((1, "A", D), f32),
        "agent_xy": ((1, "A", 2), f32),
        "agent_heading": ((1, "A"), f32),
        "agent_speed": ((1, "A"), f32),
        "query_xy": ((1, "Q", F, 2), f32),
        "query_agent": ((1, "Q"), i64),
        "predict_index": ((1, "N"), i64),
        "predict_valid": ((1, "N"), f32),
    }
    query_out: dict[str, tuple[tuple[Dim, ...], str]] = {
        "logits": ((1, "Q", "N", K), f32),
        "means": ((1, "Q", "N", K, F, 2), f32),
        "log_sigmas": ((1, "Q", "N", K, F, 2), f32),
        "rho": ((1, "Q", "N", K, F), f32),
    }
    return {
        "encoder": (encoder_in, {"agent_emb": ((1, "A", D), f32)}),
        "query_head": (query_in, query_out),
    }


# Which manifest field sets each fixed dimension, for messages: (tensor name, axis) -> field.
_DIM_FIELDS: Final = {
    ("agent_history", 2): "feature_config.history_steps",
    ("agent_history_valid", 2): "feature_config.history_steps",
    ("lane_points", 2): "feature_config.lane_points",
    ("lane_valid", 2): "feature_config.lane_points",
    ("query_xy", 2): "feature_config.future_steps",
    ("means", 4): "feature_config.future_steps",
    ("log_sigmas", 4): "feature_config.future_steps",
    ("rho", 4): "feature_config.future_steps",
    ("logits", 3): "num_modes",
    ("means", 3): "num_modes",
    ("log_sigmas", 3): "num_modes",
    ("rho", 3): "num_modes",
    ("agent_emb", 2): "hidden",
}


def _dims_agree(have: Sequence[Any], want: Sequence[Dim]) -> int | None:
    """Index of the first disagreeing axis (-1: rank differs), None when they agree.

    A fixed wanted size must be equal; a dynamic wanted axis must be dynamic (a name or unknown).
    """
    if len(have) != len(want):
        return -1
    for i, (h, w) in enumerate(zip(have, want, strict=True)):
        if isinstance(w, int):
            if h != w:
                return i
        elif isinstance(h, int):
            return i
    return None


def check_consistency(manifest: Manifest, where: str = MANIFEST_FILE) -> None:
    """Check a manifest against the runtime's constants and the tensors it feeds each graph.

    The runtime works at `cbp_prio.config.DT_S` with `HISTORY_STEPS` history states, predicts
    `FUTURE_STEPS` steps and uses the `TOP_MODES` most likely modes; the graphs' declared inputs and
    outputs must be exactly `expected_io` of the manifest's feature config, K and D.

    Args:
        manifest: the parsed manifest.
        where: the file, for messages.

    Raises:
        ModelFileError: the first disagreement, naming the manifest field.
    """
    fc = manifest.feature_config
    if abs(fc.dt_s - DT_S) > _DT_TOLERANCE_S:
        raise ModelFileError(f"{where}: feature_config.dt_s = {fc.dt_s:g} s, the runtime works at {DT_S:g} s")
    if fc.history_steps != HISTORY_STEPS:
        raise ModelFileError(
            f"{where}: feature_config.history_steps = {fc.history_steps}, the runtime feeds {HISTORY_STEPS}"
        )
    if fc.future_steps != FUTURE_STEPS:
        raise ModelFileError(
            f"{where}: feature_config.future_steps = {fc.future_steps}, the runtime predicts {FUTURE_STEPS}"
        )
    for f in dataclasses.fields(FeatureConfig):
        have, want = getattr(fc, f.name), getattr(RUNTIME_FEATURES, f.name)
        if f.name in ("dt_s", "history_steps", "future_steps", "lane_points"):
            continue  # checked above, or by the graphs' shapes below
        if f.name == "max_agents" and have > want:
            raise ModelFileError(f"{where}: feature_config.max_agents = {have}, above the runtime's cap {want}")
        if f.name != "max_agents" and have != want:
            raise ModelFileError(
                f"{where}: feature_config.{f.name} = {have!r}, the runtime computes features with {want!r} "
                "(the value the network was trained with; a manifest cannot change it)"
            )
    if manifest.num_modes < TOP_MODES:
        raise ModelFileError(
            f"{where}: num_modes = {manifest.num_modes}, the runtime needs at least its {TOP_MODES} top modes"
        )
    expected = expected_io(fc, manifest.num_modes, manifest.hidden)
    for key, spec in manifest.graphs().items():
        want_in, want_out = expected[key]
        for kind, specs, want in (("inputs", spec.inputs, want_in), ("outputs", spec.outputs, want_out)):
            names = tuple(t.name for t in specs)
            if set(names) != set(want) or len(names) != len(want):
                raise ModelFileError(
                    f"{where}: graphs.{key}.{kind} names {names} differ from the runtime's {tuple(want)}"
                )
            for t in specs:
                shape, dtype = want[t.name]
                bad = _dims_agree(t.shape, shape)
                if bad is not None:
                    fld = _DIM_FIELDS.get((t.name, bad))
                    because = f" (set by {fld})" if fld else ""
                    raise ModelFileError(
                        f"{where}: graphs.{key}.{kind} {t.name} has shape {list(t.shape)}, the manifest's "
                        f"feature_config/num_modes/hidden give {list(shape)}{because}"
                    )
                if t.dtype != dtype:
                    raise ModelFileError(f"{where}: graphs.{key}.{kind} {t.name} dtype {t.dtype}, expected {dtype}")


_ORT_TYPES: Final = {"tensor(float)": "float32", "tensor(int64)": "int64", "tensor(double)": "float64"}


def check_session_io(key: str, spec: GraphSpec, session: GraphMetadata, path: Path, where: str) -> None:
    """Check a loaded graph's own input/output metadata against the manifest's (already consistent) spec.

    Args:
        key: ``"encoder"`` or ``"query_head"``.
        spec: the manifest's entry for that graph.
        session: the onnxruntime session of the file.
        path: the graph file, for messages.
        where: the manifest file, for messages.

    Raises:
        ModelFileError: a name, rank, fixed size or dtype differs (names the graph and the manifest field).
    """
    for kind, declared, actual in (
        ("inputs", spec.inputs, session.get_inputs()),
        ("outputs", spec.outputs, session.get_outputs()),
    ):
        names = tuple(a.name for a in actual)
        if set(names) != {t.name for t in declared}:
            raise ModelFileError(
                f"{path}: graph {kind} {names} differ from {where} graphs.{key}.{kind} "
                f"{tuple(t.name for t in declared)}"
            )
        by_name = {a.name: a for a in actual}
        for t in declared:
            a = by_name[t.name]
            bad = _dims_agree(list(a.shape), t.shape)
            if bad is not None:
                fld = _DIM_FIELDS.get((t.name, bad))
                because = f"; check {fld}" if fld else ""
                raise ModelFileError(
                    f"{path}: {t.name} has shape {list(a.shape)} in the graph but {list(t.shape)} in {where} "
                    f"graphs.{key}.{kind}{because}"
                )
            dtype = _ORT_TYPES.get(a.type, a.type)
            if dtype != t.dtype:
                raise ModelFileError(f"{path}: {t.name} is {dtype} in the graph, {t.dtype} in {where}")


def graph_path(root: Path, key: str, spec: GraphSpec, where: str) -> Path:
    """The path of a graph file, which must be a plain file name inside the models folder.

    Args:
        root: the models folder.
        key: the graph's key, for messages.
        spec: its manifest entry.
        where: the manifest file, for messages.

    Returns:
        ``root / spec.file``.

    Raises:
        ModelFileError: the name has a folder part, is absolute or leaves the folder (``../x.onnx``, or a
            symlink to a file elsewhere).
    """
    name = spec.file
    if resolve_inside(root, name) is None:
        raise ModelFileError(
            f"{where}: graphs.{key}.file = {name!r} must be a file name inside the models folder {root}"
        )
    return root / name


def add_json_part(models_dir: str | os.PathLike[str], key: str, file_name: str, obj: Mapping[str, Any]) -> Path:
    """Write a JSON part of a models folder (a combiner, a fast scorer) and list it as ``graphs.<key>``.

    The old entry is unlisted before its file is replaced, and the new one listed (with its sha256)
    only once the file is complete, so a crash never leaves a listed file with the wrong hash.

    Args:
        models_dir: the models folder.
        key: its key under ``graphs``.
        file_name: a plain file name inside the folder.
        obj: the JSON object.

    Returns:
        The file written.
    """
    import json

    from cbp_prio.io_utils import sha256_bytes, write_bytes_atomic, write_json_atomic

    root = Path(models_dir)
    manifest_path = root / MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text())
    if manifest["graphs"].pop(key, None) is not None:
        write_json_atomic(manifest_path, manifest)
    data = (json.dumps(obj, indent=1) + "\n").encode()
    path = write_bytes_atomic(root / file_name, data)
    manifest["graphs"][key] = {"file": file_name, "sha256": sha256_bytes(data), "bytes": len(data)}
    write_json_atomic(manifest_path, manifest)
    return path
