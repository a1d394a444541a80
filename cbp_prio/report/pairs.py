"""Per-(scene, query, target) interactivity scores and errors: the one scoring path of ``report`` and ``mine``.

For a scene with ground truth, `score_scene` encodes it once (ONNX `Predictor`), then:

1. queries: vehicles whose whole future is known, nearest the ego first, at most
   ``PairConfig.max_queries`` (data ending before the model's horizon, like Argoverse 2 at 6 s:
   known over the data's horizon, the query continued at constant velocity past it,
   `cbp_prio.metrics.extend_constant_velocity`); targets: vehicles with at least one valid future step;
2. one marginal query-head call predicting the scene's prediction set (the ``max_targets`` nearest
   targets plus the queries) gives each query agent's marginal; its top-6 modes and renormalised
   probabilities are the MI queries (`cbp_prio.interactivity.query_modes`' convention);
3. per query agent A, one query-head call predicting the ``max_targets`` nearest targets B != A with
   rows ``[marginal, A follows mode 1..6, A follows its ground truth]``. All rows predict the same
   set (A excluded, as in training), so every difference between rows is the effect of the query:

   - ``mi``: ``sum_q w_q KL[p(S^B | s^A_q) || p(S^B)]`` (paper Eq. 3 / Method), nats;
   - ``kl_gt``: ``KL[p(S^B | s^A_gt) || p(S^B)]``, the divergence given A's ground truth, nats;
   - ``wade_marginal``, ``wade_conditional`` (wADE^6 of B vs its ground truth, m) and
     ``delta_wade = wade_marginal - wade_conditional`` (paper Results, > 0: conditioning helped);
   - ``minade_*`` and ``delta_ll`` (paper Eq. 1) beside them.

KL/MI use `cbp_prio.interactivity`'s default estimator with a generator seeded from the config seed
and the scene key, so a pair scores the same in ``report`` and ``mine`` and across runs.

Geometry columns (current time, ego frame) support the correlated-not-causal rule
(`correlated_rule`): both agents on a signalised lane (traffic light RED, YELLOW or GREEN), their
headings parallel, laterally offset by one or more lane widths (so not leader and follower), and
both changing speed in the same direction in the ground truth. Such pairs move together because of
the light, not (necessarily) because of each other, which the CBP model cannot tell apart.

Shapes: A agents kept (ego first), T targets predicted, Q queries, K modes, F future steps.
"""

from __future__ import annotations

import csv
import math
import os
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio import metrics
from cbp_prio.array_types import NDArrayBool, NDArrayFloat64, NDArrayInt
from cbp_prio.config import TOP_MODES, AgentType, TrafficLightState
from cbp_prio.features import SceneFeatures
from cbp_prio.geometry import wrap_angle
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.interactivity import DEFAULT_ESTIMATOR, DEFAULT_NUM_SAMPLES, kl_matrix, mutual_information
from cbp_prio.runtime import EncodedScene, ModeQueries, Predictor, Queries
from cbp_prio.scene import Scene

SIGNALISED: Final = frozenset({int(TrafficLightState.GREEN), int(TrafficLightState.YELLOW), int(TrafficLightState.RED)})
"""Traffic-light states that count as "on a signalised lane"."""

COLUMNS: Final[Mapping[str, str]] = {
    "scene": "str",  # "<shard file>:<index in shard>", or a name for single scenes
    "shard": "str",
    "scene_index": "int",
    "query_id": "int",
    "target_id": "int",
    "query_rank": "int",  # 0 = the query nearest the ego (the ego itself when its future is known)
    "query_is_ego": "bool",
    "mi": "float",  # nats
    "kl_gt": "float",  # nats
    "wade_marginal": "float",  # m
    "wade_conditional": "float",  # m
    "delta_wade": "float",  # m
    "minade_marginal": "float",  # m
    "minade_conditional": "float",  # m
    "delta_ll": "float",  # nats
    "distance_m": "float",
    "lateral_m": "float",  # target's offset left of the query's heading
    "longitudinal_m": "float",  # target's offset ahead of the query
    "heading_diff_deg": "float",
    "final_heading_diff_deg": "float",  # ground truth: between the directions of travel in the last second
    "query_in_junction": "bool",  # on a junction lane piece now
    "target_in_junction": "bool",
    "query_signal": "int",  # TrafficLightState of the query's lane
    "target_signal": "int",
    "query_speed_change_mps": "float",  # ground truth: speed over the last second of the future minus now
    "target_speed_change_mps": "float",
    "correlated_rule": "bool",
}
"""Columns of a `PairTable` and their types (units in the comments)."""


