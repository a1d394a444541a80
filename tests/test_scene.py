"""The `Scene` contract: validation (every failure names field, index and problem) and npz storage."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import cbp_prio
from cbp_prio.scene import (
    SCENE_FORMAT_VERSION,
    Scene,
    SceneError,
    load_scene,
    save_scene,
    scene_from_npz_dict,
    scene_to_npz_dict,
)

Mutation = Callable[[dict[str, Any]], None]


def _set(name: str, value: Any) -> Mutation:
    def apply(kw: dict[str, Any]) -> None:
        kw[name] = value

    return apply


def _put(name: str, index: tuple[int | slice, ...], value: Any) -> Mutation:
    def apply(kw: dict[str, Any]) -> None:
        kw[name] = kw[name].copy()
        kw[name][index] = value

    return apply


def _astype(name: str, dtype: Any) -> Mutation:
    def apply(kw: dict[str, Any]) -> None:
        kw[name] = np.nan_to_num(kw[name]).astype(dtype)

    return apply


def _drop(name: str) -> Mutation:
    def apply(kw: dict[str, Any]) -> None:
        kw[name] = None

    return apply


def _chain(*mutations: Mutation) -> Mutation:
    def apply(kw: dict[str, Any]) -> None:
        for m in mutations:
            m(kw)

    return apply


# (id, mutation, field named first in the message, further fragments the message must contain)
INVALID_CASES: list[tuple[str, Mutation, str, tuple[str, ...]]] = [
    # shapes
    ("ids-2d", _set("ids", np.array([[101, 7, 55]])), "ids", ("shape",)),
    ("ids-empty", _set("ids", np.zeros(0, np.int64)), "ids", ("at least the ego",)),
    ("ids-list", _set("ids", [101, 7, 55]), "ids", ("numpy array", "list")),
    ("types-short", _set("types", np.array([1, 1], np.int64)), "types", ("expected shape (3)", "got (2,)")),
    ("history_xy-3-coords", _set("history_xy", np.zeros((3, 6, 3))), "history_xy", ("shape (3, ?, 2)",)),
    ("history_xy-no-steps", _set("history_xy", np.zeros((3, 0, 2))), "history_xy", ("at least one",)),
    (
        "history_heading-steps",
        _set("history_heading", np.zeros((3, 5))),
        "history_heading",
        ("shape (3, 6)",),
    ),
    (
        "history_velocity-agents",
        _set("history_velocity", np.zeros((2, 6, 2))),
        "history_velocity",
        ("shape",),
    ),
    ("history_valid-shape", _set("history_valid", np.ones((3, 5), bool)), "history_valid", ("shape (3, 6)",)),
    ("size_lw-shape", _set("size_lw", np.ones((3, 3))), "size_lw", ("shape (3, 2)",)),
    ("lane_xy-2d", _set("lane_xy", np.zeros((2, 5))), "lane_xy", ("shape",)),
    ("lane_valid-points", _set("lane_valid", np.ones((2, 4), bool)), "lane_valid", ("shape (2, 5)",)),
    ("future_valid-steps", _set("future_valid", np.ones((3, 3), bool)), "future_valid", ("shape (3, 4)",)),
    ("future_xy-agents", _set("future_xy", np.zeros((2, 4, 2))), "future_xy", ("shape (3, ?, 2)",)),
    (
        "lane_tl_state-shape",
        _set("lane_tl_state", np.zeros(3, np.int64)),
        "lane_tl_state",
        ("expected shape (2)",),
    ),
    (
        "lane_is_intersection-shape",
        _set("lane_is_intersection", np.zeros(1, bool)),
        "lane_is_intersection",
        ("expected shape (2)",),
    ),
    ("id_names-shape", _set("id_names", np.array(["a", "b"])), "id_names", ("shape (3,)",)),
    # dtypes
    ("ids-float", _astype("ids", np.float64), "ids", ("integer dtype", "float64")),
    ("types-float", _astype("types", np.float32), "types", ("integer dtype",)),
    ("history_xy-int", _astype("history_xy", np.int64), "history_xy", ("float32 or float64", "int64")),
    ("history_heading-float16", _astype("history_heading", np.float16), "history_heading", ("float16",)),
    (
        "history_velocity-int",
        _astype("history_velocity", np.int32),
        "history_velocity",
        ("float32 or float64",),
    ),
    ("history_valid-int", _astype("history_valid", np.int64), "history_valid", ("expected bool",)),
    ("size_lw-int", _astype("size_lw", np.int64), "size_lw", ("float32 or float64",)),
    ("lane_xy-int", _astype("lane_xy", np.int64), "lane_xy", ("float32 or float64",)),
    ("lane_valid-float", _astype("lane_valid", np.float64), "lane_valid", ("expected bool",)),
    ("future_xy-int", _astype("future_xy", np.int64), "future_xy", ("float32 or float64",)),
    ("future_valid-int", _astype("future_valid", np.int64), "future_valid", ("expected bool",)),
    ("lane_tl_state-float", _astype("lane_tl_state", np.float64), "lane_tl_state", ("integer dtype",)),
    (
        "lane_is_intersection-int",
        _astype("lane_is_intersection", np.int64),
        "lane_is_intersection",
        ("bool",),
    ),
    # non-finite where valid
    (
        "history_xy-nan",
        _put("history_xy", (0, 3, 1), np.nan),
        "history_xy",
        ("non-finite", "agent 0", "(3,)"),
    ),
    (
        "history_xy-inf",
        _put("history_xy", (2, 5, 0), np.inf),
        "history_xy",
        ("non-finite", "agent 2", "(5,)"),
    ),
    ("history_heading-nan", _put("history_heading", (1, 2), np.nan), "history_heading", ("agent 1", "(2,)")),
    ("history_velocity-inf", _put("history_velocity", (2, 4, 1), -np.inf), "history_velocity", ("agent 2",)),
    ("lane_xy-nan", _put("lane_xy", (1, 3, 0), np.nan), "lane_xy", ("non-finite", "lane 1", "(3,)")),
    ("future_xy-nan", _put("future_xy", (2, 1, 0), np.nan), "future_xy", ("non-finite", "agent 2", "(1,)")),
    ("size_lw-nan", _put("size_lw", (2, 0), np.nan), "size_lw", ("agent 2", "positive")),
    ("size_lw-zero", _put("size_lw", (0, 1), 0.0), "size_lw", ("agent 0", "positive")),
    # ego
    ("ego_index-too-large", _set("ego_index", 3), "ego_index", ("3 out of range", "3 agents")),
    ("ego_index-negative", _set("ego_index", -1), "ego_index", ("-1 out of range",)),
    ("ego_index-float", _set("ego_index", 1.0), "ego_index", ("expected an int", "float")),
    ("ego_index-bool", _set("ego_index", True), "ego_index", ("expected an int", "bool")),
    (
        "ego-invalid-now",
        _put("history_valid", (1, 5), False),
        "ego_index",
        ("agent 1", "not valid at the current step"),
    ),
    # dt
    ("dt_s-zero", _set("dt_s", 0.0), "dt_s", ("finite and positive", "0.0")),
    ("dt_s-negative", _set("dt_s", -0.2), "dt_s", ("finite and positive", "-0.2")),
    ("dt_s-nan", _set("dt_s", float("nan")), "dt_s", ("finite and positive", "nan")),
    ("dt_s-inf", _set("dt_s", float("inf")), "dt_s", ("finite and positive", "inf")),
    ("dt_s-string", _set("dt_s", "0.2"), "dt_s", ("expected a float", "str")),
    ("dt_s-bool", _set("dt_s", True), "dt_s", ("expected a float",)),
    # types, ids
    ("types-unknown-7", _put("types", (2,), 7), "types", ("unknown agent type 7", "agent 2")),
    ("types-unknown-0", _put("types", (0,), 0), "types", ("unknown agent type 0", "agent 0")),
    ("ids-duplicate", _set("ids", np.array([7, 9, 7], np.int64)), "ids", ("duplicate id 7", "[0, 2]")),
    # optional pairs, traffic lights
    ("future_xy-without-valid", _drop("future_valid"), "future_xy", ("given together",)),
    ("future_valid-without-xy", _drop("future_xy"), "future_xy", ("given together",)),
    ("lane_tl_state-unknown", _put("lane_tl_state", (1,), 9), "lane_tl_state", ("unknown", "9", "lane 1")),
    ("lane_tl_state-negative", _put("lane_tl_state", (0,), -1), "lane_tl_state", ("-1", "lane 0")),
]


@pytest.mark.parametrize(
    ("mutate", "field", "fragments"),
    [pytest.param(m, f, fr, id=case_id) for case_id, m, f, fr in INVALID_CASES],
)
def test_invalid_scene_raises_scene_error_naming_field_and_problem(
    scene_kwargs: dict[str, Any], mutate: Mutation, field: str, fragments: tuple[str, ...]
) -> None:
    mutate(scene_kwargs)
    with pytest.raises(SceneError) as info:
        Scene(**scene_kwargs)
    message = str(info.value)
    assert message.startswith(f"{field}: "), message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"


def test_scene_error_is_a_value_error_exported_at_top_level() -> None:
    assert cbp_prio.SceneError is SceneError
    assert issubclass(SceneError, ValueError)


VALID_CASES: list[tuple[str, Mutation]] = [
    ("as-built", lambda kw: None),
    (
        "nan-history-where-invalid",
        _chain(_put("history_valid", (0, 0), False), _put("history_xy", (0, 0, 0), np.nan)),
    ),
    (
        "nan-everything-where-invalid",
        _chain(
            _put("history_valid", (0, slice(0, 3)), False),
            _put("history_xy", (0, slice(0, 3)), np.nan),
            _put("history_heading", (0, slice(0, 3)), np.inf),
            _put("history_velocity", (0, slice(0, 3)), np.nan),
        ),
    ),
    ("nan-lane-where-invalid", _chain(_put("lane_valid", (0, 4), False), _put("lane_xy", (0, 4), np.nan))),
    (
        "nan-future-where-invalid",
        _chain(_put("future_valid", (2, 0), False), _put("future_xy", (2, 0), np.nan)),
    ),
    (
        "nan-size-of-agent-absent-now",
        _chain(_put("history_valid", (2, 5), False), _put("size_lw", (2,), np.nan)),
    ),
    (
        "float32-everywhere",
        _chain(
            *(
                _astype(n, np.float32)
                for n in (
                    "history_xy",
                    "history_heading",
                    "history_velocity",
                    "size_lw",
                    "lane_xy",
                    "future_xy",
                )
            )
        ),
    ),
    (
        "no-optional-fields",
        _chain(
            *(
                _drop(n)
                for n in ("future_xy", "future_valid", "lane_tl_state", "lane_is_intersection", "id_names")
            )
        ),
    ),
    (
        "no-lanes",
        _chain(
            _set("lane_xy", np.zeros((0, 5, 2))),
            _set("lane_valid", np.zeros((0, 5), bool)),
            _set("lane_tl_state", np.zeros(0, np.int64)),
            _set("lane_is_intersection", np.zeros(0, bool)),
        ),
    ),
    ("ego-index-numpy-int", _set("ego_index", np.int64(1))),
    ("dt-int", _set("dt_s", 1)),
    (
        "future-zero-steps",
        _chain(_set("future_xy", np.zeros((3, 0, 2))), _set("future_valid", np.zeros((3, 0), bool))),
    ),
]


@pytest.mark.parametrize("mutate", [pytest.param(m, id=i) for i, m in VALID_CASES])
def test_valid_scene_variants_construct(scene_kwargs: dict[str, Any], mutate: Mutation) -> None:
    mutate(scene_kwargs)
    scene = Scene(**scene_kwargs)
    assert scene.num_agents == 3


def test_scene_of_the_ego_alone_without_lanes_is_valid() -> None:
    scene = Scene(
        ids=np.array([0], np.int64),
        types=np.array([1], np.int64),
        history_xy=np.zeros((1, 6, 2)),
        history_heading=np.zeros((1, 6)),
        history_velocity=np.zeros((1, 6, 2)),
        history_valid=np.ones((1, 6), bool),
        size_lw=np.array([[4.5, 2.0]]),
        ego_index=0,
        lane_xy=np.zeros((0, 16, 2)),
        lane_valid=np.zeros((0, 16), bool),
        dt_s=0.2,
    )
    assert (scene.num_agents, scene.num_lanes, scene.history_steps, scene.ego_id) == (1, 0, 6, 0)


def test_properties_and_index_of(small_scene: Scene) -> None:
    assert small_scene.num_agents == 3
    assert small_scene.num_lanes == 2
    assert small_scene.history_steps == 6
    assert small_scene.ego_id == 7
    np.testing.assert_array_equal(small_scene.current_xy, small_scene.history_xy[:, -1])
    np.testing.assert_array_equal(small_scene.current_valid, [True, True, True])
    assert small_scene.index_of(55) == 2
    with pytest.raises(SceneError, match=r"^ids: agent id 999 is not in the scene"):
        small_scene.index_of(999)


def test_scene_is_frozen(small_scene: Scene) -> None:
    with pytest.raises(AttributeError):
        small_scene.dt_s = 0.1  # type: ignore[misc]


def _assert_scenes_equal(a: Scene, b: Scene) -> None:
    for f in fields(Scene):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if va is None or vb is None:
            assert va is None and vb is None, f.name
        elif isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype, f.name
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
        else:
            assert va == vb and type(va) is type(vb), f.name


@pytest.mark.parametrize(
    "drop",
    [
        pytest.param((), id="all-optional-fields"),
        pytest.param(
            ("future_xy", "future_valid", "lane_tl_state", "lane_is_intersection", "id_names"), id="none"
        ),
        pytest.param(("id_names",), id="no-id-names"),
        pytest.param(("future_xy", "future_valid"), id="no-future"),
    ],
)
def test_save_load_round_trip(tmp_path: Path, scene_kwargs: dict[str, Any], drop: tuple[str, ...]) -> None:
    for name in drop:
        scene_kwargs[name] = None
    scene = Scene(**scene_kwargs)
    path = save_scene(scene, tmp_path / "scene.npz")
    loaded = load_scene(path)
    _assert_scenes_equal(scene, loaded)
    with np.load(path) as data:
        for name in drop:
            assert name not in data.files
        assert int(data["format_version"]) == SCENE_FORMAT_VERSION


def test_round_trip_keeps_float32_and_nan_where_invalid(tmp_path: Path, scene_kwargs: dict[str, Any]) -> None:
    scene_kwargs["history_xy"] = scene_kwargs["history_xy"].astype(np.float32)
    scene = Scene(**scene_kwargs)
    loaded = load_scene(save_scene(scene, tmp_path / "s.npz"))
    assert loaded.history_xy.dtype == np.float32
    assert np.isnan(loaded.history_xy[2, 0]).all()
    _assert_scenes_equal(scene, loaded)


def test_save_appends_npz_suffix_and_creates_folders(tmp_path: Path, small_scene: Scene) -> None:
    out = save_scene(small_scene, tmp_path / "a" / "b" / "scene")
    assert out == tmp_path / "a" / "b" / "scene.npz"
    assert out.is_file()


def test_save_leaves_only_the_destination(tmp_path: Path, small_scene: Scene) -> None:
    save_scene(small_scene, tmp_path / "scene.npz")
    save_scene(small_scene, tmp_path / "scene.npz")  # overwrite in place
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.npz"]


def test_failed_save_leaves_no_temp_file_and_keeps_the_old_file(
    tmp_path: Path, small_scene: Scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    dest = save_scene(small_scene, tmp_path / "scene.npz")
    before = dest.read_bytes()

    def broken_savez(*args: Any, **kwargs: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        save_scene(small_scene, dest)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.npz"]
    assert dest.read_bytes() == before


def test_npz_dict_with_prefix_round_trip(small_scene: Scene) -> None:
    arrays = scene_to_npz_dict(small_scene, prefix="s0003/")
    assert all(k.startswith("s0003/") for k in arrays)
    _assert_scenes_equal(small_scene, scene_from_npz_dict(arrays, prefix="s0003/"))


@pytest.mark.parametrize(
    ("edit", "pattern"),
    [
        pytest.param(lambda d: d.pop("format_version"), r"^format_version: missing", id="no-version"),
        pytest.param(
            lambda d: d.update(format_version=np.asarray(99)), r"^format_version: file has 99", id="newer"
        ),
        pytest.param(lambda d: d.pop("dt_s"), r"^dt_s: missing", id="no-dt"),
        pytest.param(lambda d: d.pop("ego_index"), r"^ego_index: missing", id="no-ego-index"),
    ],
)
def test_reading_a_bad_file_raises_scene_error(
    small_scene: Scene, edit: Callable[[dict[str, Any]], Any], pattern: str
) -> None:
    arrays = scene_to_npz_dict(small_scene)
    edit(arrays)
    with pytest.raises(SceneError, match=re.compile(pattern)):
        scene_from_npz_dict(arrays)


def test_loading_a_corrupt_scene_file_validates(tmp_path: Path, small_scene: Scene) -> None:
    arrays = scene_to_npz_dict(small_scene)
    arrays["types"] = np.array([1, 1, 9], np.int64)
    np.savez(tmp_path / "bad.npz", **arrays)  # type: ignore[arg-type]
    with pytest.raises(SceneError, match=r"^types: unknown agent type 9 at agent 2"):
        load_scene(tmp_path / "bad.npz")
