"""Waymo Open Motion ``Scenario`` records as `Scene` objects.

A WOMD ``scenario/`` file is a TFRecord file (`cbp_prio.sources.womd.tfrecord`) of serialised
``Scenario`` messages (`cbp_prio.sources.womd.schema`). `scenario_to_scene` turns one into a
`WomdScenario` (the `Scene` plus the record's metadata):

- 10 Hz states are subsampled to the model rate (every 2nd step at 5 Hz) aligned so that
  ``current_time_index`` is the last history step: history = current - (H-1)*2, ..., current
  (steps before the record start are invalid); future = current + 2, ..., current + 2F, as far as
  the record goes (a record that ends early, e.g. at 6 s, leaves the later steps invalid);
- the agents are the tracks with a valid state at one of the sampled history steps, in track
  order; ids are the track ids (int32, unique per scenario); ``sdc_track_index`` is the ego;
- object types are the Waymo enum itself (`cbp_prio.config.AgentType`); ``TYPE_UNSET`` is an
  error (the upstream schema calls it one); sizes are length/width at the current step (the last
  valid history step for agents not seen at the current step);
- lane centre lines (``MapFeature.lane``) of the types in ``lane_types`` (default: all but bike
  lanes) are cut into pieces of at most ``lane_segment_m`` with ``lane_points`` points each
  (`cbp_prio.geometry.resample_polyline`), those within ``map_radius_m`` (200 m) of the ego's
  current position; a lane with neither left nor right boundaries is in an
  intersection (``lane_is_intersection``); road lines, road edges and crosswalks are not read (the
  `Scene` has no field for them);
- traffic signals at the current step (``dynamic_map_states[current_time_index]``) give each lane
  piece its `TrafficLightState`: stop / arrow stop / flashing stop -> RED, caution / arrow caution
  / flashing caution -> YELLOW, go / arrow go -> GREEN, unknown or no signal -> NONE;
- ``tracks_to_predict`` (with difficulty) and ``objects_of_interest`` are kept as agent ids in the
  `WomdScenario`, not in the `Scene`.

protobuf and google-crc32c (the ``womd`` extra) are imported only when a record is read.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np

from cbp_prio.array_types import NDArrayFloat64, NDArrayInt
from cbp_prio.config import AgentType, FeatureConfig, TrafficLightState
from cbp_prio.geometry import resample_polyline
from cbp_prio.scene import Scene, SceneError
from cbp_prio.sources.womd.schema import LaneType, ObjectType, SignalState, message_classes
from cbp_prio.sources.womd.tfrecord import RecordError, read_records

WOMD_STEP_HZ: Final = 10
"""Sampling rate of WOMD tracks."""
WOMD_TIMESTAMP_TOLERANCE_S: Final = 1e-3
"""Largest deviation of a timestamp step from 1/10 s accepted."""
WOMD_MAP_RADIUS_M: Final = 200.0
"""Lane pieces with no point within this distance of the ego's current position are not read (WOMD maps
span kilometres; the features keep lanes within `FeatureConfig.lane_radius_m`, 80 m by default)."""
DEFAULT_LANE_TYPES: Final = frozenset({LaneType.UNDEFINED, LaneType.FREEWAY, LaneType.SURFACE_STREET})
"""Lane types read by default (bike lanes are left out: the model predicts road traffic)."""
SIGNAL_TO_TL_STATE: Final[Mapping[SignalState, TrafficLightState]] = {
    SignalState.UNKNOWN: TrafficLightState.NONE,
    SignalState.ARROW_STOP: TrafficLightState.RED,
    SignalState.ARROW_CAUTION: TrafficLightState.YELLOW,
    SignalState.ARROW_GO: TrafficLightState.GREEN,
    SignalState.STOP: TrafficLightState.RED,
    SignalState.CAUTION: TrafficLightState.YELLOW,
    SignalState.GO: TrafficLightState.GREEN,
    SignalState.FLASHING_STOP: TrafficLightState.RED,
    SignalState.FLASHING_CAUTION: TrafficLightState.YELLOW,
}
"""WOMD signal state of a lane -> the package's `TrafficLightState`."""
ErrorPolicy = Literal["raise", "skip"]