@dataclass(frozen=True)
class PairConfig:
    """Knobs of the pair scoring (defaults per the paper and the training setup).

    Attributes:
        max_queries: query agents per scene, nearest the ego first.
        max_targets: targets predicted per call (the paper and training predict the 20 nearest).
        top_modes: query marginal modes used for MI (6).
        num_samples: samples per KL estimate.
        estimator: KL estimator (`cbp_prio.interactivity.ESTIMATORS`).
        seed: base seed of the KL estimates (combined with the scene key).
        lane_match_m: an agent is on a lane piece whose centreline passes within this distance.
        lane_heading_deg: ... and whose direction there is within this angle of its heading.
        parallel_deg: correlated rule: headings within this angle.
        lateral_min_m: correlated rule: lateral offset at least this (another lane) ...
        lateral_max_m: ... and at most this (a neighbouring lane, not across the junction).
        longitudinal_max_m: correlated rule: at most this far ahead of / behind each other.
        speed_change_mps: correlated rule: both ground-truth speed changes at least this, same sign.
    """

    max_queries: int = 6
    max_targets: int = 20
    top_modes: int = TOP_MODES
    num_samples: int = DEFAULT_NUM_SAMPLES
    estimator: str = DEFAULT_ESTIMATOR
    seed: int = 0
    lane_match_m: float = 2.5
    lane_heading_deg: float = 45.0
    parallel_deg: float = 20.0
    lateral_min_m: float = 2.0
    lateral_max_m: float = 12.0
    longitudinal_max_m: float = 30.0
    speed_change_mps: float = 1.0

    def rule_text(self) -> str:
        """The correlated-not-causal rule in words (for the page).

        Returns:
            One sentence.
        """
        return (
            "both agents on a signalised approach lane (traffic light red, yellow or green, not inside the "
            f"junction; lane centreline within {self.lane_match_m:g} m and direction within "
            f"{self.lane_heading_deg:g} deg of the heading), headings within {self.parallel_deg:g} deg now and "
            f"in the last second of the ground truth, side by side in parallel lanes (lateral offset "
            f"{self.lateral_min_m:g}-{self.lateral_max_m:g} m, at most {self.longitudinal_max_m:g} m ahead or "
            f"behind: not leader and follower), and both ground-truth speeds changing by at least "
            f"{self.speed_change_mps:g} m/s in the same direction (speed over the last second of the 8 s "
            "future vs now); among those, the pair with the highest MI"
        )


