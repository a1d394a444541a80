"""Argoverse 2 loader on the real sample scenario (../shared/fixtures/av2) and on small synthetic
scenarios written in the AV2 layout; plus ``cbp-prio show`` on the loaded scene."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbp_prio.config import AgentType, FeatureConfig, TrafficLightState
from cbp_prio.features import build_features
from cbp_prio.scene import Scene, SceneError, load_scene, save_scene, scene_to_npz_dict

pytest.importorskip("pyarrow", reason="the AV2 loader needs pyarrow (extra 'av2')")

from cbp_prio.sources.av2 import (  # noqa: E402  (after the importorskip on purpose)
    AV2_TYPE_SIZE_LW_M,
    lane_centerline,
    load_scenario,
    scenario_files,
)

SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def _raw_tracks(scenario_dir: Path) -> Any:
    import pyarrow.parquet as pq

    return pq.read_table(scenario_dir / f"scenario_{SCENARIO_ID}.parquet").to_pandas()


def _raw_map(scenario_dir: Path) -> dict[str, Any]:
    with (scenario_dir / f"log_map_archive_{SCENARIO_ID}.json").open() as fh:
        return dict(json.load(fh))


# ---------------------------------------------------------------- the real scenario


def test_shapes_and_rate(av2_scene: Scene) -> None:
    s = av2_scene
    assert s.dt_s == pytest.approx(0.2)
    assert s.history_steps == 6
    assert s.future_xy is not None and s.future_valid is not None
    assert s.future_xy.shape == (s.num_agents, 30, 2)
    assert s.ids.dtype == np.int64 and s.types.dtype == np.int64


def test_agents_present_now(av2_scene: Scene) -> None:
    # The fixture README: 25 tracks at timestep 49. One more track (seen at 39..47, gone by 49)
    # is kept as history-only context, so A = 26 while 25 are valid at the current step.
    assert int(av2_scene.current_valid.sum()) == 25
    assert av2_scene.num_agents == 26


def test_types_mapped_to_waymo_enum(av2_scene: Scene, av2_scenario_dir: Path) -> None:
    now = av2_scene.current_valid
    counts = Counter(AgentType(int(t)).name for t in av2_scene.types[now])
    # 17 vehicles (AV included), 5 pedestrians, 2 riderless bicycles -> cyclist, 1 static -> other.
    assert counts == {"VEHICLE": 17, "PEDESTRIAN": 5, "CYCLIST": 2, "OTHER": 1}
    raw = _raw_tracks(av2_scenario_dir).groupby("track_id").object_type.first()
    expected = {"vehicle": 1, "pedestrian": 2, "riderless_bicycle": 3, "static": 4, "background": 4}
    assert av2_scene.id_names is not None
    for name, t, size in zip(av2_scene.id_names, av2_scene.types, av2_scene.size_lw, strict=True):
        kind = raw[str(name)]
        assert t == expected[kind], name
        np.testing.assert_array_equal(size, AV2_TYPE_SIZE_LW_M.get(kind, (1.0, 1.0)))


def test_ids_are_sorted_order_of_all_track_names(av2_scene: Scene, av2_scenario_dir: Path) -> None:
    all_names = sorted(_raw_tracks(av2_scenario_dir).track_id.unique())
    assert av2_scene.id_names is not None
    names = [str(n) for n in av2_scene.id_names]
    np.testing.assert_array_equal(av2_scene.ids, [all_names.index(n) for n in names])
    assert names == sorted(names)
    assert len(set(av2_scene.ids.tolist())) == av2_scene.num_agents


def test_ego_is_the_av_and_valid_everywhere(av2_scene: Scene) -> None:
    s = av2_scene
    assert s.id_names is not None and s.id_names[s.ego_index] == "AV"
    assert s.types[s.ego_index] == AgentType.VEHICLE
    assert s.history_valid[s.ego_index].all()
    assert s.future_valid is not None and s.future_valid[s.ego_index].all()


def test_resampling_takes_every_second_step_ending_at_49(av2_scene: Scene, av2_scenario_dir: Path) -> None:
    df = _raw_tracks(av2_scenario_dir)
    s = av2_scene
    assert s.id_names is not None and s.future_xy is not None and s.future_valid is not None
    for i in range(s.num_agents):
        track = df[df.track_id == s.id_names[i]].set_index("timestep")
        for k, t in enumerate(range(39, 50, 2)):
            assert s.history_valid[i, k] == (t in track.index)
            if t in track.index:
                row = track.loc[t]
                np.testing.assert_allclose(s.history_xy[i, k], [row.position_x, row.position_y])
                assert s.history_heading[i, k] == pytest.approx(row.heading)
                np.testing.assert_allclose(s.history_velocity[i, k], [row.velocity_x, row.velocity_y])
        for k, t in enumerate(range(51, 110, 2)):
            assert s.future_valid[i, k] == (t in track.index)
            if t in track.index:
                np.testing.assert_allclose(s.future_xy[i, k], [track.loc[t].position_x, track.loc[t].position_y])


def test_heading_consistent_with_motion_for_moving_vehicles(av2_scene: Scene) -> None:
    s = av2_scene
    checked = 0
    for i in np.flatnonzero(s.types == AgentType.VEHICLE):
        for k in range(s.history_steps - 1):
            if not (s.history_valid[i, k] and s.history_valid[i, k + 1]):
                continue
            step = s.history_xy[i, k + 1] - s.history_xy[i, k]
            vel = s.history_velocity[i, k + 1]
            # Moving = over 2 m/s both by displacement and by reported velocity: the fragment track
            # 139613 drifts ~2 m/s backwards in position while its velocity is ~0 (tracker noise).
            if np.linalg.norm(step) < 0.4 or np.linalg.norm(vel) < 2.0:
                continue
            motion = np.arctan2(step[1], step[0])
            diff = np.angle(np.exp(1j * (motion - s.history_heading[i, k + 1])))
            assert abs(diff) < 0.3, f"agent {s.id_names[i] if s.id_names is not None else i} step {k}"
            vdiff = np.angle(np.exp(1j * (np.arctan2(vel[1], vel[0]) - s.history_heading[i, k + 1])))
            assert abs(vdiff) < 0.3
            checked += 1
    assert checked >= 10  # the check is not vacuous


def test_lanes_from_71_segments(av2_scene: Scene, av2_scenario_dir: Path) -> None:
    s = av2_scene
    segments = _raw_map(av2_scenario_dir)["lane_segments"]
    assert len(segments) == 71
    assert s.lane_xy.shape == (82, 16, 2)  # 71 segments, the longer ones cut into <= 30 m pieces
    assert s.lane_valid.all()
    piece_len = np.linalg.norm(np.diff(s.lane_xy, axis=1), axis=-1).sum(axis=1)
    assert (piece_len <= 30.0 + 1e-6).all()
    assert s.lane_tl_state is not None and (s.lane_tl_state == TrafficLightState.NONE).all()
    assert s.lane_is_intersection is not None
    assert int(s.lane_is_intersection.sum()) >= sum(seg["is_intersection"] for seg in segments.values())


def test_lane_centreline_matches_published_centerline(av2_scenario_dir: Path) -> None:
    segments = _raw_map(av2_scenario_dir)["lane_segments"]
    worst = 0.0
    for seg in segments.values():
        left = np.array([[p["x"], p["y"]] for p in seg["left_lane_boundary"]])
        right = np.array([[p["x"], p["y"]] for p in seg["right_lane_boundary"]])
        published = np.array([[p["x"], p["y"]] for p in seg["centerline"]])
        ours = lane_centerline(left, right)
        np.testing.assert_allclose(ours[[0, -1]], published[[0, -1]], atol=0.25)
        worst = max(worst, float(_distance_to_polyline(ours, published).max()))
    assert worst < 0.25


def _distance_to_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(((points[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.asarray(np.linalg.norm(points[:, None] - closest, axis=-1).min(axis=1))


def test_build_features_on_the_av2_scene(av2_scene: Scene) -> None:
    cfg = FeatureConfig()
    f = build_features(av2_scene, cfg)
    assert f.num_agents == 25
    assert f.agent_index[0] == av2_scene.ego_index
    np.testing.assert_allclose(f.agent_xy[0], [0.0, 0.0], atol=1e-4)
    assert f.invalid_ids.size == 1 and f.dropped_ids.size == 0
    assert 0 < f.lane_points.shape[0] <= cfg.max_lanes
    assert np.isfinite(f.agent_history).all() and np.isfinite(f.lane_points).all()
    assert f.future_xy is not None and f.future_valid is not None
    assert f.future_xy.shape == (25, cfg.future_steps, 2)
    assert f.future_valid[0, :30].all() and not f.future_valid[:, 30:].any()  # AV2 has 6 s of future
    assert f.lane_points[..., 8].max() == 1.0  # junction flag reaches the features


def test_save_load_round_trip(av2_scene: Scene, tmp_path: Path) -> None:
    loaded = load_scene(save_scene(av2_scene, tmp_path / "av2.npz"))
    a, b = scene_to_npz_dict(av2_scene), scene_to_npz_dict(loaded)
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype, key
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_other_rates_follow_the_config(av2_scenario_dir: Path) -> None:
    s = load_scenario(av2_scenario_dir, FeatureConfig(dt_s=0.1, history_steps=11, lane_points=8))
    assert (s.history_steps, s.lane_xy.shape[1]) == (11, 8)
    assert s.dt_s == pytest.approx(0.1)
    assert s.future_xy is not None and s.future_xy.shape[1] == 60
    with pytest.raises(SceneError, match=r"parquet: dt_s: 0.25 s is not a multiple"):
        load_scenario(av2_scenario_dir, FeatureConfig(dt_s=0.25))
    with pytest.raises(SceneError, match=r"parquet: history_steps: 30 steps"):
        load_scenario(av2_scenario_dir, FeatureConfig(history_steps=30))


# ---------------------------------------------------------------- missing files


def _link(src: Path, dst_dir: Path) -> None:
    (dst_dir / src.name).symlink_to(src)


def test_missing_parquet_names_the_file(av2_scenario_dir: Path, tmp_path: Path) -> None:
    _link(av2_scenario_dir / f"log_map_archive_{SCENARIO_ID}.json", tmp_path)
    with pytest.raises(FileNotFoundError, match=r"scenario_<id>\.parquet"):
        load_scenario(tmp_path)


def test_missing_map_names_the_file(av2_scenario_dir: Path, tmp_path: Path) -> None:
    _link(av2_scenario_dir / f"scenario_{SCENARIO_ID}.parquet", tmp_path)
    with pytest.raises(FileNotFoundError, match=rf"log_map_archive_{SCENARIO_ID}\.json"):
        load_scenario(tmp_path)


def test_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_scenario(tmp_path / "nope")


def test_scenario_files(av2_scenario_dir: Path) -> None:
    parquet, log_map = scenario_files(av2_scenario_dir)
    assert parquet.name == f"scenario_{SCENARIO_ID}.parquet"
    assert log_map.name == f"log_map_archive_{SCENARIO_ID}.json"


# ---------------------------------------------------------------- synthetic scenarios


def _write_scenario(folder: Path, tracks: dict[str, tuple[str, list[int]]], lanes: dict[str, Any]) -> Path:
    """A scenario in the AV2 layout: each track moves +x at 10 m/s over the given timesteps."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows: dict[str, list[Any]] = {
        k: []
        for k in (
            "track_id",
            "object_type",
            "timestep",
            "position_x",
            "position_y",
            "heading",
            "velocity_x",
            "velocity_y",
            "observed",
        )
    }
    for lane_y, (track_id, (kind, steps)) in enumerate(tracks.items()):
        for t in steps:
            rows["track_id"].append(track_id)
            rows["object_type"].append(kind)
            rows["timestep"].append(t)
            rows["position_x"].append(t * 1.0)
            rows["position_y"].append(float(lane_y))
            rows["heading"].append(0.0)
            rows["velocity_x"].append(10.0)
            rows["velocity_y"].append(0.0)
            rows["observed"].append(t <= 49)
    folder.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(rows), folder / "scenario_synthetic.parquet")
    with (folder / "log_map_archive_synthetic.json").open("w") as fh:
        json.dump({"lane_segments": lanes, "drivable_areas": {}, "pedestrian_crossings": {}}, fh)
    return folder