@dataclass(frozen=True, eq=False)
class WomdScenario:
    """One WOMD record as a scene plus the record's metadata.

    Attributes:
        scene: the scene (ego = the SDC).
        scenario_id: ``Scenario.scenario_id``.
        source: the TFRecord file.
        record_index: position of the record in the file (0-based).
        tracks_to_predict: (T,) int64 agent ids the WOMD challenge scores.
        difficulty: (T,) int64 their ``DifficultyLevel``.
        objects_of_interest: (I,) int64 agent ids of the interactive pair (may be empty).
        record_steps: number of 10 Hz steps in the record (91 for a full 9.1 s scenario).
    """

    scene: Scene
    scenario_id: str
    source: Path
    record_index: int
    tracks_to_predict: NDArrayInt
    difficulty: NDArrayInt
    objects_of_interest: NDArrayInt
    record_steps: int

    def metadata(self) -> dict[str, Any]:
        """JSON-ready metadata (what `cbp-prio convert` keeps in the index).

        Returns:
            ``{"scenario_id", "source", "record_index", "tracks_to_predict", "difficulty",
            "objects_of_interest", "record_steps"}``.
        """
        return {
            "scenario_id": self.scenario_id,
            "source": self.source.name,
            "record_index": self.record_index,
            "tracks_to_predict": [int(i) for i in self.tracks_to_predict],
            "difficulty": [int(d) for d in self.difficulty],
            "objects_of_interest": [int(i) for i in self.objects_of_interest],
            "record_steps": self.record_steps,
        }


def _stride(config: FeatureConfig) -> int:
    stride = int(round(config.dt_s * WOMD_STEP_HZ))
    if stride < 1 or abs(stride / WOMD_STEP_HZ - config.dt_s) > 1e-9:
        raise SceneError(f"dt_s: {config.dt_s} s is not a multiple of the WOMD step {1 / WOMD_STEP_HZ} s")
    return stride


def scenario_to_scene(
    scenario: Any,
    config: FeatureConfig | None = None,
    *,
    lane_types: frozenset[LaneType] = DEFAULT_LANE_TYPES,
    map_radius_m: float | None = WOMD_MAP_RADIUS_M,
    source: str | os.PathLike[str] = "scenario",
    record_index: int = 0,
) -> WomdScenario:
    """Convert one parsed ``Scenario`` message.

    Args:
        scenario: a ``Scenario`` message (`cbp_prio.sources.womd.schema.message_classes`).
        config: feature configuration (default `FeatureConfig()`); ``dt_s`` (a multiple of 0.1 s),
            ``history_steps``, ``future_steps``, ``lane_segment_m`` and ``lane_points`` are used.
        lane_types: lane types read.
        map_radius_m: lane pieces farther than this from the ego's current position are left
            out (None: the whole map).
        source: the file, for metadata and messages.
        record_index: the record's position, for metadata and messages.

    Returns:
        The scene (A agents, H = ``config.history_steps``, F = ``config.future_steps``, L lane
        pieces) and its metadata.

    Raises:
        SceneError: the scenario is malformed (message names file, record and problem).
    """
    config = FeatureConfig() if config is None else config
    where = f"{source}: record {record_index}"
    try:
        return _convert(scenario, config, lane_types, map_radius_m, Path(source), record_index)
    except SceneError as e:
        raise SceneError(f"{where}: {e}") from e


