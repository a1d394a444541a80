"""The `Scene` contract: a frozen, self-validating struct of numpy arrays (DESIGN.md, "Contracts").

Shapes: A agents, H history steps (the last one is the current time), F future steps,
L lane polylines, P points per polyline. World frame, metres, radians counter-clockwise from +x.

A scene is stored as one ``.npz`` file (`save_scene` / `load_scene`): one array per field, plus
``format_version``; optional fields that are ``None`` are simply absent from the file.

A `Scene` owns its arrays: construction copies every array (ids, types and traffic-light states
as int64) and makes the copies read-only, so neither the caller nor any consumer can change a
validated scene. Masked arrays (``numpy.ma``) are refused: the mask belongs in the ``*_valid``
field. Inputs are bounded (the caps below, each a `SceneError` beyond it) so that no scene makes
the features or the graphs run out of time, memory or float32 range:

=====================  ===========================================================
`MAX_AGENTS`           agents per scene (A)
`MAX_STEPS`            history steps (H) and future steps (F)
`MAX_LANES`            lane polylines per scene (L)
`MAX_POINTS_PER_LANE`  points per lane polyline (P)
`MAX_LANE_POINTS`      L * P, all lane points of a scene
`MAX_ABS_POSITION_M`   every valid coordinate (history, future, lanes), in metres
`MAX_SPEED_MPS`        every valid history velocity component
`MAX_SIZE_M`           agent length and width (valid at the current step)
=====================  ===========================================================
"""

from __future__ import annotations

import os
import zipfile
import zlib
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import IO, Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from cbp_prio.config import AgentType, TrafficLightState
from cbp_prio.io_utils import open_atomic

SCENE_FORMAT_VERSION: Final = 1
MAX_AGENTS: Final = 10_000
"""A cap: agents per scene (every known source has well under 1,000)."""
MAX_STEPS: Final = 1_000
"""Cap on history steps H and future steps F (200 s at 5 Hz)."""
MAX_LANES: Final = 50_000
"""L cap: lane polylines per scene."""
MAX_POINTS_PER_LANE: Final = 10_000
"""P cap: points per lane polyline."""
MAX_LANE_POINTS: Final = 2_000_000
"""Cap on L * P, all lane points of a scene (32 MB of float64 coordinates)."""
MAX_ABS_POSITION_M: Final = 2.0e7
"""Cap on the absolute value of every valid x or y [m] (half the Earth's circumference: covers UTM)."""
MAX_SPEED_MPS: Final = 200.0
"""Cap on the absolute value of every valid velocity component [m/s] (720 km/h: no road user is faster;
8 s at this speed stays well inside the runtime's ego-frame bound `cbp_prio.runtime.MAX_DISTANCE_M`)."""
MAX_SIZE_M: Final = 1.0e3
"""Cap on agent length and width [m]."""
_INT64_MAX: Final = int(np.iinfo(np.int64).max)
_KNOWN_TYPES: Final = frozenset(int(t) for t in AgentType)
_KNOWN_TL_STATES: Final = frozenset(int(s) for s in TrafficLightState)


class SceneError(ValueError):
    """A scene (or an input built from one) is malformed; the message names field, index and problem."""