# ---------------------------------------------------------------------- the table
@dataclass(frozen=True, eq=False)
class PairTable:
    """Columns (`COLUMNS`) of M scored pairs, as numpy arrays of equal length.

    Attributes:
        columns: name -> (M,) array.
    """

    columns: Mapping[str, np.ndarray]

    def __post_init__(self) -> None:
        missing = set(COLUMNS) - set(self.columns)
        if missing:
            raise ValueError(f"PairTable: missing columns {sorted(missing)}")
        lengths = {len(v) for v in self.columns.values()}
        if len(lengths) > 1:
            raise ValueError(f"PairTable: columns differ in length {sorted(lengths)}")

    def __len__(self) -> int:
        return len(next(iter(self.columns.values())))

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    @staticmethod
    def empty() -> PairTable:
        """A table without rows.

        Returns:
            The empty table.
        """
        return PairTable({k: np.zeros(0, dtype=_dtype(t)) for k, t in COLUMNS.items()})

    @staticmethod
    def concat(tables: Sequence[PairTable]) -> PairTable:
        """Rows of several tables, in order.

        Args:
            tables: the tables.

        Returns:
            One table.
        """
        if not tables:
            return PairTable.empty()
        return PairTable({k: np.concatenate([np.asarray(t[k]) for t in tables]) for k in COLUMNS})

    def take(self, index: NDArrayInt | NDArrayBool) -> PairTable:
        """Some rows.

        Args:
            index: (M',) row indices or an (M,) mask.

        Returns:
            The selected rows.
        """
        return PairTable({k: np.asarray(v)[index] for k, v in self.columns.items()})

    def sorted_by(self, column: str, descending: bool = True) -> PairTable:
        """Rows sorted by a numeric column (NaN last), ties kept in order.

        Args:
            column: a numeric column name.
            descending: largest first.

        Returns:
            The sorted table.
        """
        v = np.asarray(self.columns[column], dtype=np.float64)
        key = np.where(np.isnan(v), -np.inf if descending else np.inf, v)
        order = np.argsort(-key if descending else key, kind="stable")
        return self.take(order)

    def row(self, i: int) -> dict[str, Any]:
        """One row as plain Python values.

        Args:
            i: row index.

        Returns:
            Column name -> value.
        """
        return {k: _py(np.asarray(v)[i]) for k, v in self.columns.items()}

    def csv_text(self, extra: Mapping[str, np.ndarray] | None = None) -> str:
        """The table as CSV text (header = `COLUMNS`, then any extra columns).

        Args:
            extra: more (M,) columns appended on the right (e.g. ranks).

        Returns:
            The CSV text.
        """
        import io

        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        more = dict(extra or {})
        w.writerow(list(COLUMNS) + list(more))
        cols = [np.asarray(self.columns[k]) for k in COLUMNS] + [np.asarray(v) for v in more.values()]
        for i in range(len(self)):
            w.writerow([_fmt(c[i]) for c in cols])
        return buf.getvalue()

    def write_csv(self, path: str | os.PathLike[str], extra: Mapping[str, np.ndarray] | None = None) -> Path:
        """Write the table as CSV atomically (gzip-compressed when the name ends in ``.gz``).

        Args:
            path: destination.
            extra: more (M,) columns appended on the right.

        Returns:
            The path written.
        """
        import gzip

        from cbp_prio.io_utils import write_bytes_atomic

        data = self.csv_text(extra).encode()
        if str(path).endswith(".gz"):
            data = gzip.compress(data, mtime=0)
        return write_bytes_atomic(path, data)

    @staticmethod
    def read_csv(path: str | os.PathLike[str]) -> PairTable:
        """Read a table written by `write_csv`.

        Args:
            path: the CSV file (``.gz``: gzip-compressed).

        Returns:
            The table (extra columns are ignored).

        Raises:
            ValueError: the header lacks a column of `COLUMNS`.
        """
        import gzip
        import io

        raw_bytes = Path(path).read_bytes()
        if str(path).endswith(".gz"):
            raw_bytes = gzip.decompress(raw_bytes)
        with io.StringIO(raw_bytes.decode()) as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames or []
            missing = set(COLUMNS) - set(header)
            if missing:
                raise ValueError(f"{path}: not a pairs CSV (missing columns {sorted(missing)})")
            rows = list(reader)
        out: dict[str, np.ndarray] = {}
        for k, t in COLUMNS.items():
            raw = [r[k] for r in rows]
            if t == "str":
                out[k] = np.array(raw, dtype=object)
            elif t == "bool":
                out[k] = np.array([s.strip().lower() in ("1", "true") for s in raw], dtype=bool)
            elif t == "int":
                out[k] = np.array([int(s) for s in raw], dtype=np.int64)
            else:
                out[k] = np.array([float(s) if s not in ("", "nan") else math.nan for s in raw], dtype=np.float64)
        return PairTable(out)


def _dtype(kind: str) -> Any:
    return {"str": object, "int": np.int64, "float": np.float64, "bool": bool}[kind]


