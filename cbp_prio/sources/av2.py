"""Argoverse 2 motion-forecasting scenarios as `Scene` objects.

A scenario folder, as published by Argoverse 2, holds ``scenario_<id>.parquet`` (one row per track
and 10 Hz timestep: 110 steps, timestep 49 is the current one, 5 s history and 6 s future) and
``log_map_archive_<id>.json`` (the local vector map). `load_scenario` turns it into a `Scene`:

- the autonomous vehicle (track ``"AV"``) is the ego;
- 10 Hz is subsampled to the model rate (every 2nd step at 5 Hz) aligned so that timestep 49 is
  the current step: history = timesteps 39, 41, ..., 49; future = 51, 53, ..., 109 (30 steps);
- an agent is kept when it has a usable row at one of the sampled history steps; validity of a
  step is the presence of a usable row, one whose position, heading and velocity are finite and
  within the `cbp_prio.scene` caps (a bad row invalidates that agent's step only, history or
  future); invalid entries are zero; a bad row of the AV at the current step is a `SceneError`;
- string track ids become int64 ids by their sorted order among all tracks of the file (the
  originals are kept in ``Scene.id_names``);
- object types follow the Waymo enum (`AV2_TYPE_TO_AGENT_TYPE`); AV2 has no object sizes, so
  ``size_lw`` comes from per-type defaults (`AV2_TYPE_SIZE_LW_M`);
- lane centrelines are the mean of the left and right boundaries after interpolating both by arc
  length to the same number of points (as ``av2.geometry.interpolate.compute_midpoint_line``),
  cut into pieces of at most ``lane_segment_m`` with ``lane_points`` points each
  (`cbp_prio.geometry.resample_polyline`); AV2 has no traffic-light states (all NONE);
- a map is refused (`SceneError` naming the file and the lane segment) when a boundary point is
  not a finite number within `MAX_ABS_POSITION_M`, or a boundary is longer than
  `AV2_MAX_BOUNDARY_M` (published AV2 lane segments are a few to ~200 m long);
- unreadable files (truncated parquet or JSON, wrong column types) raise a `SceneError` naming
  the file.

pyarrow is imported only when a scenario is read, so ``import cbp_prio`` stays light.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayFloat64
from cbp_prio.config import AgentType, FeatureConfig, TrafficLightState
from cbp_prio.geometry import resample_polyline
from cbp_prio.scene import MAX_ABS_POSITION_M, MAX_SPEED_MPS, Scene, SceneError

AV2_SCENARIO_STEP_HZ: Final = 10
"""Sampling rate of Argoverse 2 scenarios."""
AV2_CURRENT_TIMESTEP: Final = 49
"""Index of the current (last observed) timestep of a scenario."""
AV2_NUM_TIMESTEPS: Final = 110
"""Timesteps of a scenario (5 s history incl. current, 6 s future)."""
AV2_EGO_TRACK_ID: Final = "AV"
"""Track id of the autonomous vehicle."""
AV2_TYPE_TO_AGENT_TYPE: Final[Mapping[str, AgentType]] = {
    "vehicle": AgentType.VEHICLE,
    "bus": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "cyclist": AgentType.CYCLIST,
    "motorcyclist": AgentType.CYCLIST,
    "riderless_bicycle": AgentType.CYCLIST,
    "static": AgentType.OTHER,
    "background": AgentType.OTHER,
    "construction": AgentType.OTHER,
    "unknown": AgentType.OTHER,
}
"""AV2 ``object_type`` to the Waymo enum; types not listed map to OTHER."""
AV2_TYPE_SIZE_LW_M: Final[Mapping[str, tuple[float, float]]] = {
    "vehicle": (4.5, 2.0),
    "bus": (12.0, 2.5),
    "pedestrian": (0.5, 0.5),
    "cyclist": (2.0, 0.7),
    "motorcyclist": (2.0, 0.7),
    "riderless_bicycle": (2.0, 0.7),
}
"""Default length and width [m] per AV2 ``object_type``; others get `DEFAULT_SIZE_LW_M`."""
DEFAULT_SIZE_LW_M: Final = (1.0, 1.0)
"""Length and width [m] of object types without a default size."""
AV2_MAX_BOUNDARY_M: Final = 2_000.0
"""Longest lane boundary accepted [m]; a longer one is corrupt (it would become ~1 point per metre)."""
_BOUNDARY_SPACING_M: Final = 1.0
"""Spacing of the common boundary interpolation before averaging to the centreline."""


def scenario_files(scenario_dir: str | os.PathLike[str]) -> tuple[Path, Path]:
    """The parquet and map files of an AV2 scenario folder.

    Args:
        scenario_dir: folder holding ``scenario_<id>.parquet`` and ``log_map_archive_<id>.json``.

    Returns:
        ``(parquet_path, map_path)``.

    Raises:
        FileNotFoundError: the folder, the parquet or the map json is missing (the message names it).
        SceneError: the folder holds more than one scenario.
    """
    folder = Path(scenario_dir)
    if not folder.is_dir():
        raise FileNotFoundError(f"AV2 scenario folder {folder} does not exist")
    parquets = sorted(folder.glob("scenario_*.parquet"))
    if not parquets:
        raise FileNotFoundError(f"AV2 scenario folder {folder} has no scenario_<id>.parquet")
    if len(parquets) > 1:
        raise SceneError(f"AV2 scenario folder {folder} has {len(parquets)} scenario parquet files; expected one")
    scenario_id = parquets[0].stem.removeprefix("scenario_")
    map_path = folder / f"log_map_archive_{scenario_id}.json"
    if not map_path.is_file():
        maps = sorted(folder.glob("log_map_archive_*.json"))
        if len(maps) != 1:
            raise FileNotFoundError(f"AV2 scenario folder {folder} has no map file {map_path.name}")
        map_path = maps[0]
    return parquets[0], map_path


def load_scenario(scenario_dir: str | os.PathLike[str], config: FeatureConfig | None = None) -> Scene:
    """Read an Argoverse 2 scenario folder as a `Scene` at the model rate.

    Args:
        scenario_dir: folder holding ``scenario_<id>.parquet`` and ``log_map_archive_<id>.json``.
        config: feature configuration (default `FeatureConfig()`); ``dt_s`` (a multiple of
            0.1 s), ``history_steps``, ``lane_segment_m`` and ``lane_points`` are used.

    Returns:
        The scene: A agents observed at some history step (ego = track ``"AV"``), H =
        ``config.history_steps``, F = all model-rate steps after timestep 49 (30 at 5 Hz),
        L lane pieces of ``config.lane_points`` points.

    Raises:
        FileNotFoundError: the folder, the parquet or the map json is missing.
        SceneError: the scenario is malformed (no AV, columns missing, history too short, ...).
    """
    config = FeatureConfig() if config is None else config
    parquet_path, map_path = scenario_files(scenario_dir)
    tracks = _read_tracks(parquet_path)
    log_map = _read_map(map_path)
    lane_xy, lane_is_intersection = lanes_from_map(
        log_map, segment_m=config.lane_segment_m, num_points=config.lane_points, source=map_path
    )
    try:
        return _build_scene(tracks, lane_xy, lane_is_intersection, config, parquet_path)
    except SceneError as e:  # the Scene's own checks name the field; add the file
        message = str(e)
        raise SceneError(message if parquet_path.name in message else f"{parquet_path}: {message}") from e


_COLUMNS: Final = (
    "track_id",
    "object_type",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
)


_FLOAT_COLUMNS: Final = ("timestep", "position_x", "position_y", "heading", "velocity_x", "velocity_y")


def _read_tracks(parquet_path: Path) -> dict[str, np.ndarray[Any, Any]]:
    """The needed columns: ``track_id``/``object_type`` as str, the others float64 (nulls as NaN)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(parquet_path)
        names = table.column_names  # decodes the schema's names: a damaged one is a UnicodeDecodeError
    except (pa.ArrowException, OSError, ValueError) as e:
        raise SceneError(f"{parquet_path}: unreadable parquet ({type(e).__name__}: {e})") from e
    missing = [c for c in _COLUMNS if c not in names]
    if missing:
        raise SceneError(f"{parquet_path.name}: missing columns {missing}")
    out: dict[str, np.ndarray[Any, Any]] = {}
    for name in _COLUMNS:
        column = table.column(name)
        try:
            if name in _FLOAT_COLUMNS:
                out[name] = column.cast(pa.float64()).to_numpy(zero_copy_only=False)
            else:
                out[name] = np.asarray(column.cast(pa.string()).fill_null("").to_numpy(zero_copy_only=False), str)
        except (pa.ArrowException, ValueError) as e:
            raise SceneError(f"{parquet_path.name}: column {name!r} of type {column.type} is unusable ({e})") from e
    return out


