"""The `Scene` contract: validation (every failure names field, index and problem) and npz storage."""

from __future__ import annotations

import io
import re
import zipfile
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cbp_prio
import cbp_prio.scene as scene_mod
from cbp_prio.scene import (
    SCENE_FORMAT_VERSION,
    Scene,
    SceneError,
    load_scene,
    save_scene,
    scene_from_npz_dict,
    scene_to_npz_dict,
)

pytestmark = pytest.mark.runtime  # numpy + onnxruntime + hypothesis only: also runs in `make test-runtime`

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
        _chain(*(_drop(n) for n in ("future_xy", "future_valid", "lane_tl_state", "lane_is_intersection", "id_names"))),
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
        pytest.param(("future_xy", "future_valid", "lane_tl_state", "lane_is_intersection", "id_names"), id="none"),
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
        pytest.param(lambda d: d.update(format_version=np.asarray(99)), r"^format_version: file has 99", id="newer"),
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
    with pytest.raises(SceneError, match=r"bad\.npz: types: unknown agent type 9 at agent 2"):
        load_scene(tmp_path / "bad.npz")


# --- input hardening: malformed arrays and files are refused with the field named ---------------------------


def _lane(length_m: float) -> Mutation:
    def apply(kw: dict[str, Any]) -> None:
        kw["lane_xy"] = np.array([[[0.0, 0.0], [length_m, 0.0]]])
        kw["lane_valid"] = np.ones((1, 2), bool)
        kw["lane_tl_state"] = np.zeros(1, np.int64)
        kw["lane_is_intersection"] = np.zeros(1, bool)

    return apply


def _lanes_shape(num_lanes: int, num_points: int) -> Mutation:
    def apply(kw: dict[str, Any]) -> None:
        kw["lane_xy"] = np.zeros((num_lanes, num_points, 2))
        kw["lane_valid"] = np.ones((num_lanes, num_points), bool)
        kw["lane_tl_state"] = np.zeros(num_lanes, np.int64)
        kw["lane_is_intersection"] = np.zeros(num_lanes, bool)

    return apply


def _masked(name: str) -> Mutation:
    def apply(kw: dict[str, Any]) -> None:
        data = kw[name].copy()
        data[0, -1] = np.nan
        mask = np.zeros(data.shape, bool)
        mask[0, -1] = True
        kw[name] = np.ma.masked_array(data, mask=mask)

    return apply


# (id, mutation, message pattern): inputs a caller can get wrong, each refused naming the field
HARDENING_CASES: list[tuple[str, Mutation, str]] = [
    ("lane-zero-points", _lanes_shape(1, 0), r"^lane_xy: 1 lanes of 0 points"),
    ("nan-under-numpy-ma-mask", _masked("history_xy"), r"^history_xy: masked arrays are not accepted"),
    (
        "masked-valid",
        lambda kw: kw.update(history_valid=np.ma.masked_array(kw["history_valid"])),
        r"^history_valid: masked",
    ),
    (
        "ids-uint64-above-int64",
        _set("ids", np.array([2**63, 7, 55], np.uint64)),
        r"^ids: value 9223372036854775808 at index 0 does not fit int64",
    ),
    (
        "types-uint64-above-int64",
        _set("types", np.array([2**64 - 1, 1, 1], np.uint64)),
        r"^types: value 18446744073709551615",
    ),
    (
        "position-1e8-m",
        _put("history_xy", (0, -1, 0), 1e8),
        r"^history_xy: \|value\| 1e\+08 > 2e\+07 at agent 0, step \(5,\)",
    ),
    (
        "velocity-x1e30",
        lambda kw: kw.update(history_velocity=kw["history_velocity"] * 1e30),
        r"^history_velocity: \|value\| 5e\+30 > 200 at agent 0",
    ),
    ("future-1e300-m", _put("future_xy", (2, 0, 1), 1e300), r"^future_xy: \|value\| 1e\+300 > 2e\+07 at agent 2"),
    ("lane-point-1e8-m", _lane(1e8), r"^lane_xy: \|value\| 1e\+08 > 2e\+07 at lane 0, step \(1,\)"),
    ("size-2km", _put("size_lw", (0, 0), 2e3), r"^size_lw: agent 0 needs finite positive length/width <= MAX_SIZE_M"),
    ("lanes-over-cap", _lanes_shape(scene_mod.MAX_LANES + 1, 1), r"^lane_xy: 50001 lanes exceed the cap MAX_LANES"),
    (
        "points-per-lane-over-cap",
        _lanes_shape(1, scene_mod.MAX_POINTS_PER_LANE + 1),
        r"^lane_xy: 10001 points per lane exceed",
    ),
    (
        "lane-points-over-cap",
        _lanes_shape(1_000, 2_001),
        r"^lane_xy: 1000 x 2001 lane points exceed the cap MAX_LANE_POINTS",
    ),
    ("id-names-object", _set("id_names", np.array(["a", "b", "c"], dtype=object)), r"^id_names: expected a str array"),
]


