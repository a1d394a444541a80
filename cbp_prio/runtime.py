"""The deployment runtime: the two exported ONNX graphs behind one `Predictor` (numpy + onnxruntime only).

This module never imports torch (not even indirectly: nothing from ``cbp_prio.model``). It loads a
models folder written by ``python -m export``::

    models/
      cbp_encoder.onnx      scene tensors -> per-agent embeddings, run once per scene
      cbp_query_head.onnx   embeddings + Q queries + which agents to predict -> GMM parameters
      manifest.json         format version, model version, names/shapes, feature config, sha256s

`Predictor.load` refuses a folder whose manifest format version is unknown or whose graph bytes do
not hash to the manifest's sha256 (the error names the file), then creates both onnxruntime
sessions once (thread counts configurable) and warms them up. Sessions are immutable after that:
one `Predictor` may be used from several threads at once.

`Predictor.encode` builds the features of a scene with the package's single feature code path
(`cbp_prio.features.build_features` + `stack_features`) and runs the encoder; `Predictor.predict`
runs the query head batched over queries and returns world-frame `TrajectoryGMM`s.

Shapes: A agents kept (ego first), L lanes, Q queries, N predicted agents, K modes, F future steps,
D embedding width.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Protocol

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayFloat32, NDArrayInt
from cbp_prio.config import FeatureConfig
from cbp_prio.features import ENCODER_INPUTS, EgoFrame, SceneFeatures, build_features, stack_features
from cbp_prio.gmm import RHO_LIMIT, TrajectoryGMM
from cbp_prio.scene import Scene, SceneError

MODEL_FORMAT_VERSION: Final = 1
"""Version of the models-folder layout (manifest keys, graph inputs/outputs) this runtime reads."""
MANIFEST_FILE: Final = "manifest.json"
ENCODER_FILE: Final = "cbp_encoder.onnx"
QUERY_HEAD_FILE: Final = "cbp_query_head.onnx"
CHECKPOINT_FILE: Final = "model.pt"
MODELS_ENV_VAR: Final = "CBP_PRIO_MODELS"
"""Environment variable overriding the folder `Predictor.default` loads."""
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
MARGINAL: Final = -1
"""Query agent id (and index) of a marginal query: no conditioning."""


class ModelFileError(RuntimeError):
    """A models folder is missing, corrupt or does not match its manifest; the message names the file."""


class GraphSession(Protocol):
    """What the runtime needs of a graph: onnxruntime's ``InferenceSession.run`` signature."""

    def run(self, output_names: Sequence[str] | None, input_feed: Mapping[str, Any]) -> Sequence[Any]:
        """Run the graph.

        Args:
            output_names: outputs wanted (None: all, in graph order).
            input_feed: input name -> array.

        Returns:
            The output arrays, in ``output_names`` order.
        """
        ...


def default_models_dir() -> Path:
    """The folder `Predictor.default` loads: ``$CBP_PRIO_MODELS`` or ``<repo root>/models``.

    Returns:
        The folder path (not checked).
    """
    env = os.environ.get(MODELS_ENV_VAR)
    if env:
        return Path(env)
    import cbp_prio

    return Path(cbp_prio.__file__).resolve().parents[1] / "models"


def file_sha256(data: bytes) -> str:
    """Hex sha256 of some bytes (the manifest's graph hashes).

    Args:
        data: the bytes.

    Returns:
        64 hex digits.
    """
    return hashlib.sha256(data).hexdigest()