def _segment(left: list[tuple[float, float]], right: list[tuple[float, float]], junction: bool) -> dict[str, Any]:
    def pts(xy: list[tuple[float, float]]) -> list[dict[str, float]]:
        return [{"x": x, "y": y, "z": 0.0} for x, y in xy]

    return {"left_lane_boundary": pts(left), "right_lane_boundary": pts(right), "is_intersection": junction}


ALL = list(range(110))


def test_synthetic_type_mapping_sizes_and_alignment(tmp_path: Path) -> None:
    kinds = [
        "vehicle",
        "bus",
        "pedestrian",
        "cyclist",
        "motorcyclist",
        "riderless_bicycle",
        "static",
        "background",
        "construction",
        "unknown",
        "something_new",
    ]
    tracks: dict[str, tuple[str, list[int]]] = {"AV": ("vehicle", ALL)}
    tracks.update({f"t{i:02d}": (k, ALL) for i, k in enumerate(kinds)})
    tracks["late"] = ("vehicle", list(range(60, 110)))  # future only: not an agent
    tracks["odd"] = ("vehicle", [40, 42, 44, 46, 48, 50])  # between the 5 Hz samples: not an agent
    tracks["gone"] = ("pedestrian", list(range(30, 44)))  # seen at 39..43 only
    lanes = {
        "20": _segment([(0.0, 1.0), (100.0, 1.0)], [(0.0, -1.0), (50.0, -1.0), (100.0, -1.0)], False),
        "3": _segment([(0.0, 10.0), (10.0, 10.0)], [(0.0, 8.0), (10.0, 8.0)], True),
    }
    scene = load_scenario(_write_scenario(tmp_path / "syn", tracks, lanes))
    assert scene.id_names is not None
    names = [str(n) for n in scene.id_names]
    assert "late" not in names and "odd" not in names and "gone" in names
    by_name = dict(zip(names, range(len(names)), strict=True))
    expected = {
        "vehicle": 1,
        "bus": 1,
        "pedestrian": 2,
        "cyclist": 3,
        "motorcyclist": 3,
        "riderless_bicycle": 3,
        "static": 4,
        "background": 4,
        "construction": 4,
        "unknown": 4,
        "something_new": 4,
    }
    sizes = {
        "vehicle": (4.5, 2.0),
        "bus": (12.0, 2.5),
        "pedestrian": (0.5, 0.5),
        "cyclist": (2.0, 0.7),
        "motorcyclist": (2.0, 0.7),
        "riderless_bicycle": (2.0, 0.7),
    }
    for i, kind in enumerate(kinds):
        a = by_name[f"t{i:02d}"]
        assert scene.types[a] == expected[kind], kind
        np.testing.assert_array_equal(scene.size_lw[a], sizes.get(kind, (1.0, 1.0)))
    ego = scene.ego_index
    assert names[ego] == "AV"
    np.testing.assert_allclose(scene.history_xy[ego, :, 0], [39, 41, 43, 45, 47, 49])
    assert scene.future_xy is not None and scene.future_valid is not None
    np.testing.assert_allclose(scene.future_xy[ego, :, 0], np.arange(51, 110, 2))
    g = by_name["gone"]
    np.testing.assert_array_equal(scene.history_valid[g], [True, True, True, False, False, False])
    assert not scene.future_valid[g].any()
    np.testing.assert_array_equal(scene.history_xy[g, 3:], 0.0)  # invalid entries are zero
    # Lanes in numeric id order ("3" before "20"); the 100 m lane gives 4 pieces of 25 m.
    assert scene.lane_xy.shape == (5, 16, 2)
    assert scene.lane_is_intersection is not None
    np.testing.assert_array_equal(scene.lane_is_intersection, [True, False, False, False, False])
    np.testing.assert_allclose(scene.lane_xy[0, :, 1], 9.0)
    np.testing.assert_allclose(scene.lane_xy[1:, :, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(scene.lane_xy[1:, [0, -1], 0], [[0, 25], [25, 50], [50, 75], [75, 100]], atol=1e-9)


def test_synthetic_without_av_raises(tmp_path: Path) -> None:
    folder = _write_scenario(tmp_path / "noav", {"a": ("vehicle", ALL)}, {})
    with pytest.raises(SceneError, match=r"no track with id 'AV'"):
        load_scenario(folder)


def test_synthetic_map_without_lanes(tmp_path: Path) -> None:
    scene = load_scenario(_write_scenario(tmp_path / "nolanes", {"AV": ("vehicle", ALL)}, {}))
    assert scene.num_agents == 1 and scene.lane_xy.shape == (0, 16, 2)
    assert build_features(scene).num_agents == 1


def test_centerline_of_unequal_boundaries() -> None:
    left = np.array([[0.0, 2.0], [10.0, 2.0]])
    right = np.array([[0.0, 0.0], [4.0, 0.0], [7.0, 0.0], [10.0, 0.0]])
    c = lane_centerline(left, right)
    np.testing.assert_allclose(c[:, 1], 1.0)
    np.testing.assert_allclose(c[[0, -1], 0], [0.0, 10.0])
    assert np.all(np.diff(c[:, 0]) > 0)


def test_import_stays_light() -> None:
    code = (
        "import sys, cbp_prio, cbp_prio.sources.av2, cbp_prio.viz, cbp_prio.viz.cli\n"
        "heavy = [m for m in ('pyarrow', 'matplotlib', 'pandas', 'torch') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------- cbp-prio show


@pytest.fixture
def _matplotlib() -> None:
    pytest.importorskip("matplotlib", reason="plots need matplotlib (extra 'plots')")


def _png(path: Path) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.usefixtures("_matplotlib")
def test_show_renders_av2_folder_npz_and_shard(av2_scenario_dir: Path, av2_scene: Scene, tmp_path: Path) -> None:
    from cbp_prio.cli import main

    assert main(["show", str(av2_scenario_dir), "-o", str(tmp_path / "folder.png")]) == 0
    _png(tmp_path / "folder.png")
    npz = save_scene(av2_scene, tmp_path / "scene.npz")
    assert main(["show", str(npz), "-o", str(tmp_path / "npz.png"), "--highlight", "3", "--labels"]) == 0
    _png(tmp_path / "npz.png")
    # A shard in the documented layout: scene i under prefix s{i:04d}/.
    shard = tmp_path / "shard-00000.npz"
    arrays = {**scene_to_npz_dict(av2_scene, "s0000/"), **scene_to_npz_dict(av2_scene, "s0001/")}
    np.savez(shard, **arrays)  # type: ignore[arg-type]
    assert main(["show", str(shard), "--index", "1", "-o", str(tmp_path / "shard.png")]) == 0
    _png(tmp_path / "shard.png")
    assert main(["show", str(shard), "-o", str(tmp_path / "x.png")]) == 2  # --index missing
    assert main(["show", str(shard), "--index", "5", "-o", str(tmp_path / "x.png")]) == 2
    assert main(["show", str(tmp_path / "missing.npz"), "-o", str(tmp_path / "x.png")]) == 2
    assert not (tmp_path / "x.png").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


@pytest.mark.usefixtures("_matplotlib")
def test_plot_scene_with_predictions_and_highlights(av2_scene: Scene, tmp_path: Path) -> None:
    from cbp_prio.viz import PlotOptions, plot_scene, save_scene_plot
    from cbp_prio.viz.scene_plot import prediction_modes

    f = build_features(av2_scene)
    ego_id = av2_scene.ego_id
    other = int(av2_scene.ids[f.agent_index[1]])
    straight = np.stack([np.linspace(1, 30, 30), np.zeros(30)], axis=-1)
    means = np.stack([straight, straight * [1.0, 0.0] + [0.0, 3.0]])  # (K=2, F=30, 2) in the ego frame
    gmms = {ego_id: (means, np.array([0.8, 0.2])), other: means[0]}
    ax = plot_scene(av2_scene, gmms=gmms, gmm_frame=f.frame, options=PlotOptions(highlight_ids=(other,), title="t"))
    assert ax.get_title() == "t"
    x0, x1 = ax.get_xlim()
    assert x1 - x0 == pytest.approx(120.0)
    legend = ax.get_legend()
    assert legend is not None
    labels = [t.get_text() for t in legend.get_texts()]
    assert {"ego", "highlighted", "prediction (alpha = prob.)", "ground-truth future"} <= set(labels)
    out = save_scene_plot(av2_scene, tmp_path / "p.png", gmms=[means], gmm_frame=f.frame)
    _png(out)
    m, p = prediction_modes(type("G", (), {"means": means, "logits": np.array([0.0, 0.0])})())
    np.testing.assert_allclose(p, [0.5, 0.5])
    with pytest.raises(ValueError, match="expected .K, F, 2."):
        prediction_modes(np.zeros((3, 2, 2, 2, 2)))


@pytest.mark.usefixtures("_matplotlib")
def test_plot_scene_accepts_a_batched_trajectory_gmm(av2_scene: Scene) -> None:
    gmm_module = pytest.importorskip("cbp_prio.gmm")
    from cbp_prio.viz import plot_scene
    from cbp_prio.viz.scene_plot import prediction_modes

    N, K, F = 2, 3, 10
    rng = np.random.default_rng(0)
    gmm = gmm_module.TrajectoryGMM(
        logits=rng.normal(size=(N, K)),
        means=np.cumsum(rng.normal(size=(N, K, F, 2)), axis=2),
        log_sigmas=np.zeros((N, K, F, 2)),
        rho=np.zeros((N, K, F)),
    )
    frame = build_features(av2_scene).frame
    ax = plot_scene(av2_scene, gmms=gmm, gmm_frame=frame)
    assert len(ax.lines) >= N * K
    means, probs = prediction_modes(gmm[0])
    assert means.shape == (K, F, 2)
    np.testing.assert_allclose(probs, gmm.mode_probs()[0], rtol=1e-12)


# ---------------------------------------------------------------- hostile files: huge geometry, bad content

ROAD = {"1": _segment([(0.0, 1.0), (40.0, 1.0)], [(0.0, -1.0), (40.0, -1.0)], False)}


def _edit_tracks(folder: Path, edit: Any) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = folder / "scenario_synthetic.parquet"
    rows = pq.read_table(path).to_pydict()
    edit(rows)
    pq.write_table(pa.table(rows), path)


def _set_row(track: str, timestep: int, column: str, value: Any) -> Any:
    def edit(rows: dict[str, list[Any]]) -> None:
        for i, (tid, t) in enumerate(zip(rows["track_id"], rows["timestep"], strict=True)):
            if tid == track and t == timestep:
                rows[column][i] = value

    return edit


def _map_text(folder: Path) -> Path:
    return folder / "log_map_archive_synthetic.json"


def _boundary_point(seg: str, side: str, point: int, **xy: Any) -> Any:
    def edit(folder: Path) -> None:
        log_map = json.loads(_map_text(folder).read_text())
        log_map["lane_segments"][seg][f"{side}_lane_boundary"][point].update(xy)
        _map_text(folder).write_text(json.dumps(log_map))

    return edit


def _truncate_file(name: str, keep: float) -> Any:
    def edit(folder: Path) -> None:
        path = folder / name
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * keep)])

    return edit