def _convert(
    sc: Any,
    config: FeatureConfig,
    lane_types: frozenset[LaneType],
    map_radius_m: float | None,
    source: Path,
    record_index: int,
) -> WomdScenario:
    stride = _stride(config)
    times = np.asarray(sc.timestamps_seconds, dtype=np.float64)
    T = times.size
    if T == 0:
        raise SceneError("timestamps_seconds: empty")
    if T > 1 and np.abs(np.diff(times) - 1.0 / WOMD_STEP_HZ).max() > WOMD_TIMESTAMP_TOLERANCE_S:
        raise SceneError("timestamps_seconds: steps are not 0.1 s apart")
    cur = int(sc.current_time_index)
    if not 0 <= cur < T:
        raise SceneError(f"current_time_index: {cur} out of range for {T} steps")
    num_tracks = len(sc.tracks)
    if num_tracks == 0:
        raise SceneError("tracks: none")
    H, F = config.history_steps, config.future_steps
    steps = np.concatenate([cur + stride * np.arange(-(H - 1), 1), cur + stride * np.arange(1, F + 1)])
    in_record = (steps >= 0) & (steps < T)

    # (tracks, steps) arrays of the sampled states
    S = steps.size
    valid = np.zeros((num_tracks, S), dtype=bool)
    state = np.zeros((num_tracks, S, 7), dtype=np.float64)  # x, y, heading, vx, vy, length, width
    ids = np.empty(num_tracks, dtype=np.int64)
    types = np.empty(num_tracks, dtype=np.int64)
    for i, track in enumerate(sc.tracks):
        if len(track.states) != T:
            raise SceneError(f"tracks[{i}]: {len(track.states)} states for {T} timestamps")
        ids[i] = int(track.id)
        types[i] = int(track.object_type)
        for j in np.flatnonzero(in_record).tolist():
            st = track.states[int(steps[j])]
            if st.valid:
                valid[i, j] = True
                state[i, j] = (st.center_x, st.center_y, st.heading, st.velocity_x, st.velocity_y, st.length, st.width)

    sdc = int(sc.sdc_track_index)
    if not 0 <= sdc < num_tracks:
        raise SceneError(f"sdc_track_index: {sdc} out of range for {num_tracks} tracks")
    keep = np.flatnonzero(valid[:, :H].any(axis=1))
    if sdc not in keep.tolist() or not valid[sdc, H - 1]:
        raise SceneError(f"sdc_track_index: the SDC (track {sdc}) is not valid at current_time_index {cur}")
    for i in keep.tolist():
        if types[i] not in {int(t) for t in AgentType}:
            name = ObjectType(types[i]).name if types[i] in {int(t) for t in ObjectType} else str(types[i])
            raise SceneError(f"tracks[{i}]: object_type {name} (track id {ids[i]})")
    v, st = valid[keep], state[keep]
    last_hist = (H - 1) - np.argmax(v[:, :H][:, ::-1], axis=1)  # last valid history step per agent
    size_lw = st[np.arange(keep.size), last_hist, 5:7]
    if (size_lw <= 0).any():
        bad = int(keep[np.flatnonzero((size_lw <= 0).any(axis=1))[0]])
        raise SceneError(f"tracks[{bad}]: non-positive length/width {state[bad, H - 1, 5:7].tolist()}")

    ego_xy = state[sdc, H - 1, 0:2]
    lane_xy, lane_junction, lane_feature = _lanes(sc, config, lane_types, ego_xy, map_radius_m)
    tl_of_feature = _signals(sc, cur, T)
    lane_tl = np.array(
        [int(tl_of_feature.get(f, TrafficLightState.NONE)) for f in lane_feature.tolist()], dtype=np.int64
    )
    agent_ids = ids[keep]
    index_of_track = {int(t): k for k, t in enumerate(keep.tolist())}
    ttp = [r for r in sc.tracks_to_predict]
    for r in ttp:
        if not 0 <= int(r.track_index) < num_tracks:
            raise SceneError(f"tracks_to_predict: track_index {r.track_index} out of range")
    scene = Scene(
        ids=agent_ids,
        types=types[keep],
        history_xy=np.where(v[:, :H, None], st[:, :H, 0:2], 0.0),
        history_heading=np.where(v[:, :H], st[:, :H, 2], 0.0),
        history_velocity=np.where(v[:, :H, None], st[:, :H, 3:5], 0.0),
        history_valid=v[:, :H].copy(),
        size_lw=size_lw.copy(),
        ego_index=index_of_track[sdc],
        lane_xy=lane_xy,
        lane_valid=np.ones(lane_xy.shape[:2], dtype=bool),
        dt_s=float(config.dt_s),
        future_xy=np.where(v[:, H:, None], st[:, H:, 0:2], 0.0),
        future_valid=v[:, H:].copy(),
        lane_tl_state=lane_tl,
        lane_is_intersection=lane_junction,
    )
    return WomdScenario(
        scene=scene,
        scenario_id=str(sc.scenario_id),
        source=source,
        record_index=record_index,
        tracks_to_predict=np.array([ids[int(r.track_index)] for r in ttp], dtype=np.int64),
        difficulty=np.array([int(r.difficulty) for r in ttp], dtype=np.int64),
        objects_of_interest=np.array([int(i) for i in sc.objects_of_interest], dtype=np.int64),
        record_steps=T,
    )


