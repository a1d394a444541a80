"""The deployment runtime: the two exported ONNX graphs behind one `Predictor` (numpy + onnxruntime only).

This module never imports torch (not even indirectly: nothing from ``cbp_prio.model``). It loads a
models folder written by ``python -m export`` (layout and manifest: `cbp_prio.manifest`)::

    cbp_encoder.onnx      scene tensors -> per-agent embeddings, run once per scene
    cbp_query_head.onnx   embeddings + Q queries + which agents to predict -> GMM parameters
    manifest.json         `cbp_prio.manifest.Manifest`: versions, names/shapes, feature config, sha256s

The shipped model is package data (``cbp_prio/shipped_model/``, found with `importlib.resources`);
``$CBP_PRIO_MODELS`` or an explicit folder overrides it (`default_models_dir`).

`Predictor.load` parses the manifest (typed, every field checked), checks it against the runtime's
constants and the tensors it feeds (`cbp_prio.manifest.check_consistency`), refuses a graph file
outside the folder or whose bytes do not hash to the manifest's sha256, creates both onnxruntime
sessions once (thread counts configurable), checks each session's own input/output metadata against
the manifest and warms them up. Every refusal is a `ModelFileError` naming the file and field.
Sessions are immutable after that: one `Predictor` may be used from several threads at once.

`Predictor.encode` builds the features of a scene with the package's single feature code path
(`cbp_prio.features.build_features` + `stack_features`) and runs the encoder. The task-level calls
on an encoded scene (ego frame, agent-axis indices, one query-head call each) are `Predictor.marginal`,
`Predictor.conditional`, `Predictor.conditional_and_marginal` and `Predictor.mode_queries`;
`Predictor.predict` is the world-frame, id-based form.

Input bounds (checked before inference, `SceneError` naming the field): valid agent positions and
query trajectories / plans within `MAX_DISTANCE_M` of the ego (`Scene` bounds absolute positions and
speeds). Beyond them float32 inference overflows; a graph output that is still not finite raises
`SceneError` too, never an error from inside `TrajectoryGMM`.

Shapes: A agents kept (ego first), L lanes, Q queries, P query trajectories of one agent, N predicted
agents, K modes, F future steps, D embedding width.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Final, Protocol

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayFloat32, NDArrayInt
from cbp_prio.combiner import COMBINER_KEY, Combiner
from cbp_prio.config import TOP_MODES, FeatureConfig
from cbp_prio.errors import ModelFileError
from cbp_prio.fast_scorer import FAST_KEY, FastScorer
from cbp_prio.fast_select import SELECT_KEY, FusedSelect, load_select_graph, session_options
from cbp_prio.features import ENCODER_INPUTS, EgoFrame, SceneFeatures, build_features, stack_features
from cbp_prio.gmm import RHO_LIMIT, TrajectoryGMM
from cbp_prio.io_utils import resolve_inside, sha256_bytes
from cbp_prio.manifest import (
    CHECKPOINT_FILE,
    ENCODER_FILE,
    ENCODER_OUTPUTS,
    MANIFEST_FILE,
    MODEL_FORMAT_VERSION,
    QUERY_HEAD_FILE,
    QUERY_HEAD_INPUTS,
    QUERY_HEAD_OUTPUTS,
    Manifest,
    check_consistency,
    check_session_io,
    graph_path,
    read_manifest,
)
from cbp_prio.scene import Scene, SceneError

__all__ = [
    "CHECKPOINT_FILE",
    "ENCODER_FILE",
    "ENCODER_OUTPUTS",
    "MANIFEST_FILE",
    "MARGINAL",
    "MAX_DISTANCE_M",
    "MODELS_ENV_VAR",
    "MODEL_FORMAT_VERSION",
    "QUERY_HEAD_FILE",
    "QUERY_HEAD_INPUTS",
    "QUERY_HEAD_OUTPUTS",
    "SHIPPED_MODEL_DIR",
    "ConditionalPrediction",
    "EncodedScene",
    "GraphSession",
    "ModeQueries",
    "ModelFileError",
    "Predictor",
    "Queries",
    "check_trajectories",
    "default_models_dir",
    "rotate_translate",
]

MODELS_ENV_VAR: Final = "CBP_PRIO_MODELS"
"""Environment variable overriding the folder `Predictor.default` loads."""
SHIPPED_MODEL_DIR: Final = "shipped_model"
"""Package-data folder of `cbp_prio` holding the shipped model (graphs + manifest; the checkpoint stays in
the source tree and is not installed)."""
MARGINAL: Final = -1
"""Query agent index of a marginal query (no conditioning) in `Predictor.predict_ego_frame`; also the
implicit marker in ``Queries.agent_ids`` when ``Queries.marginal`` is not given."""
MAX_DISTANCE_M: Final = 1.0e4
"""Largest distance from the ego [m] of a valid agent position or a query trajectory point."""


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
    """The folder `Predictor.default` loads: ``$CBP_PRIO_MODELS`` if set, else the shipped model.

    The shipped model is the package-data folder ``cbp_prio/shipped_model`` (`SHIPPED_MODEL_DIR`) of the
    installed distribution (found with `importlib.resources`, so it works from a wheel as from the source tree).

    Returns:
        The folder path (not checked).
    """
    env = os.environ.get(MODELS_ENV_VAR)
    if env:
        return Path(env)
    return Path(str(resources.files("cbp_prio").joinpath(SHIPPED_MODEL_DIR)))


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

    @classmethod
    def of(
        cls,
        scene: Scene,
        features: SceneFeatures,
        inputs: Mapping[str, np.ndarray],
        agent_emb: Any,
        graph: str = "the encoder",
    ) -> EncodedScene:
        """The encoded scene of an encoder output (of `Predictor.encode` or of the fused select graph).

        Args:
            scene: the source scene.
            features: its features.
            inputs: the arrays the graph ran on (`stack_features` of ``features``).
            agent_emb: (1, A, D) the graph's agent embeddings.
            graph: the graph that produced them, for the message.

        Returns:
            The encoded scene; ``ids`` are the scene ids of the kept agents.

        Raises:
            SceneError: the embeddings are not finite (inputs beyond what float32 holds).
        """
        emb = np.asarray(agent_emb)
        if not np.isfinite(emb).all():
            raise SceneError(f"scene: {graph} produced non-finite embeddings (inputs beyond what float32 holds)")
        ids = scene.ids[features.agent_index].astype(np.int64)
        return cls(scene=scene, features=features, inputs=inputs, agent_emb=emb, ids=ids)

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
        agent_ids: (Q,) int64 scene id of each query's agent (ignored for marginal rows).
        is_marginal: (Q,) bool, True for a marginal (unconditioned) row. None (the old form) reads
            ``agent_ids == MARGINAL`` as marginal, so queries on a scene whose ids include -1 must
            pass it (`for_agent` and `marginal` always do).
    """

    xy: NDArrayFloat
    agent_ids: NDArrayInt
    is_marginal: NDArrayBool | None = None

    def marginal_mask(self) -> NDArrayBool:
        """(Q,) True for the marginal rows.

        Returns:
            The explicit mask, or ``agent_ids == MARGINAL`` when none was given.
        """
        ids = np.asarray(self.agent_ids).reshape(-1)
        if self.is_marginal is None:
            return np.asarray(ids == MARGINAL)
        mask = np.asarray(self.is_marginal)
        if mask.dtype != np.bool_ or mask.shape != ids.shape:
            raise SceneError(
                f"queries.is_marginal: expected a bool array of shape {ids.shape}, got {mask.dtype} {mask.shape}"
            )
        return mask

    @staticmethod
    def marginal(future_steps: int, count: int = 1) -> Queries:
        """Marginal queries only.

        Args:
            future_steps: F.
            count: Q.

        Returns:
            Q marginal queries.
        """
        return Queries(
            np.zeros((count, future_steps, 2)), np.full(count, MARGINAL, dtype=np.int64), np.ones(count, dtype=bool)
        )

    @staticmethod
    def for_agent(agent_id: int, xy: NDArrayFloat) -> Queries:
        """Plans of one agent (e.g. candidate ego plans); any int64 id, -1 included.

        Args:
            agent_id: the scene id of the agent whose futures are given.
            xy: (Q, F, 2) world-frame trajectories.

        Returns:
            Q queries of that agent.
        """
        arr = np.asarray(xy)
        q = arr.shape[0] if arr.ndim == 3 else 0
        return Queries(arr, np.full(q, int(agent_id), dtype=np.int64), np.zeros(q, dtype=bool))