def _read_map(map_path: Path) -> Mapping[str, Any]:
    try:
        with map_path.open("rb") as fh:
            log_map = json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise SceneError(f"{map_path}: unreadable map JSON ({type(e).__name__}: {e})") from e
    if not isinstance(log_map, Mapping):
        raise SceneError(f"{map_path}: the map JSON is a {type(log_map).__name__}, not an object")
    return log_map


def _build_scene(
    tracks: Mapping[str, np.ndarray[Any, Any]],
    lane_xy: NDArrayFloat64,
    lane_is_intersection: np.ndarray[Any, np.dtype[np.bool_]],
    config: FeatureConfig,
    source: Path,
) -> Scene:
    stride_f = config.dt_s * AV2_SCENARIO_STEP_HZ
    stride = round(stride_f)
    if stride < 1 or abs(stride - stride_f) > 1e-6:
        raise SceneError(f"dt_s: {config.dt_s} s is not a multiple of the AV2 step {1 / AV2_SCENARIO_STEP_HZ} s")
    H = config.history_steps
    first = AV2_CURRENT_TIMESTEP - (H - 1) * stride
    if first < 0:
        raise SceneError(f"history_steps: {H} steps at {config.dt_s} s reach before the scenario start")
    hist_steps = np.arange(first, AV2_CURRENT_TIMESTEP + 1, stride)
    fut_steps = np.arange(AV2_CURRENT_TIMESTEP + stride, AV2_NUM_TIMESTEPS, stride)

    track_id = tracks["track_id"].astype(str)
    names_all = sorted(set(track_id.tolist()))
    if AV2_EGO_TRACK_ID not in names_all:
        raise SceneError(f"{source.name}: no track with id {AV2_EGO_TRACK_ID!r} (the ego)")
    int_id = {name: i for i, name in enumerate(names_all)}
    usable = _usable_rows(tracks)
    if not usable[(track_id == AV2_EGO_TRACK_ID) & (tracks["timestep"] == AV2_CURRENT_TIMESTEP)].all():
        raise SceneError(
            f"{source.name}: the {AV2_EGO_TRACK_ID!r} row at timestep {AV2_CURRENT_TIMESTEP} (the ego now) has a "
            f"non-finite or out-of-range position, heading or velocity"
        )
    timestep = np.where(usable, tracks["timestep"], -1).astype(np.int64)

    # Agent = track with a usable row at a sampled history step, in sorted-id order.
    in_hist = np.isin(timestep, hist_steps)
    seen = set(track_id[in_hist].tolist())
    names = [n for n in names_all if n in seen]
    A = len(names)
    row_agent_map = {n: i for i, n in enumerate(names)}
    row_agent = np.array([row_agent_map.get(n, -1) for n in track_id.tolist()], dtype=np.int64)

    steps = np.concatenate([hist_steps, fut_steps])
    slot_of_step = np.full(AV2_NUM_TIMESTEPS, -1, dtype=np.int64)
    slot_of_step[steps] = np.arange(steps.size)
    in_range = (timestep >= 0) & (timestep < AV2_NUM_TIMESTEPS)
    slot = np.where(in_range, slot_of_step[np.clip(timestep, 0, AV2_NUM_TIMESTEPS - 1)], -1)
    use = (row_agent >= 0) & (slot >= 0)
    a_idx, s_idx = row_agent[use], slot[use]

    T = steps.size
    valid = np.zeros((A, T), dtype=bool)
    xy = np.zeros((A, T, 2), dtype=np.float64)
    heading = np.zeros((A, T), dtype=np.float64)
    vel = np.zeros((A, T, 2), dtype=np.float64)
    valid[a_idx, s_idx] = True
    xy[a_idx, s_idx, 0] = tracks["position_x"][use]
    xy[a_idx, s_idx, 1] = tracks["position_y"][use]
    heading[a_idx, s_idx] = tracks["heading"][use]
    vel[a_idx, s_idx, 0] = tracks["velocity_x"][use]
    vel[a_idx, s_idx, 1] = tracks["velocity_y"][use]

    obj_type: dict[str, str] = {}
    for name, kind in zip(track_id.tolist(), tracks["object_type"].astype(str).tolist(), strict=True):
        obj_type.setdefault(name, kind)
    kinds = [obj_type[n] for n in names]
    types = np.array([int(AV2_TYPE_TO_AGENT_TYPE.get(k, AgentType.OTHER)) for k in kinds], dtype=np.int64)
    size_lw = np.array([AV2_TYPE_SIZE_LW_M.get(k, DEFAULT_SIZE_LW_M) for k in kinds], dtype=np.float64)

    L = lane_xy.shape[0]
    return Scene(
        ids=np.array([int_id[n] for n in names], dtype=np.int64),
        types=types,
        history_xy=xy[:, :H],
        history_heading=heading[:, :H],
        history_velocity=vel[:, :H],
        history_valid=valid[:, :H],
        size_lw=size_lw.reshape(A, 2),
        ego_index=names.index(AV2_EGO_TRACK_ID),
        lane_xy=lane_xy,
        lane_valid=np.ones(lane_xy.shape[:2], dtype=bool),
        dt_s=float(config.dt_s),
        future_xy=xy[:, H:],
        future_valid=valid[:, H:],
        lane_tl_state=np.full(L, int(TrafficLightState.NONE), dtype=np.int64),
        lane_is_intersection=lane_is_intersection,
        id_names=np.array(names, dtype=np.str_),
    )