def _replace_bytes(name: str, old: bytes, new: bytes) -> Any:
    def edit(folder: Path) -> None:
        path = folder / name
        path.write_bytes(path.read_bytes().replace(old, new))

    return edit


# (id, edit of the scenario folder, SceneError pattern): each names the file and what is wrong
BAD_FOLDER_CASES: list[tuple[str, Any, str]] = [
    (
        "map-json-truncated",
        _truncate_file("log_map_archive_synthetic.json", 0.6),
        r"log_map_archive_synthetic\.json: unreadable map JSON \(JSONDecodeError",
    ),
    (
        "map-json-empty",
        _truncate_file("log_map_archive_synthetic.json", 0.0),
        r"log_map_archive_synthetic\.json: unreadable map JSON",
    ),
    (
        "map-json-a-list",
        lambda f: _map_text(f).write_text("[1, 2]"),
        r"log_map_archive_synthetic\.json: the map JSON is a list",
    ),
    (
        "boundary-x-nan-string",
        _boundary_point("1", "left", 0, x="nan"),
        r"lane segment 1 has a malformed boundary \(point 0 is not finite\)",
    ),
    (
        "boundary-x-not-a-number",
        _boundary_point("1", "right", 1, x="east"),
        r"lane segment 1 has a malformed boundary \(could not convert",
    ),
    ("boundary-x-null", _boundary_point("1", "right", 1, x=None), r"lane segment 1 has a malformed boundary"),
    (
        "boundary-point-moved-1e7-m",
        _boundary_point("1", "right", 1, x=1e7),
        r"lane segment 1 has a malformed boundary \(boundary is 1e\+07 m long, over AV2_MAX_BOUNDARY_M",
    ),
    (
        "boundary-point-beyond-position-cap",
        _boundary_point("1", "left", 1, y=-3e7),
        r"lane segment 1 .*point 1 lies beyond MAX_ABS_POSITION_M",
    ),
    (
        "parquet-truncated",
        _truncate_file("scenario_synthetic.parquet", 0.5),
        r"scenario_synthetic\.parquet: unreadable parquet",
    ),
    (
        "parquet-empty",
        _truncate_file("scenario_synthetic.parquet", 0.0),
        r"scenario_synthetic\.parquet: unreadable parquet",
    ),
    (
        "parquet-column-name-not-utf8",
        _replace_bytes("scenario_synthetic.parquet", b"position_x", b"position\xafx"),
        r"scenario_synthetic\.parquet: unreadable parquet \(UnicodeDecodeError",
    ),
    (
        "ego-now-nan",
        lambda f: _edit_tracks(f, _set_row("AV", 49, "position_x", float("nan"))),
        r"scenario_synthetic\.parquet: the 'AV' row at timestep 49 .* non-finite",
    ),
    (
        "ego-now-velocity-1e30",
        lambda f: _edit_tracks(f, _set_row("AV", 49, "velocity_y", 1e30)),
        r"the 'AV' row at timestep 49",
    ),
]