@pytest.mark.parametrize(("mutation", "pattern"), [c[1:] for c in HARDENING_CASES], ids=[c[0] for c in HARDENING_CASES])
def test_hostile_input_raises_a_named_scene_error(
    scene_kwargs: dict[str, Any], mutation: Mutation, pattern: str
) -> None:
    kw = scene_kwargs
    mutation(kw)
    with pytest.raises(SceneError, match=pattern):
        Scene(**kw)


def test_values_at_the_caps_and_invalid_huge_values_are_accepted(scene_kwargs: dict[str, Any]) -> None:
    kw = scene_kwargs
    kw["history_xy"] = kw["history_xy"].copy()
    kw["history_xy"][0, -1] = [scene_mod.MAX_ABS_POSITION_M, -scene_mod.MAX_ABS_POSITION_M]
    kw["history_velocity"] = kw["history_velocity"].copy()
    kw["history_velocity"][2, 0] = 1e30  # agent 2 is invalid at step 0: never read
    kw["ids"] = np.array([2**63 - 1, 7, 55], np.uint64)
    scene = Scene(**kw)
    assert scene.ids.dtype == np.int64
    assert scene.ids[0] == 2**63 - 1


def test_scene_owns_read_only_copies_of_its_arrays(scene_kwargs: dict[str, Any]) -> None:
    kw = scene_kwargs
    before = kw["history_xy"][1, -1].copy()
    scene = Scene(**kw)
    # the caller mutating its arrays after construction must not change the scene
    kw["history_valid"][0, -1] = False
    kw["history_xy"][1, -1] = [1e9, 1e9]
    assert scene.history_valid[0, -1]
    np.testing.assert_array_equal(scene.history_xy[1, -1], before)
    for f in fields(Scene):
        value = getattr(scene, f.name)
        if isinstance(value, np.ndarray):
            assert not value.flags.writeable, f.name
            assert not np.shares_memory(value, kw[f.name]), f.name
    with pytest.raises(ValueError, match="read-only"):
        scene.history_valid[0, -1] = False


def test_read_only_scene_round_trips_through_to_arrays(small_scene: Scene) -> None:
    scene = small_scene
    again = Scene(**scene.to_arrays())
    _assert_scenes_equal(scene, again)
    assert isinstance(again.ego_index, int) and isinstance(again.dt_s, float)


def test_empty_lane_axis_is_still_valid(scene_kwargs: dict[str, Any]) -> None:
    kw = scene_kwargs
    _lanes_shape(0, 0)(kw)
    assert Scene(**kw).num_lanes == 0


def _truncate(keep: float) -> Callable[[bytes], bytes]:
    return lambda data: data[: int(len(data) * keep)]


def _npz_without(name: str) -> Callable[[bytes], bytes]:
    def edit(data: bytes) -> bytes:
        out = io.BytesIO()
        with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
            for info in src.infolist():
                if info.filename != name + ".npy":
                    dst.writestr(info, src.read(info))
        return out.getvalue()

    return edit


def _recompressed(compression: int) -> Callable[[bytes], bytes]:
    def edit(data: bytes) -> bytes:
        out = io.BytesIO()
        with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w", compression=compression) as dst:
            for info in src.infolist():
                dst.writestr(info.filename, src.read(info))
        return out.getvalue()

    return edit