def _usable_rows(tracks: Mapping[str, np.ndarray[Any, Any]]) -> np.ndarray[Any, np.dtype[np.bool_]]:
    """(R,) rows with an integral timestep in range and finite, in-cap position, heading and velocity."""
    t = tracks["timestep"]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(t) & (t == np.round(t)) & (t >= 0) & (t < AV2_NUM_TIMESTEPS)
        for name in ("position_x", "position_y"):
            ok &= np.isfinite(tracks[name]) & (np.abs(tracks[name]) <= MAX_ABS_POSITION_M)
        for name in ("velocity_x", "velocity_y"):
            ok &= np.isfinite(tracks[name]) & (np.abs(tracks[name]) <= MAX_SPEED_MPS)
        ok &= np.isfinite(tracks["heading"])
    return np.asarray(ok, dtype=bool)


def lane_centerline(left_xy: NDArrayFloat, right_xy: NDArrayFloat) -> NDArrayFloat64:
    """Centreline of a lane segment as the mean of its boundaries (AV2 ``compute_midpoint_line``).

    Both boundaries are interpolated by arc length to the same number of points (about one per
    metre of the longer boundary, at least 2) and averaged point by point.

    Args:
        left_xy: (M1, 2) left boundary points [m], in driving direction.
        right_xy: (M2, 2) right boundary points [m], in driving direction.

    Returns:
        (N, 2) centreline points [m].
    """
    left = np.asarray(left_xy, dtype=np.float64)
    right = np.asarray(right_xy, dtype=np.float64)
    longest = max(_polyline_length(left), _polyline_length(right))
    n = max(2, int(np.ceil(longest / _BOUNDARY_SPACING_M)) + 1)
    return 0.5 * (_interp_arc(left, n) + _interp_arc(right, n))