@dataclass(frozen=True, eq=False)
class Scene:
    """One scene around an ego agent, validated on construction.

    Attributes:
        ids: (A,) int64 unique agent ids.
        types: (A,) int64 agent types (`AgentType`: 1 vehicle, 2 pedestrian, 3 cyclist, 4 other).
        history_xy: (A, H, 2) float positions [m]; the last step is the current time.
        history_heading: (A, H) float headings [rad].
        history_velocity: (A, H, 2) float velocities [m/s].
        history_valid: (A, H) bool.
        size_lw: (A, 2) float length and width [m].
        ego_index: index of the ego agent; it must be valid at the current step.
        lane_xy: (L, P, 2) float lane centreline points [m]; L may be 0.
        lane_valid: (L, P) bool.
        dt_s: time step of history and future [s].
        future_xy: optional (A, F, 2) float ground-truth future positions [m].
        future_valid: optional (A, F) bool; required when ``future_xy`` is given.
        lane_tl_state: optional (L,) int64 traffic-light state (`TrafficLightState`) per lane.
        lane_is_intersection: optional (L,) bool, lane lies inside a junction.
        id_names: optional (A,) str original ids of sources whose ids are strings.
    """

    ids: NDArrayInt
    types: NDArrayInt
    history_xy: NDArrayFloat
    history_heading: NDArrayFloat
    history_velocity: NDArrayFloat
    history_valid: NDArrayBool
    size_lw: NDArrayFloat
    ego_index: int
    lane_xy: NDArrayFloat
    lane_valid: NDArrayBool
    dt_s: float
    future_xy: NDArrayFloat | None = None
    future_valid: NDArrayBool | None = None
    lane_tl_state: NDArrayInt | None = None
    lane_is_intersection: NDArrayBool | None = None
    id_names: np.ndarray[Any, np.dtype[np.str_]] | None = None

    def __post_init__(self) -> None:
        arrays = {f.name: getattr(self, f.name) for f in fields(self)}
        for name, value in arrays.items():
            if isinstance(value, np.ma.MaskedArray):
                raise _fail(
                    name, "masked arrays are not accepted: pass the data and put the mask into the *_valid field"
                )
        _validate(self)  # on the caller's arrays, so that nothing oversized is copied
        for name, value in arrays.items():
            if isinstance(value, np.ndarray):
                object.__setattr__(self, name, _owned_copy(name, value))
        object.__setattr__(self, "ego_index", int(self.ego_index))
        object.__setattr__(self, "dt_s", float(self.dt_s))

    @property
    def num_agents(self) -> int:
        """A, the number of agents (ego included)."""
        return int(self.ids.shape[0])

    @property
    def num_lanes(self) -> int:
        """L, the number of lane polylines."""
        return int(self.lane_xy.shape[0])

    @property
    def history_steps(self) -> int:
        """H, history states per agent including the current one."""
        return int(self.history_xy.shape[1])

    @property
    def current_xy(self) -> NDArrayFloat:
        """(A, 2) positions at the current step (meaningless where `current_valid` is false)."""
        return self.history_xy[:, -1]

    @property
    def current_valid(self) -> NDArrayBool:
        """(A,) whether each agent is observed at the current step."""
        return self.history_valid[:, -1]

    @property
    def ego_id(self) -> int:
        """Id of the ego agent."""
        return int(self.ids[self.ego_index])

    def index_of(self, agent_id: int) -> int:
        """Index of an agent id.

        Args:
            agent_id: an id from ``ids``.

        Returns:
            Its index in the agent axis.

        Raises:
            SceneError: the id is not in the scene.
        """
        hits = np.flatnonzero(self.ids == agent_id)
        if hits.size == 0:
            raise SceneError(f"ids: agent id {agent_id} is not in the scene")
        return int(hits[0])

    def to_arrays(self) -> dict[str, Any]:
        """All fields that are not None, as a dict suitable for ``Scene(**d)``.

        Returns:
            Field name -> value; the arrays are the scene's own read-only arrays (copy one before
            editing it: ``d["history_xy"] = d["history_xy"].copy()``).
        """
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


def _fail(field: str, problem: str) -> SceneError:
    return SceneError(f"{field}: {problem}")


_INT64_FIELDS: Final = frozenset({"ids", "types", "lane_tl_state"})


def _check_int64_range(name: str, value: np.ndarray[Any, Any]) -> None:
    """Raise when an integer array holds a value outside int64 (uint64 above 2**63 - 1 would wrap)."""
    if value.size and value.dtype.kind == "u" and value.dtype.itemsize >= 8:
        high = int(value.max())
        if high > _INT64_MAX:
            at = int(np.argmax(value))
            raise _fail(name, f"value {high} at index {at} does not fit int64 (must be <= 2**63 - 1)")


def _owned_copy(name: str, value: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """A read-only copy of a validated field (a plain ndarray; int64 for id and enum fields)."""
    dtype = np.int64 if name in _INT64_FIELDS else value.dtype
    out = np.array(value, dtype=dtype, copy=True, subok=False)
    out.setflags(write=False)
    return out


def _check_array(scene: Scene, name: str, shape: tuple[int | None, ...], kind: str) -> np.ndarray[Any, Any]:
    value = getattr(scene, name)
    if not isinstance(value, np.ndarray):
        raise _fail(name, f"expected a numpy array, got {type(value).__name__}")
    if value.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(value.shape, shape, strict=True)
    ):
        want_str = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise _fail(name, f"expected shape {want_str}, got {value.shape}")
    if kind == "float" and value.dtype not in (np.float32, np.float64):
        raise _fail(name, f"expected float32 or float64, got {value.dtype}")
    if kind == "int":
        if not np.issubdtype(value.dtype, np.integer):
            raise _fail(name, f"expected an integer dtype, got {value.dtype}")
        _check_int64_range(name, value)
    if kind == "bool" and value.dtype != np.bool_:
        raise _fail(name, f"expected bool, got {value.dtype}")
    return value