# damaged scene files: (id, edit of the file bytes, message pattern after the file name)
BAD_FILE_CASES: list[tuple[str, Callable[[bytes], bytes], str]] = [
    ("empty", lambda data: b"", r"unreadable \(BadZipFile"),
    ("truncated-half", _truncate(0.5), r"unreadable \(BadZipFile"),
    ("truncated-tail", _truncate(0.995), r"unreadable"),
    ("not-a-zip", lambda data: b"\x93NUMPY" + data[:100], r"unreadable \(BadZipFile"),
    ("incomplete-no-history_xy", _npz_without("history_xy"), r"history_xy: missing from file"),
    ("incomplete-no-format", _npz_without("format_version"), r"format_version: missing"),
    (
        "bzip2-members",
        _recompressed(zipfile.ZIP_BZIP2),
        r"member 'format_version\.npy' is encrypted or uses an unsupported",
    ),
]


@pytest.mark.parametrize(("edit", "pattern"), [c[1:] for c in BAD_FILE_CASES], ids=[c[0] for c in BAD_FILE_CASES])
def test_unreadable_scene_file_raises_scene_error_naming_it(
    tmp_path: Path, small_scene: Scene, edit: Callable[[bytes], bytes], pattern: str
) -> None:
    good = save_scene(small_scene, tmp_path / "good.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(edit(good.read_bytes()))
    with pytest.raises(SceneError, match=re.escape(str(bad)) + r":.*" + pattern):
        load_scene(bad)


def test_a_header_claiming_a_huge_array_is_refused_before_allocating(tmp_path: Path, small_scene: Scene) -> None:
    good = save_scene(small_scene, tmp_path / "good.npz")
    out = io.BytesIO()
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            raw = src.read(info)
            if info.filename == "lane_xy.npy":
                header = np.lib.format.header_data_from_array_1_0(np.zeros((2, 5, 2)))
                header["shape"] = (10**12, 5, 2)
                buf = io.BytesIO()
                np.lib.format.write_array_header_1_0(buf, header)
                raw = buf.getvalue() + raw[len(buf.getvalue()) :]
            dst.writestr(info, raw)
    bad = tmp_path / "huge.npz"
    bad.write_bytes(out.getvalue())
    with pytest.raises(
        SceneError, match=r"huge\.npz: member 'lane_xy\.npy' unreadable .*header declares 80000000000000 B"
    ):
        load_scene(bad)


def test_a_compressed_scene_file_reads(tmp_path: Path, small_scene: Scene) -> None:
    np.savez_compressed(tmp_path / "z.npz", **scene_to_npz_dict(small_scene))  # type: ignore[arg-type]
    _assert_scenes_equal(load_scene(tmp_path / "z.npz"), small_scene)


def test_missing_scene_file_is_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        load_scene(tmp_path / "nope.npz")


@settings(max_examples=150, deadline=None)
@given(
    cut=st.floats(0.0, 1.0),
    flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=8),
)
def test_damaged_scene_files_give_a_scene_or_a_scene_error(
    tmp_path_factory: pytest.TempPathFactory,
    scene_kwargs_factory: Callable[[], dict[str, Any]],
    cut: float,
    flips: list[tuple[float, int]],
) -> None:
    folder = tmp_path_factory.mktemp("damaged")
    good = save_scene(Scene(**scene_kwargs_factory()), folder / "good.npz").read_bytes()
    data = bytearray(good[: max(0, int(len(good) * cut)) if cut < 1.0 else len(good)])
    for where, value in flips:
        if data:
            data[min(len(data) - 1, int(where * len(data)))] = value
    bad = folder / "bad.npz"
    bad.write_bytes(bytes(data))
    try:
        scene = load_scene(bad)
    except SceneError as e:
        assert str(bad) in str(e)
    else:
        assert isinstance(scene, Scene)


def test_mutating_the_callers_arrays_after_construction_does_not_change_select(
    scene_kwargs: dict[str, Any], tiny_model_dir: Path
) -> None:
    # `kw["history_valid"][0, -1] = False` after Scene(**kw) must not make select put agent 1 in the ego slot
    from cbp_prio.runtime import Predictor
    from cbp_prio.selection import select

    predictor = Predictor.load(tiny_model_dir)
    kw = scene_kwargs
    kw["ego_index"] = 0
    scene = Scene(**kw)
    before = select(scene, 2, predictor=predictor)
    kw["history_valid"][0, -1] = False
    kw["history_xy"][:] = 1e6
    after = select(scene, 2, predictor=predictor)
    assert after.ego_id == before.ego_id == 101
    np.testing.assert_array_equal(after.selected_ids, before.selected_ids)
    assert after.scores == before.scores