def lanes_from_map(
    log_map: Mapping[str, Any],
    *,
    segment_m: float = 30.0,
    num_points: int = 16,
    source: str | os.PathLike[str] = "map",
) -> tuple[NDArrayFloat64, np.ndarray[Any, np.dtype[np.bool_]]]:
    """Lane pieces of an AV2 log map, in the order of the sorted lane-segment ids.

    Args:
        log_map: the parsed ``log_map_archive_<id>.json``.
        segment_m: maximum piece length [m].
        num_points: P, points per piece.
        source: name used in error messages.

    Returns:
        ``(lane_xy, lane_is_intersection)``: (L, P, 2) centreline pieces [m] and (L,) bool.

    Raises:
        SceneError: the map has no ``lane_segments``, or a segment lacks a boundary, has a
            non-finite or out-of-range point, or a boundary longer than `AV2_MAX_BOUNDARY_M`.
    """
    segments = log_map.get("lane_segments")
    if not isinstance(segments, Mapping):
        raise SceneError(f"{Path(source).name}: no 'lane_segments' mapping")
    pieces: list[NDArrayFloat] = []
    junction: list[bool] = []
    for seg_id in sorted(segments, key=_sort_key):
        seg = segments[seg_id]
        try:
            left = _xy(seg["left_lane_boundary"])
            right = _xy(seg["right_lane_boundary"])
        except (KeyError, TypeError, ValueError, OverflowError) as err:
            raise SceneError(f"{Path(source).name}: lane segment {seg_id} has a malformed boundary ({err})") from err
        for piece in resample_polyline(lane_centerline(left, right), segment_m, num_points):
            pieces.append(piece)
            junction.append(bool(seg.get("is_intersection", False)))
    if not pieces:
        return np.zeros((0, num_points, 2)), np.zeros(0, dtype=bool)
    return np.stack(pieces).astype(np.float64), np.array(junction, dtype=bool)