def _check_lane_shape(num_lanes: int, num_points: int) -> None:
    if num_lanes > 0 and num_points < 1:
        raise _fail("lane_xy", f"{num_lanes} lanes of 0 points: a lane needs at least one point (or use L = 0)")
    if num_lanes > MAX_LANES:
        raise _fail("lane_xy", f"{num_lanes} lanes exceed the cap MAX_LANES = {MAX_LANES}")
    if num_points > MAX_POINTS_PER_LANE:
        raise _fail(
            "lane_xy", f"{num_points} points per lane exceed the cap MAX_POINTS_PER_LANE = {MAX_POINTS_PER_LANE}"
        )
    if num_lanes * num_points > MAX_LANE_POINTS:
        raise _fail(
            "lane_xy", f"{num_lanes} x {num_points} lane points exceed the cap MAX_LANE_POINTS = {MAX_LANE_POINTS}"
        )


def _check_finite_where_valid(
    name: str, values: np.ndarray[Any, Any], valid: np.ndarray[Any, Any], max_abs: float | None = None
) -> None:
    """Raise naming the first (agent/lane, step) where ``valid`` holds but ``values`` is not finite (or > max_abs)."""
    axis_name = "lane" if name.startswith("lane") else "agent"
    bad = ~np.isfinite(values)
    while bad.ndim > valid.ndim:
        bad = bad.any(axis=-1)
    bad &= valid
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise _fail(name, f"non-finite value at {axis_name} {where[0]}, step {where[1:]} where valid is true")
    if max_abs is None:
        return
    with np.errstate(invalid="ignore"):
        big = np.abs(values) > max_abs
    while big.ndim > valid.ndim:
        big = big.any(axis=-1)
    big &= valid
    if big.any():
        where = tuple(int(i) for i in np.argwhere(big)[0])
        worst = float(np.max(np.abs(values[where])))
        raise _fail(
            name, f"|value| {worst:.3g} > {max_abs:.3g} at {axis_name} {where[0]}, step {where[1:]} (input cap)"
        )