def _py(value: Any) -> Any:
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def _fmt(value: Any) -> str:
    if isinstance(value, bool | np.bool_):
        return "1" if value else "0"
    if isinstance(value, float | np.floating):
        return "nan" if not np.isfinite(value) else f"{float(value):.6g}"
    return str(value)


# ---------------------------------------------------------------------- scenes
@dataclass(frozen=True)
class SceneRef:
    """Where a scene comes from: a shard file of a data folder and its position there.

    Attributes:
        shard: shard file name (e.g. ``shard-00000.npz``), or a label for a single scene.
        index: scene number inside the shard.
    """

    shard: str
    index: int

    @property
    def key(self) -> str:
        """``"<shard>:<index>"``, the ``scene`` column of a `PairTable`."""
        return f"{self.shard}:{self.index}"


def spread_indices(num_scenes: Sequence[int], max_scenes: int | None) -> list[NDArrayInt]:
    """Which scenes of each shard to use: all, or ``max_scenes`` spread evenly over shards and within each.

    Shards of a generated data folder each come from one network kind and scenes inside a shard are
    consecutive cuts of one simulation, so taking the first scenes would see one network only.

    Args:
        num_scenes: scenes in each shard, in order.
        max_scenes: total scenes wanted (None = all).

    Returns:
        Per shard, the sorted scene indices to read.
    """
    counts = [int(n) for n in num_scenes]
    if max_scenes is None or max_scenes >= sum(counts):
        return [np.arange(n, dtype=np.int64) for n in counts]
    quota = [0] * len(counts)
    left = max(int(max_scenes), 0)
    while left > 0:  # round-robin over shards that still have scenes
        progressed = False
        for i, n in enumerate(counts):
            if left and quota[i] < n:
                quota[i] += 1
                left -= 1
                progressed = True
        if not progressed:
            break
    out = []
    for n, q in zip(counts, quota, strict=True):
        if q == 0:
            out.append(np.zeros(0, dtype=np.int64))
        else:
            out.append(np.unique(np.floor((np.arange(q) + 0.5) * n / q).astype(np.int64)))
    return out


def iter_scene_refs(
    data_dir: str | os.PathLike[str], shards: Sequence[int] | None = None, max_scenes: int | None = None
) -> tuple[int, Iterator[tuple[SceneRef, Scene]]]:
    """The scenes of a data folder to score, with their references.

    Args:
        data_dir: a sharded data folder (`cbp_prio.sources.shards`).
        shards: positions in the index of the shards to read (None = all).
        max_scenes: spread this many scenes over the chosen shards (`spread_indices`); None = all.

    Returns:
        The number of scenes that will be yielded, and an iterator of ``(ref, scene)`` reading one
        shard at a time.

    Raises:
        cbp_prio.sources.shards.ShardError: missing or corrupt index.
        IndexError: a shard position is out of range.
    """
    from cbp_prio.sources.shards import load_index, read_shard

    root = Path(data_dir)
    records = load_index(root)["shards"]
    chosen = list(range(len(records))) if shards is None else [int(s) for s in shards]
    for s in chosen:
        if not 0 <= s < len(records):
            raise IndexError(f"--shards: shard {s} out of range ({len(records)} shards in {root})")
    picks = spread_indices([int(records[s]["num_scenes"]) for s in chosen], max_scenes)
    total = int(sum(p.size for p in picks))

    def scenes() -> Iterator[tuple[SceneRef, Scene]]:
        for s, idx in zip(chosen, picks, strict=True):
            if idx.size == 0:
                continue
            name = str(records[s]["file"])
            loaded = read_shard(root / name)
            for i in idx.tolist():
                yield SceneRef(name, int(i)), loaded[i]

    return total, scenes()


def load_ref(data_dir: str | os.PathLike[str], ref: SceneRef | str) -> Scene:
    """Read one scene by reference.

    Args:
        data_dir: the data folder.
        ref: a `SceneRef` or its key ``"<shard>:<index>"``.

    Returns:
        The scene.
    """
    from cbp_prio.sources.shards import read_shard

    r = parse_key(ref) if isinstance(ref, str) else ref
    return read_shard(Path(data_dir) / r.shard)[r.index]