def _sort_key(seg_id: str) -> tuple[int, int, str]:
    return (0, int(seg_id), "") if seg_id.isdigit() else (1, 0, seg_id)


def _xy(points: Sequence[Mapping[str, float]]) -> NDArrayFloat64:
    """(M, 2) boundary points; ValueError naming the problem (empty, non-finite, too far, too long)."""
    arr = np.array([[float(p["x"]), float(p["y"])] for p in points], dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < 1:
        raise ValueError("empty boundary")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ValueError(f"point {int(np.flatnonzero(bad)[0])} is not finite")
    far = (np.abs(arr) > MAX_ABS_POSITION_M).any(axis=1)
    if far.any():
        raise ValueError(
            f"point {int(np.flatnonzero(far)[0])} lies beyond MAX_ABS_POSITION_M = {MAX_ABS_POSITION_M:g} m"
        )
    length = _polyline_length(arr)
    if length > AV2_MAX_BOUNDARY_M:
        raise ValueError(f"boundary is {length:.4g} m long, over AV2_MAX_BOUNDARY_M = {AV2_MAX_BOUNDARY_M:g} m")
    return arr


def _polyline_length(pts: NDArrayFloat64) -> float:
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def _interp_arc(pts: NDArrayFloat64, n: int) -> NDArrayFloat64:
    """Resample a polyline to ``n`` points equally spaced by arc length."""
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], step > 1e-9])
    pts = pts[keep]
    if pts.shape[0] == 1:
        return np.repeat(pts, n, axis=0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    t = np.linspace(0.0, arc[-1], n)
    return np.stack([np.interp(t, arc, pts[:, 0]), np.interp(t, arc, pts[:, 1])], axis=-1)