@dataclass(frozen=True, eq=False)
class EncodedScene:
    """A scene's features and encoder output, the input of every query-head call on that scene.

    Attributes:
        scene: the source scene.
        features: its features (ego frame; agent 0 is the ego).
        inputs: the batched (B = 1) arrays of `stack_features`, keyed by input name.
        agent_emb: (1, A, D) float32 agent embeddings.
        ids: (A,) int64 scene ids of the kept agents, ego first.
    """

    scene: Scene
    features: SceneFeatures
    inputs: Mapping[str, np.ndarray]
    agent_emb: NDArrayFloat32
    ids: NDArrayInt

    @property
    def num_agents(self) -> int:
        """A, agents kept (ego included)."""
        return int(self.ids.shape[0])

    @property
    def frame(self) -> EgoFrame:
        """The ego pose the model works in."""
        return self.features.frame

    @property
    def ego_id(self) -> int:
        """Id of the ego agent."""
        return int(self.ids[0])

    @property
    def dropped_ids(self) -> NDArrayInt:
        """(M,) ids valid now but beyond the model's agent cap (never seen by the model)."""
        return self.features.dropped_ids

    @property
    def invalid_ids(self) -> NDArrayInt:
        """(M,) ids not observed at the current step."""
        return self.features.invalid_ids

    def indices_of(self, agent_ids: Sequence[int] | NDArrayInt) -> NDArrayInt:
        """Agent-axis indices (into the kept agents) of scene ids.

        Args:
            agent_ids: (N,) scene ids.

        Returns:
            (N,) int64 indices.

        Raises:
            SceneError: an id is not among the kept agents (unknown, invalid now or dropped).
        """
        return _indices_of(self.ids, self.features, agent_ids)


def _indices_of(kept_ids: NDArrayInt, features: SceneFeatures, agent_ids: Sequence[int] | NDArrayInt) -> NDArrayInt:
    want = np.asarray(agent_ids, dtype=np.int64).reshape(-1)
    order = np.argsort(kept_ids, kind="stable")
    pos = np.searchsorted(kept_ids[order], want)
    pos = np.minimum(pos, max(len(order) - 1, 0))
    found = kept_ids[order][pos] == want if len(order) else np.zeros(want.shape, bool)
    if not found.all():
        bad = int(want[~found][0])
        if bad in set(features.invalid_ids.tolist()):
            why = "is not valid at the current step"
        elif bad in set(features.dropped_ids.tolist()):
            why = "is beyond the model's agent cap (dropped)"
        else:
            why = "is not in the scene"
        raise SceneError(f"ids: agent id {bad} {why}")
    return order[pos].astype(np.int64)


@dataclass(frozen=True)
class Queries:
    """Q conditional queries in the world frame: a future trajectory and the agent it belongs to.

    Attributes:
        xy: (Q, F, 2) world-frame trajectories [m] at the model's dt (ignored for marginal rows).
        agent_ids: (Q,) int64 scene id of each query's agent, `MARGINAL` (-1) for a marginal query.
    """

    xy: NDArrayFloat
    agent_ids: NDArrayInt

    @staticmethod
    def marginal(future_steps: int, count: int = 1) -> Queries:
        """Marginal queries only.

        Args:
            future_steps: F.
            count: Q.

        Returns:
            Q marginal queries.
        """
        return Queries(np.zeros((count, future_steps, 2)), np.full(count, MARGINAL, dtype=np.int64))

    @staticmethod
    def for_agent(agent_id: int, xy: NDArrayFloat) -> Queries:
        """Plans of one agent (e.g. candidate ego plans).

        Args:
            agent_id: the scene id of the agent whose futures are given.
            xy: (Q, F, 2) world-frame trajectories.

        Returns:
            Q queries of that agent.
        """
        arr = np.asarray(xy)
        return Queries(arr, np.full(arr.shape[0] if arr.ndim == 3 else 0, int(agent_id), dtype=np.int64))