def check_trajectories(
    name: str, xy: Any, future_steps: int, origin_xy: NDArrayFloat | None = None
) -> NDArrayFloat:
    """Validate query trajectories / plans before any inference.

    Args:
        name: the argument's name, for the message.
        xy: (Q, F, 2) trajectories [m].
        future_steps: F the model needs.
        origin_xy: (2,) the ego's position in the frame of ``xy``; when given, every point must lie
            within `MAX_DISTANCE_M` of it (per coordinate).

    Returns:
        (Q, F, 2) float64 copy.

    Raises:
        SceneError: wrong shape, Q = 0, non-numeric, non-finite or out-of-bound values.
    """
    arr = np.asarray(xy)
    if arr.ndim != 3 or arr.shape[1:] != (future_steps, 2) or arr.shape[0] < 1:
        raise SceneError(f"{name}: expected shape (Q >= 1, {future_steps}, 2), got {arr.shape}")
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise SceneError(f"{name}: expected a float array, got {arr.dtype}")
    out = arr.astype(np.float64)
    if not np.isfinite(out).all():
        q = int(np.argwhere(~np.isfinite(out))[0][0])
        raise SceneError(f"{name}: non-finite value in query {q}")
    if origin_xy is not None:
        _check_within(name, out, origin_xy, np.ones(out.shape[0], dtype=bool))
    return out