def parse_key(key: str) -> SceneRef:
    """Inverse of `SceneRef.key`.

    Args:
        key: ``"<shard>:<index>"``.

    Returns:
        The reference.
    """
    shard, _, index = str(key).rpartition(":")
    return SceneRef(shard, int(index))


# ---------------------------------------------------------------------- geometry
def lane_signals(
    scene: Scene, features: SceneFeatures, config: PairConfig
) -> tuple[NDArrayInt, NDArrayInt, NDArrayBool]:
    """The lane piece each kept agent drives on, its traffic-light state and whether it is a junction lane.

    Args:
        scene: the scene (world frame, with ``lane_tl_state`` when known).
        features: its features (kept agents, ego first).
        config: lane matching thresholds.

    Returns:
        (A,) lane index (-1 = none matched), (A,) `TrafficLightState` of that lane (NONE if none) and
        (A,) whether that lane lies inside a junction (False if none or unknown).
    """
    A = features.num_agents
    lane = np.full(A, -1, dtype=np.int64)
    signal = np.zeros(A, dtype=np.int64)
    junction = np.zeros(A, dtype=bool)
    if scene.num_lanes == 0:
        return lane, signal, junction
    kept = features.agent_index
    xy = np.asarray(scene.current_xy[kept], dtype=np.float64)  # (A, 2)
    heading = np.asarray(scene.history_heading[kept, -1], dtype=np.float64)
    pts = np.asarray(scene.lane_xy, dtype=np.float64)  # (L, P, 2)
    a, b = pts[:, :-1], pts[:, 1:]
    seg_ok = scene.lane_valid[:, :-1] & scene.lane_valid[:, 1:]  # (L, P-1)
    ab = b - a
    length2 = np.maximum((ab * ab).sum(-1), 1e-9)
    rel = xy[:, None, None, :] - a[None]  # (A, L, P-1, 2)
    t = np.clip((rel * ab[None]).sum(-1) / length2[None], 0.0, 1.0)
    d = np.linalg.norm(rel - t[..., None] * ab[None], axis=-1)  # (A, L, P-1)
    seg_dir = np.arctan2(ab[..., 1], ab[..., 0])  # (L, P-1)
    diff = np.abs(wrap_angle(seg_dir[None] - heading[:, None, None]))
    ok = seg_ok[None] & (d <= config.lane_match_m) & (diff <= math.radians(config.lane_heading_deg))
    d = np.where(ok, d, np.inf).min(axis=-1)  # (A, L)
    best = np.argmin(d, axis=-1)
    matched = np.isfinite(d[np.arange(A), best])
    lane[matched] = best[matched]
    if scene.lane_tl_state is not None:
        signal[matched] = scene.lane_tl_state[best[matched]]
    if scene.lane_is_intersection is not None:
        junction[matched] = scene.lane_is_intersection[best[matched]]
    return lane, signal, junction


def future_motion(
    features: SceneFeatures, dt_s: float, window_steps: int = 5, min_move_m: float = 0.5
) -> tuple[NDArrayFloat64, NDArrayFloat64]:
    """Ground-truth speed change and final direction of travel of every kept agent.

    Args:
        features: features with ground truth (ego frame).
        dt_s: step length.
        window_steps: steps of the final window (5 = the last second at 5 Hz).
        min_move_m: below this displacement in the window the direction is undefined.

    Returns:
        (A,) speed over the last ``window_steps`` of the known future minus the current speed [m/s]
        and (A,) direction of that displacement [rad, ego frame]; NaN where fewer than
        ``window_steps + 1`` future steps are valid (direction also where the agent barely moves).
    """
    A = features.num_agents
    out = np.full(A, np.nan)
    direction = np.full(A, np.nan)
    if features.future_xy is None or features.future_valid is None:
        return out, direction
    fut = features.future_xy.astype(np.float64)
    valid = features.future_valid
    for i in range(A):
        idx = np.flatnonzero(valid[i])
        if idx.size < window_steps + 1:
            continue
        j1, j0 = idx[-1], idx[-1 - window_steps]
        move = fut[i, j1] - fut[i, j0]
        dist = float(np.linalg.norm(move))
        out[i] = dist / ((j1 - j0) * dt_s) - float(features.agent_speed_mps[i])
        if dist >= min_move_m:
            direction[i] = math.atan2(move[1], move[0])
    return out, direction


