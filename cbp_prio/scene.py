"""The `Scene` contract: a frozen, self-validating struct of numpy arrays (DESIGN.md, "Contracts").

Shapes: A agents, H history steps (the last one is the current time), F future steps,
L lane polylines, P points per polyline. World frame, metres, radians counter-clockwise from +x.

A scene is stored as one ``.npz`` file (`save_scene` / `load_scene`): one array per field, plus
``format_version``; optional fields that are ``None`` are simply absent from the file.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from cbp_prio.config import AgentType, TrafficLightState

SCENE_FORMAT_VERSION: Final = 1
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
        _validate(self)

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
        """All fields that are not None, as a dict suitable for ``Scene(**d)``."""
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}


def _fail(field: str, problem: str) -> SceneError:
    return SceneError(f"{field}: {problem}")


def _check_array(
    scene: Scene, name: str, shape: tuple[int | None, ...], kind: str
) -> np.ndarray[Any, Any]:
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
    if kind == "int" and not np.issubdtype(value.dtype, np.integer):
        raise _fail(name, f"expected an integer dtype, got {value.dtype}")
    if kind == "bool" and value.dtype != np.bool_:
        raise _fail(name, f"expected bool, got {value.dtype}")
    return value


def _check_finite_where_valid(name: str, values: np.ndarray[Any, Any], valid: np.ndarray[Any, Any]) -> None:
    """Raise naming the first (agent/lane, step) where ``valid`` holds but ``values`` is not finite."""
    bad = ~np.isfinite(values)
    while bad.ndim > valid.ndim:
        bad = bad.any(axis=-1)
    bad &= valid
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        axis_name = "lane" if name.startswith("lane") else "agent"
        raise _fail(name, f"non-finite value at {axis_name} {where[0]}, step {where[1:]} where valid is true")


def _validate(s: Scene) -> None:
    ids = _check_array(s, "ids", (None,), "int")
    num_agents = ids.shape[0]
    if num_agents == 0:
        raise _fail("ids", "a scene needs at least the ego agent")
    types = _check_array(s, "types", (num_agents,), "int")
    hist_xy = _check_array(s, "history_xy", (num_agents, None, 2), "float")
    num_hist = hist_xy.shape[1]
    if num_hist < 1:
        raise _fail("history_xy", "needs at least one (the current) step")
    heading = _check_array(s, "history_heading", (num_agents, num_hist), "float")
    velocity = _check_array(s, "history_velocity", (num_agents, num_hist, 2), "float")
    valid = _check_array(s, "history_valid", (num_agents, num_hist), "bool")
    size = _check_array(s, "size_lw", (num_agents, 2), "float")
    lane_xy = _check_array(s, "lane_xy", (None, None, 2), "float")
    num_lanes, num_points = lane_xy.shape[:2]
    lane_valid = _check_array(s, "lane_valid", (num_lanes, num_points), "bool")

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

    _check_finite_where_valid("history_xy", hist_xy, valid)
    _check_finite_where_valid("history_heading", heading, valid)
    _check_finite_where_valid("history_velocity", velocity, valid)
    _check_finite_where_valid("lane_xy", lane_xy, lane_valid)
    current = valid[:, -1]
    bad_size = current & ~(np.isfinite(size).all(axis=1) & (size > 0).all(axis=1))
    if bad_size.any():
        raise _fail("size_lw", f"agent {int(np.flatnonzero(bad_size)[0])} needs finite positive length/width")

    if (s.future_xy is None) != (s.future_valid is None):
        raise _fail("future_xy", "future_xy and future_valid must be given together")
    if s.future_xy is not None:
        fut = _check_array(s, "future_xy", (num_agents, None, 2), "float")
        fut_valid = _check_array(s, "future_valid", (num_agents, fut.shape[1]), "bool")
        _check_finite_where_valid("future_xy", fut, fut_valid)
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
    out.parent.mkdir(parents=True, exist_ok=True)
    arrays = scene_to_npz_dict(scene)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=".tmp-", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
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
        SceneError: unknown format version or missing fields.
    """
    key = f"{prefix}format_version"
    if key not in data:
        raise SceneError(f"format_version: missing (prefix {prefix!r}); not a cbp-prio scene file")
    version = int(data[key])
    if version != SCENE_FORMAT_VERSION:
        raise SceneError(f"format_version: file has {version}, this version reads {SCENE_FORMAT_VERSION}")
    kwargs: dict[str, Any] = {}
    for f in fields(Scene):
        name = prefix + f.name
        if name in data:
            kwargs[f.name] = data[name]
    for scalar, cast in (("ego_index", int), ("dt_s", float)):
        if scalar not in kwargs:
            raise SceneError(f"{scalar}: missing from file")
        kwargs[scalar] = cast(kwargs[scalar])
    return Scene(**kwargs)


def load_scene(path: str | os.PathLike[str]) -> Scene:
    """Read a scene written by `save_scene`.

    Args:
        path: an ``.npz`` scene file.

    Returns:
        The validated scene.
    """
    with np.load(Path(path), allow_pickle=False) as data:
        return scene_from_npz_dict(data)