def _check_within(name: str, xy: NDArrayFloat, origin_xy: NDArrayFloat, rows: NDArrayBool) -> None:
    """Raise `SceneError` when a point of the selected rows of (Q, F, 2) ``xy`` is beyond `MAX_DISTANCE_M`."""
    with np.errstate(over="ignore", invalid="ignore"):
        far = (np.abs(xy - np.asarray(origin_xy, dtype=np.float64)).max(axis=-1) > MAX_DISTANCE_M) & rows[:, None]
    if far.any():
        q, t = (int(v) for v in np.argwhere(far)[0])
        raise SceneError(
            f"{name}: query {q} step {t} lies more than {MAX_DISTANCE_M:g} m from the ego "
            f"(point {xy[q, t].tolist()}); the model cannot represent it"
        )


def check_magnitudes(scene: Scene) -> None:
    """Check that every valid agent position lies within `MAX_DISTANCE_M` of the ego (the model's ego frame).

    `Scene` itself bounds absolute positions and speeds (`cbp_prio.scene.MAX_ABS_POSITION_M`,
    `cbp_prio.scene.MAX_SPEED_MPS`); this is the tighter, ego-relative bound float32 inference needs.

    Args:
        scene: a validated scene.

    Raises:
        SceneError: names the field, the agent id, the step and the distance.
    """
    valid = np.asarray(scene.history_valid, dtype=bool)
    ego_now = np.asarray(scene.history_xy[scene.ego_index, -1], dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        offset = np.abs(np.asarray(scene.history_xy, dtype=np.float64) - ego_now).max(axis=-1)
    bad = valid & ~(offset <= MAX_DISTANCE_M)
    if bad.any():
        a, t = (int(v) for v in np.argwhere(bad)[0])
        raise SceneError(
            f"history_xy: agent id {int(scene.ids[a])} step {t} is {float(offset[a, t]):.3g} m from the ego, "
            f"beyond the runtime's bound {MAX_DISTANCE_M:g} m (float32 inference would overflow)"
        )


@dataclass(frozen=True)
class ModeQueries:
    """The top-k modes of one agent's marginal as conditional queries (paper: MI over the query agent's modes).

    Attributes:
        xy: (k, F, 2) ego-frame mode trajectories [m], float64, most likely first.
        weights: (k,) their probabilities renormalised over the k modes (sum 1).
        agent_index: the agent's index among the kept agents (0 = ego).
    """

    xy: NDArrayFloat
    weights: NDArrayFloat
    agent_index: int

    @staticmethod
    def of(marginal: TrajectoryGMM, agent_index: int, k: int = TOP_MODES) -> ModeQueries:
        """The queries of a marginal already predicted.

        Args:
            marginal: the agent's ego-frame marginal, batch shape ().
            agent_index: its index among the kept agents.
            k: modes kept (capped at K).

        Returns:
            The queries.

        Raises:
            SceneError: a mode reaches farther than `MAX_DISTANCE_M` from the ego (ego frame: from the origin).
        """
        if marginal.batch_shape != ():
            raise ValueError(f"ModeQueries.of: expected one agent's mixture, got batch shape {marginal.batch_shape}")
        top = marginal.top_k(k)
        xy = top.means.astype(np.float64)
        reach = float(np.abs(xy).max()) if xy.size else 0.0
        if not reach <= MAX_DISTANCE_M:
            raise SceneError(
                f"scene: the model's predicted modes of agent index {agent_index} reach {reach:.3g} m from the ego, "
                f"beyond the runtime's bound {MAX_DISTANCE_M:g} m (the scene is outside what the model represents)"
            )
        return ModeQueries(xy, top.mode_probs().astype(np.float64), int(agent_index))


@dataclass(frozen=True)
class ConditionalPrediction:
    """Conditionals and the marginal of the same agents from one query-head call (row 0 marginal).

    Predicting both with the same predicted set means a KL between them measures the effect of the
    query only, not a change of the predicted set (which the GNN refinement would otherwise register).

    Attributes:
        conditional: (P, N) ego-frame mixtures, one row per query trajectory.
        marginal: (N,) ego-frame marginals.
    """

    conditional: TrajectoryGMM
    marginal: TrajectoryGMM


class Predictor:
    """The two ONNX graphs of a models folder, ready to run (see the module docstring).

    Attributes:
        manifest: the parsed, checked manifest.
        feature_config: the features the model was trained on (from the manifest).
        num_modes: K.
        hidden: D.
        source: the folder loaded, or None for sessions passed in directly.
        fused: the folder's fused select graph (``graphs.select``, `cbp_prio.fast_select`), or None.
        combiner: the folder's learned combiner (``graphs.combiner``, `cbp_prio.combiner`), or None: what
            `cbp_prio.select`'s default strategy ranks by.
        fast_scorer: the folder's distilled fast scorer (``graphs.fast_scorer``, `cbp_prio.fast_scorer`), or
            None: what ``strategy="fast"`` ranks by.
    """

    def __init__(
        self,
        manifest: Manifest | Mapping[str, Any],
        encoder: GraphSession,
        query_head: GraphSession,
        source: Path | None = None,
        fused: FusedSelect | None = None,
        combiner: Combiner | None = None,
        fast_scorer: FastScorer | None = None,
    ) -> None:
        """Wrap two graph sessions (normally via `load`; tests and benchmarks pass their own).

        Args:
            manifest: a `Manifest`, or its JSON form (parsed and checked here).
            encoder: runs the encoder graph.
            query_head: runs the query-head graph.
            source: where they came from, for messages.
            fused: the optional fused select graph (`cbp_prio.fast_select`), None when absent.
            combiner: the optional learned combiner of the pair scores (`cbp_prio.combiner`).
            fast_scorer: the optional distilled fast scorer (`cbp_prio.fast_scorer`).

        Raises:
            ModelFileError: a malformed manifest, or one that disagrees with the runtime's constants.
        """
        where = str(source / MANIFEST_FILE) if source is not None else MANIFEST_FILE
        parsed = manifest if isinstance(manifest, Manifest) else Manifest.from_dict(dict(manifest), where)
        check_consistency(parsed, where)
        self.manifest: Manifest = parsed
        self.source = source
        self._encoder = encoder
        self._query_head = query_head
        self.fused = fused
        self.combiner = combiner
        self.fast_scorer = fast_scorer
        self.feature_config: FeatureConfig = parsed.feature_config
        self.num_modes = parsed.num_modes
        self.hidden = parsed.hidden

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(
        cls,
        models_dir: str | os.PathLike[str],
        threads: int = 1,
        inter_op_threads: int = 1,
        warm_up: bool = True,
        combiner: bool = True,
    ) -> Predictor:
        """Load and check a models folder and create its onnxruntime sessions once.

        Args:
            models_dir: folder with ``manifest.json`` and the two graphs.
            threads: onnxruntime intra-op threads per session.
            inter_op_threads: onnxruntime inter-op threads per session.
            warm_up: run each graph once on a tiny input so the first real call is not slow.
            combiner: read the folder's combiner (False: leave it unread and unchecked, as `fit-combiner` does
                to replace one whose inputs this runtime no longer computes).

        Returns:
            The predictor.

        Raises:
            ModelFileError: a file is missing; the manifest is malformed, of an unknown format
                version or disagrees with the runtime's constants; a graph file lies outside the
                folder, does not hash to the manifest's sha256, or has inputs/outputs other than
                the manifest's. The message names the file and the manifest field.
        """
        import onnxruntime as ort

        root = Path(models_dir)
        where = str(root / MANIFEST_FILE)
        manifest = read_manifest(root)
        check_consistency(manifest, where)
        options = session_options(threads, inter_op_threads)
        sessions: dict[str, Any] = {}
        for key, spec in manifest.graphs().items():
            path = graph_path(root, key, spec, where)
            try:
                data = path.read_bytes()
            except FileNotFoundError as e:
                raise ModelFileError(f"{path}: graph file is missing (graphs.{key}.file in {where})") from e
            except OSError as e:
                raise ModelFileError(f"{path}: cannot read the graph file ({e})") from e
            digest = sha256_bytes(data)
            if digest != spec.sha256:
                raise ModelFileError(
                    f"{path}: sha256 {digest[:16]}... does not match graphs.{key}.sha256 "
                    f"{spec.sha256[:16]}... in {where} (corrupt or mismatched graph file; re-export)"
                )
            try:
                session = ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])
            except Exception as e:  # onnxruntime raises its own exception types
                raise ModelFileError(f"{path}: onnxruntime cannot load the graph ({e})") from e
            check_session_io(key, spec, session, path, where)
            sessions[key] = session
        entry = manifest.extra_graphs.get(SELECT_KEY)
        fused = None if entry is None else load_select_graph(root, entry, threads)
        if fused is not None and fused.model_version not in ("", manifest.model_version):
            raise ModelFileError(
                f"{fused.where}: model version {fused.model_version!r} is not the manifest's {manifest.model_version!r}"
            )
        entry = manifest.extra_graphs.get(COMBINER_KEY) if combiner else None
        comb = None if entry is None else Combiner.from_json(
            _load_json_part(root, entry, COMBINER_KEY, where), str(root / str(entry.get("file"))))
        entry = manifest.extra_graphs.get(FAST_KEY)
        fast = None if entry is None else FastScorer.from_json(
            _load_json_part(root, entry, FAST_KEY, where), str(root / str(entry.get("file"))))
        predictor = cls(manifest, sessions["encoder"], sessions["query_head"], source=root, fused=fused,
                        combiner=comb, fast_scorer=fast)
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
        self.marginal(self.encode(scene))

    # ------------------------------------------------------------------ properties
    @property
    def future_steps(self) -> int:
        """F, predicted steps."""
        return int(self.feature_config.future_steps)

    @property
    def model_version(self) -> str:
        """The manifest's model version."""
        return self.manifest.model_version

    # ------------------------------------------------------------------ inference
    def features(self, scene: Scene) -> SceneFeatures:
        """The model's features of a scene (numpy only, no inference).

        Args:
            scene: a validated scene.

        Returns:
            Its features under the manifest's feature config.

        Raises:
            SceneError: the scene does not fit the model (too little history, other dt) or a
                valid position is beyond the runtime's bound (`check_magnitudes`).
        """
        if not isinstance(scene, Scene):
            raise SceneError(f"scene: expected a cbp_prio.Scene, got {type(scene).__name__}")
        check_magnitudes(scene)
        return build_features(scene, self.feature_config)

    def encode(self, scene: Scene, features: SceneFeatures | None = None) -> EncodedScene:
        """Build features and run the encoder once.

        Args:
            scene: a validated scene.
            features: its features if already built with `features` (skips rebuilding them).

        Returns:
            The encoded scene.

        Raises:
            SceneError: the scene does not fit the model, or the encoder output is not finite.
        """
        feats = self.features(scene) if features is None else features
        inputs = stack_features([feats])
        (emb,) = self._encoder.run(list(ENCODER_OUTPUTS), {k: inputs[k] for k in ENCODER_INPUTS})
        return EncodedScene.of(scene, feats, inputs, emb)

    def ego_marginal_without(self, encoded: EncodedScene, remove_index: NDArrayInt | Sequence[int]) -> TrajectoryGMM:
        """The ego's marginal with one agent removed from the scene, for each agent asked (the removal effect).

        Removing agent j deletes its row from every agent-axis input (the other agents' features are
        ego-frame and do not depend on it), runs the encoder again and predicts the ego alone; the
        reference is `marginal` of the ego alone on the full scene (``predict_index=[0]``), so that
        the predicted set is the same on both sides.

        Args:
            encoded: from `encode`.
            remove_index: (R,) agent-axis indices in [1, A) (the ego cannot be removed).

        Returns:
            Ego-frame mixtures of batch (R,), the ego's marginal without each agent (float32).

        Raises:
            SceneError: an index outside [1, A), or R = 0.
        """
        rows = np.asarray(remove_index, dtype=np.int64).reshape(-1)
        if rows.size == 0 or rows.min() < 1 or rows.max() >= encoded.num_agents:
            raise SceneError(f"remove_index: needs R >= 1 indices in [1, {encoded.num_agents}), got {rows.tolist()}")
        agent_axis = ("agent_history", "agent_history_valid", "agent_valid", "agent_xy", "agent_heading",
                      "agent_speed")
        zeros = np.zeros((1, 1, self.future_steps, 2), np.float32)
        out = []
        for j in rows.tolist():
            keep = np.delete(np.arange(encoded.num_agents), j)
            inputs = {k: (np.ascontiguousarray(v[:, keep]) if k in agent_axis else v)
                      for k, v in encoded.inputs.items() if k in (*ENCODER_INPUTS, "agent_speed")}
            (emb,) = self._encoder.run(list(ENCODER_OUTPUTS), {k: inputs[k] for k in ENCODER_INPUTS})
            feeds = {
                "agent_emb": np.asarray(emb),
                "agent_xy": inputs["agent_xy"],
                "agent_heading": inputs["agent_heading"],
                "agent_speed": inputs["agent_speed"],
                "query_xy": zeros,
                "query_agent": np.array([[MARGINAL]], np.int64),
                "predict_index": np.zeros((1, 1), np.int64),
                "predict_valid": np.ones((1, 1), np.float32),
            }
            out.append(self._query_head.run(list(QUERY_HEAD_OUTPUTS), feeds))
        logits, means, log_sigmas, rho = (np.concatenate([o[i][0, 0] for o in out]) for i in range(4))
        try:
            return TrajectoryGMM(logits, means, log_sigmas, rho)
        except ValueError as e:
            raise SceneError(f"scene: the query head produced an invalid mixture ({e})") from e

    def predict_ego_frame(
        self,
        encoded: EncodedScene,
        query_xy_ego: NDArrayFloat,
        query_index: NDArrayInt,
        predict_index: NDArrayInt,
    ) -> TrajectoryGMM:
        """One query-head call, everything in the ego frame and in agent-axis indices (the raw hot path).

        Prefer the task-level calls (`marginal`, `conditional`, `conditional_and_marginal`).

        Args:
            encoded: from `encode`.
            query_xy_ego: (Q, F, 2) query trajectories in the ego frame [m].
            query_index: (Q,) int64 index of each query's agent among the kept agents, `MARGINAL` (-1) = marginal.
            predict_index: (N,) int64 indices of the agents to predict, N >= 1.

        Returns:
            Ego-frame mixtures of batch shape (Q, N) (float32).

        Raises:
            SceneError: Q = 0, N = 0 or an index outside [0, A) (never sent to the graph), or the
                graph produced non-finite values.
        """
        inputs = encoded.inputs
        pred = np.asarray(predict_index, dtype=np.int64).reshape(-1)
        q_index = np.asarray(query_index, dtype=np.int64).reshape(-1)
        if pred.size == 0 or q_index.size == 0:
            raise SceneError(f"query head needs Q >= 1 and N >= 1, got Q={q_index.size}, N={pred.size}")
        A = encoded.num_agents
        if pred.min() < 0 or pred.max() >= A or q_index.min() < MARGINAL or q_index.max() >= A:
            raise SceneError(f"query head: agent indices must lie in [0, {A}) (query: -1 = marginal)")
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
        try:
            return TrajectoryGMM(
                np.asarray(logits)[0], np.asarray(means)[0], np.asarray(log_sigmas)[0], np.asarray(rho)[0]
            )
        except ValueError as e:
            raise SceneError(f"scene: the query head produced an invalid mixture ({e})") from e

    def marginal(self, encoded: EncodedScene, predict_index: NDArrayInt | Sequence[int] | None = None) -> TrajectoryGMM:
        """Marginal predictions of a set of agents (one query-head call).

        Args:
            encoded: from `encode`.
            predict_index: (N,) indices among the kept agents (0 = ego); None = all A agents.

        Returns:
            Ego-frame mixtures of batch shape (N,) (float32).

        Raises:
            SceneError: N = 0 or an index outside [0, A).
        """
        pred = (
            np.arange(encoded.num_agents, dtype=np.int64)
            if predict_index is None
            else np.asarray(predict_index, dtype=np.int64).reshape(-1)
        )
        zeros = np.zeros((1, self.future_steps, 2), np.float32)
        return self.predict_ego_frame(encoded, zeros, np.array([MARGINAL], np.int64), pred)[0]

    def conditional(
        self,
        encoded: EncodedScene,
        query_index: int,
        query_xy_ego: NDArrayFloat,
        predict_index: NDArrayInt | Sequence[int],
    ) -> TrajectoryGMM:
        """Predictions of a set of agents given that one agent follows each of P trajectories (one call).

        Args:
            encoded: from `encode`.
            query_index: index of the query agent among the kept agents (0 = ego).
            query_xy_ego: (P, F, 2) its trajectories in the ego frame [m] (within `MAX_DISTANCE_M`).
            predict_index: (N,) indices of the agents to predict.

        Returns:
            Ego-frame mixtures of batch shape (P, N) (float32).

        Raises:
            SceneError: malformed or out-of-bound trajectories, or bad indices.
        """
        xy = self._checked_query_xy(encoded, query_index, query_xy_ego)
        q = np.full(xy.shape[0], int(query_index), np.int64)
        return self.predict_ego_frame(encoded, xy, q, np.asarray(predict_index, dtype=np.int64))

    def conditional_and_marginal(
        self,
        encoded: EncodedScene,
        query_index: int,
        query_xy_ego: NDArrayFloat,
        predict_index: NDArrayInt | Sequence[int],
    ) -> ConditionalPrediction:
        """`conditional` and the marginal of the same agents, in one call of Q = 1 + P rows.

        Args:
            encoded: from `encode`.
            query_index: index of the query agent among the kept agents (0 = ego).
            query_xy_ego: (P, F, 2) its trajectories in the ego frame [m].
            predict_index: (N,) indices of the agents to predict.

        Returns:
            Conditionals (P, N) and marginals (N,), ego frame, float32.

        Raises:
            SceneError: malformed or out-of-bound trajectories, or bad indices.
        """
        xy = self._checked_query_xy(encoded, query_index, query_xy_ego)
        F = self.future_steps
        q_xy = np.concatenate([np.zeros((1, F, 2)), xy])
        q = np.concatenate([[MARGINAL], np.full(xy.shape[0], int(query_index))]).astype(np.int64)
        out = self.predict_ego_frame(encoded, q_xy, q, np.asarray(predict_index, dtype=np.int64))
        return ConditionalPrediction(conditional=out[1:], marginal=out[0])

    def mode_queries(
        self,
        encoded: EncodedScene,
        agent_index: int = 0,
        k: int = TOP_MODES,
        marginal: TrajectoryGMM | None = None,
    ) -> ModeQueries:
        """An agent's top-k marginal modes and their renormalised weights, as conditional queries.

        Args:
            encoded: from `encode`.
            agent_index: the agent (0 = the ego: the ego's top-k queries).
            k: modes kept (capped at K).
            marginal: the agent's ego-frame marginal (batch ()) if already predicted; else one call
                predicting every kept agent, as `cbp_prio.select` does (the refinement stage makes a
                prediction depend on the predicted set).

        Returns:
            The queries (ego frame).
        """
        m = self.marginal(encoded)[agent_index] if marginal is None else marginal
        return ModeQueries.of(m, agent_index, k)

    def _checked_query_xy(self, encoded: EncodedScene, query_index: int, xy: NDArrayFloat) -> NDArrayFloat:
        if isinstance(query_index, bool) or not isinstance(query_index, int | np.integer):
            raise SceneError(f"query_index: expected an int, got {type(query_index).__name__}")
        if not 0 <= int(query_index) < encoded.num_agents:
            raise SceneError(f"query_index: {query_index} is not in [0, {encoded.num_agents})")
        return check_trajectories("query_xy_ego", xy, self.future_steps, origin_xy=np.zeros(2))

    def predict(
        self,
        encoded: EncodedScene,
        queries: Queries | None,
        predict_ids: Sequence[int] | NDArrayInt,
    ) -> TrajectoryGMM:
        """Predict agents under each query, batched in one query-head call (world frame, scene ids).

        Args:
            encoded: from `encode`.
            queries: Q world-frame queries; None = one marginal query.
            predict_ids: (N,) scene ids of the agents to predict (N >= 1; kept agents only).

        Returns:
            World-frame mixtures of batch shape (Q, N), float64.

        Raises:
            SceneError: an id is not a kept agent, N = 0, or the query trajectories are malformed
                or beyond `MAX_DISTANCE_M` from the ego.
        """
        q = Queries.marginal(self.future_steps) if queries is None else queries
        xy = check_trajectories("queries.xy", q.xy, self.future_steps)
        agent_ids = np.asarray(q.agent_ids, dtype=np.int64).reshape(-1)
        if agent_ids.shape[0] != xy.shape[0]:
            raise SceneError(f"queries.agent_ids: expected {xy.shape[0]} ids, got {agent_ids.shape[0]}")
        cond = ~q.marginal_mask()
        _check_within("queries.xy", xy, encoded.frame.origin_xy, cond)
        pred_ids = np.asarray(predict_ids, dtype=np.int64).reshape(-1)
        if pred_ids.size == 0:
            raise SceneError("predict_ids: at least one agent to predict is needed")
        pred = encoded.indices_of(pred_ids)
        q_index = np.full(agent_ids.shape, MARGINAL, dtype=np.int64)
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