def correlated_rule(columns: Mapping[str, np.ndarray], config: PairConfig) -> NDArrayBool:
    """The correlated-not-causal flag (see the module docstring and `PairConfig.rule_text`).

    Args:
        columns: pair columns with the geometry fields of `COLUMNS`.
        config: the thresholds.

    Returns:
        (M,) bool.
    """
    qs = np.asarray(columns["query_signal"])
    ts = np.asarray(columns["target_signal"])
    on_signal = np.isin(qs, list(SIGNALISED)) & np.isin(ts, list(SIGNALISED))
    on_signal &= ~np.asarray(columns["query_in_junction"], dtype=bool)
    on_signal &= ~np.asarray(columns["target_in_junction"], dtype=bool)
    lateral = np.abs(np.asarray(columns["lateral_m"], dtype=np.float64))
    longitudinal = np.abs(np.asarray(columns["longitudinal_m"], dtype=np.float64))
    parallel = np.abs(np.asarray(columns["heading_diff_deg"], dtype=np.float64)) <= config.parallel_deg
    final = np.abs(np.asarray(columns["final_heading_diff_deg"], dtype=np.float64))
    parallel &= np.isnan(final) | (final <= config.parallel_deg)  # NaN: one of them (nearly) stopped
    offset = (lateral >= config.lateral_min_m) & (lateral <= config.lateral_max_m)
    offset &= longitudinal <= config.longitudinal_max_m
    dq = np.asarray(columns["query_speed_change_mps"], dtype=np.float64)
    dt = np.asarray(columns["target_speed_change_mps"], dtype=np.float64)
    with np.errstate(invalid="ignore"):
        together = (np.sign(dq) == np.sign(dt)) & (np.abs(dq) >= config.speed_change_mps)
        together &= np.abs(dt) >= config.speed_change_mps
    return np.asarray(on_signal & parallel & offset & together, dtype=bool)


# ---------------------------------------------------------------------- scoring
def scene_rng(config: PairConfig, key: str) -> np.random.Generator:
    """The generator of a scene's KL estimates (same scene key and seed -> same draws).

    Args:
        config: supplies the seed.
        key: the scene key.

    Returns:
        A fresh generator.
    """
    return np.random.default_rng([int(config.seed), zlib.crc32(key.encode())])


@dataclass(frozen=True)
class SceneAgents:
    """Which kept agents (agent-axis indices, nearest the ego first) a scene's scoring uses.

    Attributes:
        queries: (Q,) query agents: vehicles with a fully known future.
        targets: (T',) every vehicle with at least one valid future step.
        predicted: (N,) the marginal call's prediction set: nearest targets plus the queries.
    """

    queries: NDArrayInt
    targets: NDArrayInt
    predicted: NDArrayInt

    def targets_of(self, query: int, max_targets: int) -> NDArrayInt:
        """Targets predicted with a query agent: the nearest ``max_targets`` others.

        Args:
            query: the query's agent index.
            max_targets: cap.

        Returns:
            (T,) agent indices.
        """
        return self.targets[self.targets != query][:max_targets]


def scene_agents(features: SceneFeatures, config: PairConfig, horizon: int | None = None) -> SceneAgents:
    """Queries and targets of a scene (see the module docstring).

    Args:
        features: features with ground truth.
        config: caps.
        horizon: future steps the data holds (None: all F); queries are known over these
            (Argoverse 2 ends at 6 s of the model's 8 s).

    Returns:
        The agent sets (empty when the scene has no ground truth).
    """
    empty = np.zeros(0, dtype=np.int64)
    if features.future_valid is None:
        return SceneAgents(empty, empty, empty)
    vehicle = features.agent_type == int(AgentType.VEHICLE)
    targets = np.flatnonzero(vehicle & features.future_valid.any(axis=1)).astype(np.int64)
    known = features.future_valid[:, :horizon].all(axis=1)
    queries = np.flatnonzero(vehicle & known)[: config.max_queries].astype(np.int64)
    predicted = np.union1d(targets[: config.max_targets], queries).astype(np.int64)
    return SceneAgents(queries, targets, predicted)