def _lanes(
    sc: Any,
    config: FeatureConfig,
    lane_types: frozenset[LaneType],
    ego_xy: NDArrayFloat64,
    radius_m: float | None,
) -> tuple[NDArrayFloat64, np.ndarray[Any, np.dtype[np.bool_]], NDArrayInt]:
    """Lane pieces (L, P, 2) near the ego, their junction flag (L,) and the MapFeature id (L,) of each."""
    wanted = {int(t) for t in lane_types}
    pieces: list[NDArrayFloat64] = []
    junction: list[bool] = []
    feature: list[int] = []
    for feat in sc.map_features:
        if feat.WhichOneof("feature_data") != "lane" or int(feat.lane.type) not in wanted:
            continue
        lane = feat.lane
        pts = np.array([(p.x, p.y) for p in lane.polyline], dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(pts).all():
            raise SceneError(f"map_features: lane {feat.id} has a non-finite point")
        in_junction = len(lane.left_boundaries) == 0 and len(lane.right_boundaries) == 0
        rel = pts - ego_xy
        if radius_m is not None and rel.shape[0] > 0:
            # a point of a segment lies within half the segment's length of one of its ends
            half_seg = 0.5 * float(np.linalg.norm(np.diff(rel, axis=0), axis=1).max(initial=0.0))
            if float(np.hypot(rel[:, 0], rel[:, 1]).min()) > radius_m + half_seg:
                continue
        for piece in resample_polyline(rel, config.lane_segment_m, config.lane_points, within_m=radius_m):
            pieces.append(piece + ego_xy)
            junction.append(in_junction)
            feature.append(int(feat.id))
    if not pieces:
        return np.zeros((0, config.lane_points, 2)), np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64)
    return np.stack(pieces), np.array(junction, dtype=bool), np.array(feature, dtype=np.int64)


def _signals(sc: Any, cur: int, num_steps: int) -> dict[int, TrafficLightState]:
    """Traffic-light state per lane MapFeature id at the current step."""
    states = sc.dynamic_map_states
    if len(states) == 0:
        return {}
    if len(states) != num_steps:
        raise SceneError(f"dynamic_map_states: {len(states)} entries for {num_steps} timestamps")
    out: dict[int, TrafficLightState] = {}
    for ls in states[cur].lane_states:
        code = int(ls.state)
        if code not in {int(s) for s in SignalState}:
            raise SceneError(f"dynamic_map_states[{cur}]: unknown signal state {code} for lane {ls.lane}")
        out[int(ls.lane)] = SIGNAL_TO_TL_STATE[SignalState(code)]
    return out


def iter_scenarios(
    path: str | os.PathLike[str],
    config: FeatureConfig | None = None,
    errors: ErrorPolicy = "raise",
    *,
    lane_types: frozenset[LaneType] = DEFAULT_LANE_TYPES,
    map_radius_m: float | None = WOMD_MAP_RADIUS_M,
) -> Iterator[WomdScenario]:
    """The records of one WOMD TFRecord file with their metadata, in file order.

    Args:
        path: a WOMD ``scenario/`` TFRecord file.
        config: feature configuration (see `scenario_to_scene`).
        errors: ``"raise"``: a damaged or malformed record raises; ``"skip"``: it is left out (a
            warning names it) and the rest of the file is read.
        lane_types: lane types read.
        map_radius_m: lane pieces farther than this from the ego are left out (None: all).

    Yields:
        One `WomdScenario` per readable record.

    Raises:
        FileNotFoundError: the file does not exist.
        SceneError: (``errors="raise"``) a record fails its CRC, does not parse or is malformed;
            the message names the file and the record index.
    """
    import warnings

    from google.protobuf.message import DecodeError

    if errors not in ("raise", "skip"):
        raise ValueError(f"errors: expected 'raise' or 'skip', got {errors!r}")
    p = Path(path)
    scenario_cls = message_classes()["Scenario"]
    for index, record in enumerate(read_records(p)):
        try:
            if isinstance(record, RecordError):
                raise SceneError(record.message())
            try:
                msg = scenario_cls.FromString(record)
            except DecodeError as e:
                raise SceneError(f"{p}: record {index}: not a Scenario message ({e})") from e
            item = scenario_to_scene(
                msg, config, lane_types=lane_types, map_radius_m=map_radius_m, source=p, record_index=index
            )
        except SceneError as e:
            if errors == "raise":
                raise
            warnings.warn(f"skipped: {e}", stacklevel=2)
            continue
        yield item


def load_scenarios(
    path: str | os.PathLike[str], errors: ErrorPolicy = "raise", config: FeatureConfig | None = None
) -> Iterator[Scene]:
    """The scenes of one WOMD TFRecord file (see `iter_scenarios` for metadata and options).

    Args:
        path: a WOMD ``scenario/`` TFRecord file.
        errors: ``"raise"`` or ``"skip"`` damaged / malformed records.
        config: feature configuration (see `scenario_to_scene`).

    Yields:
        One scene per readable record, ego = the SDC.

    Raises:
        FileNotFoundError: the file does not exist.
        SceneError: (``errors="raise"``) a damaged record; the message names file and record index.
    """
    for item in iter_scenarios(path, config, errors):
        yield item.scene