@pytest.mark.parametrize(("edit", "pattern"), [c[1:] for c in BAD_FOLDER_CASES], ids=[c[0] for c in BAD_FOLDER_CASES])
def test_hostile_scenario_folder_raises_a_scene_error_naming_the_file(tmp_path: Path, edit: Any, pattern: str) -> None:
    folder = _write_scenario(tmp_path / "bad", {"AV": ("vehicle", ALL), "car": ("vehicle", ALL)}, ROAD)
    edit(folder)
    with pytest.raises(SceneError, match=pattern):
        load_scenario(folder)


# (id, track, timestep, column, value, (agent slot) expected invalid): a bad row invalidates that step only
BAD_ROW_CASES: list[tuple[str, str, int, str, Any, int]] = [
    ("future-nan-position", "car", 71, "position_y", float("nan"), 6 + (71 - 51) // 2),
    ("future-inf-velocity", "car", 109, "velocity_x", float("inf"), 6 + 29),
    ("future-nan-heading", "AV", 51, "heading", float("nan"), 6),
    ("future-position-1e30", "car", 99, "position_x", 1e30, 6 + 24),
    ("history-nan-position", "car", 41, "position_x", float("nan"), 1),
    ("history-null-velocity", "car", 45, "velocity_y", None, 3),
    ("history-speed-over-cap", "car", 39, "velocity_x", 5e3, 0),
]


@pytest.mark.parametrize(
    ("track", "timestep", "column", "value", "slot"), [c[1:] for c in BAD_ROW_CASES], ids=[c[0] for c in BAD_ROW_CASES]
)
def test_a_bad_row_invalidates_that_step_only(
    tmp_path: Path, track: str, timestep: int, column: str, value: Any, slot: int
) -> None:
    tracks = {"AV": ("vehicle", ALL), "car": ("vehicle", ALL)}
    good = load_scenario(_write_scenario(tmp_path / "good", tracks, ROAD))
    folder = _write_scenario(tmp_path / "bad", tracks, ROAD)
    _edit_tracks(folder, _set_row(track, timestep, column, value))
    scene = load_scenario(folder)
    assert scene.future_valid is not None and good.future_valid is not None and good.future_xy is not None
    a = scene.index_of(good.ids[[str(n) for n in np.asarray(good.id_names)].index(track)])
    valid = np.concatenate([scene.history_valid, scene.future_valid], axis=1)
    good_valid = np.concatenate([good.history_valid, good.future_valid], axis=1)
    expected = good_valid.copy()
    expected[a, slot] = False
    np.testing.assert_array_equal(valid, expected)
    assert scene.future_xy is not None
    np.testing.assert_array_equal(scene.future_xy[scene.future_valid], good.future_xy[scene.future_valid])


def test_a_long_but_plausible_boundary_still_loads(tmp_path: Path) -> None:
    lanes = {"1": _segment([(0.0, 1.0), (1500.0, 1.0)], [(0.0, -1.0), (1500.0, -1.0)], False)}
    scene = load_scenario(_write_scenario(tmp_path / "long", {"AV": ("vehicle", ALL)}, lanes))
    assert scene.num_lanes == 50  # 1500 m in pieces of 30 m


def test_scene_check_failures_name_the_parquet(tmp_path: Path) -> None:
    # 1,700 segments of 900 m = 51,000 pieces of 30 m: over MAX_LANES, found by the Scene's own check
    lanes = {
        str(i): _segment([(0.0, i + 1.0), (900.0, i + 1.0)], [(0.0, float(i)), (900.0, float(i))], False)
        for i in range(1700)
    }
    folder = _write_scenario(tmp_path / "many", {"AV": ("vehicle", ALL)}, lanes)
    with pytest.raises(SceneError, match=r"scenario_synthetic\.parquet: lane_xy: 51000 lanes exceed the cap MAX_LANES"):
        load_scenario(folder)