def score_scene(
    predictor: Predictor,
    scene: Scene,
    ref: SceneRef,
    config: PairConfig = PairConfig(),
    encoded: EncodedScene | None = None,
) -> PairTable:
    """Score every (query, target) vehicle pair of one scene (see the module docstring).

    Args:
        predictor: the ONNX model.
        scene: a scene with ground-truth futures.
        ref: where it comes from (written to the ``scene``/``shard``/``scene_index`` columns).
        config: the scoring knobs.
        encoded: the scene's encoding if already computed.

    Returns:
        Its pairs (possibly none: no ground truth, no query vehicle or no other target vehicle).
    """
    enc = predictor.encode(scene) if encoded is None else encoded
    f = enc.features
    F = predictor.future_steps
    horizon = F if scene.future_xy is None else min(F, scene.future_xy.shape[1])
    agents = scene_agents(f, config, horizon)
    if agents.queries.size == 0 or agents.targets.size < 2 or f.future_xy is None or f.future_valid is None:
        return PairTable.empty()
    rng = scene_rng(config, ref.key)
    marginal_all = predictor.marginal(enc, agents.predicted)
    lane, signal, junction = lane_signals(scene, f, config)
    speed_change, final_dir = future_motion(f, float(predictor.feature_config.dt_s))
    xy = f.agent_xy.astype(np.float64)
    heading = f.agent_heading.astype(np.float64)
    fut = metrics.extend_constant_velocity(f.future_xy, horizon, float(predictor.feature_config.dt_s))
    rows: list[dict[str, np.ndarray]] = []
    for rank, q in enumerate(agents.queries.tolist()):
        tgt = agents.targets_of(q, config.max_targets)
        if tgt.size == 0:
            continue
        col = int(np.searchsorted(agents.predicted, q))
        modes = ModeQueries.of(marginal_all[col], q, config.top_modes)
        nq = modes.xy.shape[0]
        out = predictor.conditional_and_marginal(enc, q, np.concatenate([modes.xy, fut[q][None]]), tgt)
        marg, conds, given_gt = out.marginal, out.conditional[:nq], out.conditional[nq]
        mi = mutual_information(modes.weights, conds, marg, config.num_samples, rng, config.estimator)
        kl = kl_matrix(given_gt.reshape((1, tgt.size)), marg, config.num_samples, rng, config.estimator)[0]
        truth, valid = fut[tgt], f.future_valid[tgt]
        wm = metrics.weighted_ade(marg, truth, valid, config.top_modes)
        wc = metrics.weighted_ade(given_gt, truth, valid, config.top_modes)
        ma = metrics.min_ade(marg, truth, valid, config.top_modes)
        mc = metrics.min_ade(given_gt, truth, valid, config.top_modes)
        dll = given_gt.log_prob(truth, valid) - marg.log_prob(truth, valid)
        rel = xy[tgt] - xy[q]
        c, s = math.cos(heading[q]), math.sin(heading[q])
        rows.append(
            {
                "query_id": np.full(tgt.size, enc.ids[q], dtype=np.int64),
                "target_id": enc.ids[tgt].astype(np.int64),
                "query_rank": np.full(tgt.size, rank, dtype=np.int64),
                "query_is_ego": np.full(tgt.size, q == 0, dtype=bool),
                "mi": np.asarray(mi, dtype=np.float64),
                "kl_gt": np.asarray(kl, dtype=np.float64),
                "wade_marginal": wm,
                "wade_conditional": wc,
                "delta_wade": wm - wc,
                "minade_marginal": ma,
                "minade_conditional": mc,
                "delta_ll": np.asarray(dll, dtype=np.float64),
                "distance_m": np.linalg.norm(rel, axis=-1),
                "lateral_m": -s * rel[:, 0] + c * rel[:, 1],
                "longitudinal_m": c * rel[:, 0] + s * rel[:, 1],
                "heading_diff_deg": np.degrees(wrap_angle(heading[tgt] - heading[q])),
                "final_heading_diff_deg": np.degrees(wrap_angle(final_dir[tgt] - final_dir[q])),
                "query_in_junction": np.full(tgt.size, junction[q], dtype=bool),
                "target_in_junction": junction[tgt].astype(bool),
                "query_signal": np.full(tgt.size, signal[q], dtype=np.int64),
                "target_signal": signal[tgt].astype(np.int64),
                "query_speed_change_mps": np.full(tgt.size, speed_change[q]),
                "target_speed_change_mps": speed_change[tgt],
                "_same_lane": (lane[tgt] == lane[q]) & (lane[q] >= 0),
            }
        )
    if not rows:
        return PairTable.empty()
    cols: dict[str, np.ndarray] = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    same_lane = cols.pop("_same_lane")
    m = len(cols["mi"])
    cols["scene"] = np.full(m, ref.key, dtype=object)
    cols["shard"] = np.full(m, ref.shard, dtype=object)
    cols["scene_index"] = np.full(m, ref.index, dtype=np.int64)
    cols["correlated_rule"] = correlated_rule(cols, config) & ~same_lane
    return PairTable({k: cols[k] for k in COLUMNS})