def _load_json_part(root: Path, entry: Mapping[str, Any], key: str, where: str) -> Any:
    """The parsed JSON file a manifest lists under ``graphs.<key>`` (file and sha256), checked."""
    import json

    file, sha = entry.get("file"), entry.get("sha256")
    if not isinstance(file, str) or not isinstance(sha, str) or resolve_inside(root, file) is None:
        raise ModelFileError(f"{where}: graphs.{key} needs a sha256 and a file name inside {root}, "
                             f"got file={file!r}, sha256={sha!r}")
    path = root / file
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ModelFileError(f"{path}: cannot read graphs.{key}.file of {where}: {e}") from e
    if sha256_bytes(data) != sha:
        raise ModelFileError(f"{path}: sha256 does not match graphs.{key}.sha256 in {where} "
                             "(corrupt or mismatched file; fit it again)")
    try:
        return json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelFileError(f"{path}: graphs.{key} is not JSON ({e})") from e


def rotate_translate(gmm: TrajectoryGMM, yaw_rad: float, origin_xy: NDArrayFloat) -> TrajectoryGMM:
    """Rotate mixtures by ``yaw_rad`` and translate them by ``origin_xy``: ``x' = R x + o``, ``S' = R S R^T``.

    Same result as ``TrajectoryGMM.transform(R, o)`` for the rotation R of ``yaw_rad`` (correlations
    clipped to +-`cbp_prio.gmm.RHO_LIMIT` likewise), computed element-wise in float64. Written with
    in-place operations on six buffers: on a planner batch (32 plans x 8 agents x 6 modes x 40
    steps) every fresh temporary is half a megabyte that the allocator maps and the kernel faults in
    page by page, which cost as much as the arithmetic in the straightforward version (1,770 page
    faults per call, system time equal to user time).

    Args:
        gmm: mixtures of batch shape (...).
        yaw_rad: rotation angle [rad].
        origin_xy: (2,) translation [m].

    Returns:
        The transformed mixtures, batch shape (...), float64.
    """
    c, s = float(np.cos(yaw_rad)), float(np.sin(yaw_rad))
    means = gmm.means.astype(np.float64)  # (..., F, 2)
    mx, my = means[..., 0].copy(), means[..., 1].copy()  # (..., F); reused as scratch below
    tmp = np.empty_like(mx)
    np.multiply(mx, c, out=means[..., 0])
    means[..., 0] -= np.multiply(my, s, out=tmp)
    means[..., 0] += origin_xy[0]
    np.multiply(mx, s, out=means[..., 1])
    means[..., 1] += np.multiply(my, c, out=tmp)
    means[..., 1] += origin_xy[1]
    var = gmm.log_sigmas.astype(np.float64)  # (..., F, 2): log sigmas -> sigmas -> variances
    np.exp(var, out=var)
    ab = np.multiply(gmm.rho, var[..., 0], out=mx)  # the covariance sigma_x sigma_y rho
    ab *= var[..., 1]
    np.square(var, out=var)
    a2, b2 = var[..., 0], var[..., 1]
    out = np.empty_like(var)  # (sxx, syy), then their half logs
    sxx, syy = out[..., 0], out[..., 1]
    np.multiply(a2, c * c, out=sxx)
    sxx += np.multiply(b2, s * s, out=tmp)
    sxx -= np.multiply(ab, 2.0 * c * s, out=tmp)
    np.multiply(a2, s * s, out=syy)
    syy += np.multiply(b2, c * c, out=tmp)
    syy += np.multiply(ab, 2.0 * c * s, out=tmp)
    rho = np.subtract(a2, b2, out=my)  # sxy = c s (a2 - b2) + (c^2 - s^2) ab
    rho *= c * s
    rho += np.multiply(ab, c * c - s * s, out=tmp)
    np.multiply(sxx, syy, out=tmp)
    np.sqrt(tmp, out=tmp)
    rho /= tmp
    np.clip(rho, -RHO_LIMIT, RHO_LIMIT, out=rho)
    np.log(out, out=out)
    out *= 0.5
    return TrajectoryGMM(gmm.logits.astype(np.float64), means, out, rho)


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