def _validate(s: Scene) -> None:
    ids = _check_array(s, "ids", (None,), "int")
    num_agents = ids.shape[0]
    if num_agents == 0:
        raise _fail("ids", "a scene needs at least the ego agent")
    if num_agents > MAX_AGENTS:
        raise _fail("ids", f"{num_agents} agents exceed the cap MAX_AGENTS = {MAX_AGENTS}")
    types = _check_array(s, "types", (num_agents,), "int")
    hist_xy = _check_array(s, "history_xy", (num_agents, None, 2), "float")
    num_hist = hist_xy.shape[1]
    if num_hist < 1:
        raise _fail("history_xy", "needs at least one (the current) step")
    if num_hist > MAX_STEPS:
        raise _fail("history_xy", f"{num_hist} history steps exceed the cap MAX_STEPS = {MAX_STEPS}")
    heading = _check_array(s, "history_heading", (num_agents, num_hist), "float")
    velocity = _check_array(s, "history_velocity", (num_agents, num_hist, 2), "float")
    valid = _check_array(s, "history_valid", (num_agents, num_hist), "bool")
    size = _check_array(s, "size_lw", (num_agents, 2), "float")
    lane_xy = _check_array(s, "lane_xy", (None, None, 2), "float")
    num_lanes, num_points = lane_xy.shape[:2]
    lane_valid = _check_array(s, "lane_valid", (num_lanes, num_points), "bool")
    _check_lane_shape(num_lanes, num_points)

    unique_ids, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        dup = int(unique_ids[counts > 1][0])
        idx = [int(i) for i in np.flatnonzero(ids == dup)]
        raise _fail("ids", f"duplicate id {dup} at agents {idx}")
    for i, t in enumerate(types.tolist()):
        if t not in _KNOWN_TYPES:
            raise _fail("types", f"unknown agent type {t} at agent {i} (known: {sorted(_KNOWN_TYPES)})")

    if isinstance(s.ego_index, bool) or not isinstance(s.ego_index, int | np.integer):
        raise _fail("ego_index", f"expected an int, got {type(s.ego_index).__name__}")
    if not 0 <= int(s.ego_index) < num_agents:
        raise _fail("ego_index", f"{s.ego_index} out of range for {num_agents} agents")
    if not valid[int(s.ego_index), -1]:
        raise _fail("ego_index", f"ego (agent {s.ego_index}) is not valid at the current step")

    if not isinstance(s.dt_s, float | int | np.floating) or isinstance(s.dt_s, bool):
        raise _fail("dt_s", f"expected a float, got {type(s.dt_s).__name__}")
    if not np.isfinite(s.dt_s) or s.dt_s <= 0:
        raise _fail("dt_s", f"must be finite and positive, got {s.dt_s}")

    _check_finite_where_valid("history_xy", hist_xy, valid, MAX_ABS_POSITION_M)
    _check_finite_where_valid("history_heading", heading, valid)
    _check_finite_where_valid("history_velocity", velocity, valid, MAX_SPEED_MPS)
    _check_finite_where_valid("lane_xy", lane_xy, lane_valid, MAX_ABS_POSITION_M)
    current = valid[:, -1]
    with np.errstate(invalid="ignore"):
        good_size = np.isfinite(size).all(axis=1) & (size > 0).all(axis=1) & (size <= MAX_SIZE_M).all(axis=1)
    bad_size = current & ~good_size
    if bad_size.any():
        raise _fail(
            "size_lw",
            f"agent {int(np.flatnonzero(bad_size)[0])} needs finite positive length/width <= MAX_SIZE_M = {MAX_SIZE_M}",
        )

    if (s.future_xy is None) != (s.future_valid is None):
        raise _fail("future_xy", "future_xy and future_valid must be given together")
    if s.future_xy is not None:
        fut = _check_array(s, "future_xy", (num_agents, None, 2), "float")
        if fut.shape[1] > MAX_STEPS:
            raise _fail("future_xy", f"{fut.shape[1]} future steps exceed the cap MAX_STEPS = {MAX_STEPS}")
        fut_valid = _check_array(s, "future_valid", (num_agents, fut.shape[1]), "bool")
        _check_finite_where_valid("future_xy", fut, fut_valid, MAX_ABS_POSITION_M)
    if s.lane_tl_state is not None:
        tl = _check_array(s, "lane_tl_state", (num_lanes,), "int")
        for i, t in enumerate(tl.tolist()):
            if t not in _KNOWN_TL_STATES:
                raise _fail("lane_tl_state", f"unknown traffic-light state {t} at lane {i}")
    if s.lane_is_intersection is not None:
        _check_array(s, "lane_is_intersection", (num_lanes,), "bool")
    if s.id_names is not None:
        names = s.id_names
        if not isinstance(names, np.ndarray) or names.shape != (num_agents,):
            raise _fail("id_names", f"expected shape ({num_agents},)")
        if names.dtype.kind != "U":
            raise _fail("id_names", f"expected a str array, got {names.dtype}")


def save_scene(scene: Scene, path: str | os.PathLike[str]) -> Path:
    """Write a scene to one ``.npz`` file atomically (temp file + rename).

    Args:
        scene: the scene.
        path: destination; ``.npz`` is appended when missing.

    Returns:
        The path written.
    """
    out = Path(path)
    if out.suffix != ".npz":
        out = out.with_name(out.name + ".npz")
    arrays = scene_to_npz_dict(scene)
    with open_atomic(out) as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]
    return out


def scene_to_npz_dict(scene: Scene, prefix: str = "") -> dict[str, np.ndarray[Any, Any]]:
    """Flatten a scene to named arrays (the on-disk layout), keys optionally prefixed.

    Args:
        scene: the scene.
        prefix: prepended to every key (shards store many scenes in one file).

    Returns:
        Mapping of array names to arrays, including ``format_version``.
    """
    out: dict[str, np.ndarray[Any, Any]] = {f"{prefix}format_version": np.asarray(SCENE_FORMAT_VERSION)}
    for name, value in scene.to_arrays().items():
        out[prefix + name] = np.asarray(value)
    return out


def scene_from_npz_dict(data: Any, prefix: str = "") -> Scene:
    """Inverse of `scene_to_npz_dict`.

    Args:
        data: a mapping (or ``np.load`` result) of arrays.
        prefix: the key prefix used when writing.

    Returns:
        The validated scene.

    Raises:
        SceneError: unknown format version, missing fields or malformed scalars.
    """
    key = f"{prefix}format_version"
    if key not in data:
        raise SceneError(f"format_version: missing (prefix {prefix!r}); not a cbp-prio scene file")
    version = _scalar(data[key], "format_version", int)
    if version != SCENE_FORMAT_VERSION:
        raise SceneError(f"format_version: file has {version}, this version reads {SCENE_FORMAT_VERSION}")
    kwargs: dict[str, Any] = {}
    for f in fields(Scene):
        name = prefix + f.name
        if name in data:
            kwargs[f.name] = data[name]
        elif f.default is MISSING:
            raise SceneError(f"{f.name}: missing from file")
    kwargs["ego_index"] = _scalar(kwargs["ego_index"], "ego_index", int)
    kwargs["dt_s"] = _scalar(kwargs["dt_s"], "dt_s", float)
    return Scene(**kwargs)