@dataclass(frozen=True, eq=False)
class PairPrediction:
    """World-frame predictions of one pair, for drawing (`pair_prediction`).

    Attributes:
        marginal: the target's marginal, batch shape ().
        conditional: the target's prediction given the query's ground truth, batch shape ().
        query_future: (F, 2) the query's ground-truth future (world frame).
        query_marginal: the query agent's marginal, batch shape ().
    """

    marginal: TrajectoryGMM
    conditional: TrajectoryGMM
    query_future: NDArrayFloat64
    query_marginal: TrajectoryGMM


def pair_prediction(
    predictor: Predictor, scene: Scene, query_id: int, target_id: int, config: PairConfig = PairConfig()
) -> PairPrediction:
    """Re-predict one scored pair with the same prediction sets as `score_scene`, in the world frame.

    Args:
        predictor: the ONNX model.
        scene: the pair's scene.
        query_id: scene id of the query agent.
        target_id: scene id of the target agent.
        config: the scoring knobs (prediction-set caps).

    Returns:
        The target's marginal and conditional predictions and the query's future and marginal.

    Raises:
        ValueError: the pair is not one `score_scene` would score.
    """
    enc = predictor.encode(scene)
    f = enc.features
    F = predictor.future_steps
    horizon = F if scene.future_xy is None else min(F, scene.future_xy.shape[1])
    agents = scene_agents(f, config, horizon)
    q = int(enc.indices_of([query_id])[0])
    if q not in set(agents.queries.tolist()) or f.future_xy is None:
        raise ValueError(f"agent {query_id} is not a query agent of this scene")
    tgt = agents.targets_of(q, config.max_targets)
    ids = enc.ids[tgt]
    if target_id not in set(ids.tolist()):
        raise ValueError(f"agent {target_id} is not predicted with query {query_id}")
    dt_s = float(predictor.feature_config.dt_s)
    world_future = enc.frame.to_world(metrics.extend_constant_velocity(f.future_xy[q], horizon, dt_s))
    queries = Queries(
        np.stack([np.zeros_like(world_future), world_future]),
        np.array([query_id, query_id], dtype=np.int64),
        is_marginal=np.array([True, False]),
    )
    out = predictor.predict(enc, queries, ids)
    col = int(np.flatnonzero(ids == target_id)[0])
    qm = predictor.predict(enc, None, enc.ids[agents.predicted])[0]
    q_col = int(np.searchsorted(agents.predicted, q))
    return PairPrediction(out[0, col], out[1, col], np.asarray(world_future), qm[q_col])