def check_trajectories(name: str, xy: Any, future_steps: int) -> NDArrayFloat:
    """Validate query trajectories / plans before any inference.

    Args:
        name: the argument's name, for the message.
        xy: (Q, F, 2) trajectories [m].
        future_steps: F the model needs.

    Returns:
        (Q, F, 2) float64 copy.

    Raises:
        SceneError: wrong shape, Q = 0, non-numeric or non-finite values.
    """
    arr = np.asarray(xy)
    if arr.ndim != 3 or arr.shape[1:] != (future_steps, 2) or arr.shape[0] < 1:
        raise SceneError(f"{name}: expected shape (Q >= 1, {future_steps}, 2), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating) and not np.issubdtype(arr.dtype, np.integer):
        raise SceneError(f"{name}: expected a float array, got {arr.dtype}")
    if not np.isfinite(arr).all():
        q = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise SceneError(f"{name}: non-finite value in query {q}")
    return arr.astype(np.float64)


class Predictor:
    """The two ONNX graphs of a models folder, ready to run (see the module docstring).

    Attributes:
        manifest: the parsed ``manifest.json``.
        feature_config: the features the model was trained on (from the manifest).
        source: the folder loaded, or None for sessions passed in directly.
    """

    def __init__(
        self,
        manifest: Mapping[str, Any],
        encoder: GraphSession,
        query_head: GraphSession,
        source: Path | None = None,
    ) -> None:
        """Wrap two graph sessions (normally via `load`; tests and benchmarks pass their own).

        Args:
            manifest: a manifest as written by the export (``feature_config`` and ``graphs`` keys used).
            encoder: runs the encoder graph.
            query_head: runs the query-head graph.
            source: where they came from, for messages.
        """
        self.manifest: Mapping[str, Any] = manifest
        self.source = source
        self._encoder = encoder
        self._query_head = query_head
        where = source / MANIFEST_FILE if source is not None else MANIFEST_FILE
        try:
            self.feature_config = FeatureConfig(**manifest["feature_config"])
            self.num_modes = int(manifest["num_modes"])
            self.hidden = int(manifest["hidden"])
        except (KeyError, TypeError, ValueError) as e:
            raise ModelFileError(f"{where}: bad feature_config/num_modes/hidden ({e})") from e

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(
        cls,
        models_dir: str | os.PathLike[str],
        threads: int = 1,
        inter_op_threads: int = 1,
        warm_up: bool = True,
    ) -> Predictor:
        """Load and check a models folder and create its onnxruntime sessions once.

        Args:
            models_dir: folder with ``manifest.json`` and the two graphs.
            threads: onnxruntime intra-op threads per session.
            inter_op_threads: onnxruntime inter-op threads per session.
            warm_up: run each graph once on a tiny input so the first real call is not slow.

        Returns:
            The predictor.

        Raises:
            ModelFileError: a file is missing, the format version is unknown, a graph's sha256
                does not match the manifest, or a graph's inputs differ from the manifest's.
        """
        import onnxruntime as ort

        root = Path(models_dir)
        manifest_path = root / MANIFEST_FILE
        try:
            manifest = json.loads(manifest_path.read_text())
        except FileNotFoundError as e:
            raise ModelFileError(
                f"{manifest_path}: missing (export a model with `python -m export --checkpoint "
                f"<model.pt> --out {root}`)"
            ) from e
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ModelFileError(f"{manifest_path}: not valid JSON ({e})") from e
        version = manifest.get("format_version") if isinstance(manifest, dict) else None
        if version != MODEL_FORMAT_VERSION:
            raise ModelFileError(
                f"{manifest_path}: format_version {version!r}, this runtime reads {MODEL_FORMAT_VERSION} "
                "(re-export the model with this version of cbp-prio)"
            )
        options = ort.SessionOptions()
        options.intra_op_num_threads = max(1, int(threads))
        options.inter_op_num_threads = max(1, int(inter_op_threads))
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        sessions: dict[str, Any] = {}
        for key, default_file, want_inputs in (
            ("encoder", ENCODER_FILE, ENCODER_INPUTS),
            ("query_head", QUERY_HEAD_FILE, QUERY_HEAD_INPUTS),
        ):
            graph = manifest.get("graphs", {}).get(key)
            if not isinstance(graph, dict) or "sha256" not in graph:
                raise ModelFileError(f"{manifest_path}: no graphs.{key}.sha256 entry")
            path = root / str(graph.get("file", default_file))
            try:
                data = path.read_bytes()
            except FileNotFoundError as e:
                raise ModelFileError(f"{path}: graph file is missing") from e
            digest = file_sha256(data)
            if digest != graph["sha256"]:
                raise ModelFileError(
                    f"{path}: sha256 {digest[:16]}... does not match the manifest's "
                    f"{str(graph['sha256'])[:16]}... "
                    "(corrupt or mismatched graph file; re-export)"
                )
            try:
                session = ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])
            except Exception as e:  # onnxruntime raises its own exception types
                raise ModelFileError(f"{path}: onnxruntime cannot load the graph ({e})") from e
            names = tuple(i.name for i in session.get_inputs())
            if set(names) != set(want_inputs):
                raise ModelFileError(f"{path}: graph inputs {names} differ from the runtime's {tuple(want_inputs)}")
            sessions[key] = session
        predictor = cls(manifest, sessions["encoder"], sessions["query_head"], source=root)
        if warm_up:
            predictor._warm_up()
        return predictor

    @classmethod
    def default(cls, threads: int = 1) -> Predictor:
        """The shipped model (`default_models_dir`), loaded once per process and folder and cached.

        Args:
            threads: onnxruntime intra-op threads (part of the cache key).

        Returns:
            The cached predictor.
        """
        return _load_cached(str(default_models_dir().resolve()), int(threads))

    def _warm_up(self) -> None:
        scene = _warm_up_scene(self.feature_config)
        enc = self.encode(scene)
        self.predict_ego_frame(enc, np.zeros((1, self.future_steps, 2)), np.array([MARGINAL]), np.array([0, 1]))

    # ------------------------------------------------------------------ properties
    @property
    def future_steps(self) -> int:
        """F, predicted steps."""
        return int(self.feature_config.future_steps)

    @property
    def model_version(self) -> str:
        """The manifest's model version."""
        return str(self.manifest.get("model_version", "unknown"))

    # ------------------------------------------------------------------ inference
    def features(self, scene: Scene) -> SceneFeatures:
        """The model's features of a scene (numpy only, no inference).

        Args:
            scene: a validated scene.

        Returns:
            Its features under the manifest's feature config.

        Raises:
            SceneError: the scene does not fit the model (too little history, other dt).
        """
        if not isinstance(scene, Scene):
            raise SceneError(f"scene: expected a cbp_prio.Scene, got {type(scene).__name__}")
        return build_features(scene, self.feature_config)

    def encode(self, scene: Scene, features: SceneFeatures | None = None) -> EncodedScene:
        """Build features and run the encoder once.

        Args:
            scene: a validated scene.
            features: its features if already built with `features` (skips rebuilding them).

        Returns:
            The encoded scene.

        Raises:
            SceneError: the scene does not fit the model.
        """
        feats = self.features(scene) if features is None else features
        inputs = stack_features([feats])
        (emb,) = self._encoder.run(list(ENCODER_OUTPUTS), {k: inputs[k] for k in ENCODER_INPUTS})
        ids = scene.ids[feats.agent_index].astype(np.int64)
        return EncodedScene(scene=scene, features=feats, inputs=inputs, agent_emb=np.asarray(emb), ids=ids)

    def predict_ego_frame(
        self,
        encoded: EncodedScene,
        query_xy_ego: NDArrayFloat,
        query_index: NDArrayInt,
        predict_index: NDArrayInt,
    ) -> TrajectoryGMM:
        """One query-head call, everything in the ego frame and in agent-axis indices (the hot path).

        Args:
            encoded: from `encode`.
            query_xy_ego: (Q, F, 2) query trajectories in the ego frame [m].
            query_index: (Q,) int64 index of each query's agent among the kept agents, -1 = marginal.
            predict_index: (N,) int64 indices of the agents to predict, N >= 1.

        Returns:
            Ego-frame mixtures of batch shape (Q, N) (float32).

        Raises:
            SceneError: Q = 0 or N = 0 (never sent to the graph).
        """
        inputs = encoded.inputs
        pred = np.asarray(predict_index, dtype=np.int64).reshape(-1)
        q_index = np.asarray(query_index, dtype=np.int64).reshape(-1)
        if pred.size == 0 or q_index.size == 0:
            raise SceneError(f"query head needs Q >= 1 and N >= 1, got Q={q_index.size}, N={pred.size}")
        feeds = {
            "agent_emb": encoded.agent_emb,
            "agent_xy": inputs["agent_xy"],
            "agent_heading": inputs["agent_heading"],
            "agent_speed": inputs["agent_speed"],
            "query_xy": np.ascontiguousarray(query_xy_ego, dtype=np.float32)[None],
            "query_agent": q_index[None],
            "predict_index": pred[None],
            "predict_valid": np.ones((1, pred.shape[0]), dtype=np.float32),
        }
        logits, means, log_sigmas, rho = self._query_head.run(list(QUERY_HEAD_OUTPUTS), feeds)
        return TrajectoryGMM(np.asarray(logits)[0], np.asarray(means)[0], np.asarray(log_sigmas)[0], np.asarray(rho)[0])

    def predict(
        self,
        encoded: EncodedScene,
        queries: Queries | None,
        predict_ids: Sequence[int] | NDArrayInt,
    ) -> TrajectoryGMM:
        """Predict agents under each query, batched in one query-head call.

        Args:
            encoded: from `encode`.
            queries: Q world-frame queries; None = one marginal query.
            predict_ids: (N,) scene ids of the agents to predict (N >= 1; kept agents only).

        Returns:
            World-frame mixtures of batch shape (Q, N), float64.

        Raises:
            SceneError: an id is not a kept agent, N = 0, or the query trajectories are malformed.
        """
        q = Queries.marginal(self.future_steps) if queries is None else queries
        xy = check_trajectories("queries.xy", q.xy, self.future_steps)
        agent_ids = np.asarray(q.agent_ids, dtype=np.int64).reshape(-1)
        if agent_ids.shape[0] != xy.shape[0]:
            raise SceneError(f"queries.agent_ids: expected {xy.shape[0]} ids, got {agent_ids.shape[0]}")
        pred_ids = np.asarray(predict_ids, dtype=np.int64).reshape(-1)
        if pred_ids.size == 0:
            raise SceneError("predict_ids: at least one agent to predict is needed")
        pred = encoded.indices_of(pred_ids)
        q_index = np.full(agent_ids.shape, MARGINAL, dtype=np.int64)
        cond = agent_ids != MARGINAL
        if cond.any():
            q_index[cond] = encoded.indices_of(agent_ids[cond])
        xy_ego = np.where(cond[:, None, None], encoded.frame.to_ego(xy), 0.0)
        gmm = self.predict_ego_frame(encoded, xy_ego, q_index, pred)
        return self.to_world(encoded, gmm)

    @staticmethod
    def to_world(encoded: EncodedScene, gmm: TrajectoryGMM) -> TrajectoryGMM:
        """Ego-frame mixtures to the world frame, float64.

        The result equals ``gmm.transform(frame.world_from_ego, frame.origin_xy)`` (tested to
        1e-9); the rotation of each 2x2 covariance is written out element-wise here because the
        generic transform is several times slower on large batches.

        Args:
            encoded: the scene they were predicted in.
            gmm: mixtures of any batch shape in its ego frame.

        Returns:
            The same mixtures in the world frame.
        """
        frame = encoded.frame
        return rotate_translate(gmm, float(frame.yaw_rad), np.asarray(frame.origin_xy, dtype=np.float64))

    def empty_gmm(self, batch_shape: tuple[int, ...]) -> TrajectoryGMM:
        """Mixtures with an empty batch (e.g. nothing selected), K and F of this model.

        Args:
            batch_shape: a batch shape containing a 0.

        Returns:
            The empty mixtures.
        """
        K, F = self.num_modes, self.future_steps
        return TrajectoryGMM(
            np.zeros(batch_shape + (K,)),
            np.zeros(batch_shape + (K, F, 2)),
            np.zeros(batch_shape + (K, F, 2)),
            np.zeros(batch_shape + (K, F)),
        )

    def __repr__(self) -> str:
        return f"Predictor(model_version={self.model_version!r}, source={str(self.source)!r})"