def _scalar(value: Any, name: str, cast: type[int] | type[float]) -> Any:
    """A stored 0-d array as a python int or float (integers only for ``int``)."""
    arr = np.asarray(value)
    want_int = cast is int
    ok_kind = arr.dtype.kind in ("i", "u") if want_int else arr.dtype.kind in ("i", "u", "f")
    if arr.shape != () or not ok_kind:
        raise SceneError(f"{name}: expected a scalar {cast.__name__}, got {arr.dtype} of shape {arr.shape}")
    return cast(arr)


def read_npz_arrays(path: str | os.PathLike[str]) -> dict[str, np.ndarray[Any, Any]]:
    """All arrays of an uncompressed or deflated ``.npz`` zip, read defensively.

    Each member's ``.npy`` header is checked against the member's stored size before anything is
    allocated, so a truncated or lying file gives a `SceneError`, never a MemoryError; pickled
    (object) arrays are refused. Scene files and shards are read with this function.

    Args:
        path: the file.

    Returns:
        Member name without ``.npy`` -> array (read-only), in the zip's order.

    Raises:
        FileNotFoundError: the file does not exist.
        SceneError: the file is empty, truncated, not a zip of ``.npy`` members, or a member is
            corrupt; the message names the file (and the member).
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    out: dict[str, np.ndarray[Any, Any]] = {}
    member = "(zip directory)"
    try:
        with zipfile.ZipFile(p) as zf:
            for info in zf.infolist():
                member = info.filename
                if not member.endswith(".npy"):
                    raise SceneError(f"{p}: unexpected member {member!r} (expected .npy arrays only)")
                if info.flag_bits & 0x1 or info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                    raise SceneError(f"{p}: member {member!r} is encrypted or uses an unsupported compression")
                with zf.open(info) as fh:
                    out[member[:-4]] = _read_npy_member(fh, info)
    except SceneError:
        raise
    except (
        zipfile.BadZipFile,
        zipfile.LargeZipFile,
        zlib.error,
        NotImplementedError,  # zipfile: unsupported zip version or feature
        EOFError,
        ValueError,
        KeyError,
        OSError,
        TypeError,
    ) as e:
        where = "" if member == "(zip directory)" else f" member {member!r}"
        raise SceneError(f"{p}:{where} unreadable ({type(e).__name__}: {e})") from e
    return out


_DEFLATE_MAX_RATIO: Final = 1100
"""Deflate cannot expand data more than ~1032-fold; a member claiming more is corrupt."""


def _read_npy_member(fh: IO[bytes], info: zipfile.ZipInfo) -> np.ndarray[Any, Any]:
    """Read one ``.npy`` member after checking its header against the member size."""
    if info.compress_type != zipfile.ZIP_STORED and info.file_size > _DEFLATE_MAX_RATIO * (info.compress_size + 64):
        raise ValueError(f"declared size {info.file_size} B is impossible for {info.compress_size} B compressed")
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    else:
        raise ValueError(f"unsupported .npy format version {version}")
    if dtype.hasobject:
        raise ValueError("object arrays (pickles) are not accepted")
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    nbytes = count * dtype.itemsize
    if nbytes > info.file_size:
        raise ValueError(f"header declares {nbytes} B of data ({shape} {dtype}), member holds {info.file_size} B")
    if nbytes == 0:
        return np.zeros(shape, dtype=dtype)
    data = fh.read(nbytes)
    if len(data) != nbytes:
        raise EOFError(f"truncated: {len(data)} of {nbytes} B of data")
    return np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")


def load_scene(path: str | os.PathLike[str]) -> Scene:
    """Read a scene written by `save_scene`.

    Args:
        path: an ``.npz`` scene file.

    Returns:
        The validated scene.

    Raises:
        FileNotFoundError: the file does not exist.
        SceneError: the file is empty, truncated, corrupt, incomplete or holds an invalid scene;
            the message starts with the file name.
    """
    data = read_npz_arrays(path)
    try:
        return scene_from_npz_dict(data)
    except SceneError as e:
        raise SceneError(f"{Path(path)}: {e}") from e