def rotate_translate(gmm: TrajectoryGMM, yaw_rad: float, origin_xy: NDArrayFloat) -> TrajectoryGMM:
    """Rotate mixtures by ``yaw_rad`` and translate them by ``origin_xy``: ``x' = R x + o``, ``S' = R S R^T``.

    Same result as ``TrajectoryGMM.transform(R, o)`` for the rotation R of ``yaw_rad`` (correlations
    clipped to +-`cbp_prio.gmm.RHO_LIMIT` likewise), computed element-wise in float64.

    Args:
        gmm: mixtures of batch shape (...).
        yaw_rad: rotation angle [rad].
        origin_xy: (2,) translation [m].

    Returns:
        The transformed mixtures, batch shape (...), float64.
    """
    c, s = float(np.cos(yaw_rad)), float(np.sin(yaw_rad))
    m = gmm.means.astype(np.float64)
    means = np.empty_like(m)
    means[..., 0] = c * m[..., 0] - s * m[..., 1] + origin_xy[0]
    means[..., 1] = s * m[..., 0] + c * m[..., 1] + origin_xy[1]
    ls = gmm.log_sigmas.astype(np.float64)
    a2 = np.exp(2.0 * ls[..., 0])
    b2 = np.exp(2.0 * ls[..., 1])
    ab = gmm.rho.astype(np.float64) * np.exp(ls[..., 0] + ls[..., 1])
    sxx = c * c * a2 - 2.0 * c * s * ab + s * s * b2
    syy = s * s * a2 + 2.0 * c * s * ab + c * c * b2
    sxy = c * s * (a2 - b2) + (c * c - s * s) * ab
    log_sigmas = np.stack([0.5 * np.log(sxx), 0.5 * np.log(syy)], axis=-1)
    rho = np.clip(sxy / np.sqrt(sxx * syy), -RHO_LIMIT, RHO_LIMIT)
    return TrajectoryGMM(gmm.logits.astype(np.float64), means, log_sigmas, rho)


@functools.lru_cache(maxsize=4)
def _load_cached(models_dir: str, threads: int) -> Predictor:
    return Predictor.load(models_dir, threads=threads)


def _warm_up_scene(config: FeatureConfig) -> Scene:
    """Two agents and one lane: the smallest scene exercising every op of both graphs."""
    H = config.history_steps
    t = (np.arange(H) - (H - 1)) * config.dt_s
    xy = np.zeros((2, H, 2))
    xy[0, :, 0] = 5.0 * t
    xy[1, :, 0] = 10.0 + 5.0 * t
    vel = np.zeros((2, H, 2))
    vel[..., 0] = 5.0
    return Scene(
        ids=np.array([0, 1], dtype=np.int64),
        types=np.array([1, 1], dtype=np.int64),
        history_xy=xy,
        history_heading=np.zeros((2, H)),
        history_velocity=vel,
        history_valid=np.ones((2, H), dtype=bool),
        size_lw=np.array([[4.5, 2.0], [4.5, 2.0]]),
        ego_index=0,
        lane_xy=np.stack([np.linspace(-20.0, 40.0, 8), np.zeros(8)], axis=-1)[None],
        lane_valid=np.ones((1, 8), dtype=bool),
        dt_s=float(config.dt_s),
    )
