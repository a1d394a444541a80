"""SUMO generator: a tiny generation end to end, determinism, resume, and the source conversions."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from cbp_prio.config import FUTURE_STEPS, HISTORY_STEPS, AgentType, TrafficLightState  # noqa: E402
from cbp_prio.sources.shards import ShardError, file_sha256, iter_scenes, list_shards, load_index, read_shard  # noqa: E402
from cbp_prio.sources.sumo import cli  # noqa: E402
from cbp_prio.sources.sumo.generate import (  # noqa: E402
    TEST_SEED_MIN,
    GenerateConfig,
    generate,
    plan_units,
    unit_seed,
)
from cbp_prio.sources.sumo.networks import NETWORK_KINDS, network_spec  # noqa: E402
from cbp_prio.sources.sumo.simulate import _CHAR_RANK, _RANK_TO_STATE, _dense, _TlTable  # noqa: E402

# seed 2008: unit 0 is a roundabout (small network, fast); one simulation fills both shards
CFG = GenerateConfig(scenes=20, seed=2008, shard_size=10, shards_per_unit=2, warmup_s=30.0)


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("gen") / "data"
    index = generate(out, CFG, workers=1, progress=False)
    assert index["complete"]
    return out


def test_scenes_are_valid(generated: Path) -> None:
    scenes = list(iter_scenes(generated))
    assert len(scenes) == 20
    moving = intersections = 0
    for s in scenes:
        a = s.num_agents
        assert s.history_xy.shape == (a, HISTORY_STEPS, 2)
        assert s.future_xy is not None and s.future_valid is not None
        assert s.future_xy.shape == (a, FUTURE_STEPS, 2)
        assert s.dt_s == pytest.approx(0.2)
        assert s.ego_index == 0 and s.history_valid[0].all() and s.future_valid[0].all()
        assert (s.types == int(AgentType.VEHICLE)).all()
        assert len(set(s.ids.tolist())) == a <= 64
        assert s.num_lanes > 0 and s.lane_xy.shape[1:] == (16, 2) and s.lane_valid.all()
        assert s.lane_tl_state is not None and s.lane_is_intersection is not None
        intersections += int(s.lane_is_intersection.sum())
        assert ((s.size_lw > 1.0) & (s.size_lw < 20.0)).all()
        # all agents within ~100 m of the ego at the current time
        assert (np.linalg.norm(s.current_xy - s.current_xy[0], axis=1) <= 100.0 + 1e-3).all()
        # heading agrees with the direction of motion for moving vehicles
        xy = np.concatenate([s.history_xy, s.future_xy], axis=1)
        valid = np.concatenate([s.history_valid, s.future_valid], axis=1)
        step = xy[:, HISTORY_STEPS] - xy[:, HISTORY_STEPS - 1]
        ok = valid[:, HISTORY_STEPS] & valid[:, HISTORY_STEPS - 1] & (np.linalg.norm(step, axis=1) > 1.0)
        direction = np.arctan2(step[ok, 1], step[ok, 0])
        err = np.abs((direction - s.history_heading[ok, -1] + math.pi) % (2 * math.pi) - math.pi)
        assert (err < np.radians(25)).all()
        moving += int(ok.sum())
        # velocity = speed along heading
        v = s.history_velocity[:, -1]
        speed = np.linalg.norm(v, axis=1)
        h = s.history_heading[:, -1]
        moving_now = s.current_valid & (speed > 0.5)
        np.testing.assert_allclose(v[moving_now, 0], speed[moving_now] * np.cos(h[moving_now]), atol=1e-3)
    assert moving > 20
    assert intersections > 0


def test_index_counts(generated: Path) -> None:
    index = load_index(generated)
    assert [r["num_scenes"] for r in index["shards"]] == [10, 10]
    assert index["summary"]["num_scenes"] == 20
    assert index["arguments"]["seed"] == 2008
    assert index["shards"][0]["network_kind"] == "roundabout"
    for rec in index["shards"]:
        scenes = read_shard(generated / rec["file"])
        assert rec["agents_per_scene"] == [s.num_agents for s in scenes]
        assert set(rec["interactions"]) == {"leader_follower", "yielding", "lane_change"}
    assert 0.0 <= index["summary"]["interaction_share"]["leader_follower"] <= 1.0


def test_same_seed_same_bytes(generated: Path, tmp_path: Path) -> None:
    other = tmp_path / "again"
    generate(other, CFG, workers=1, progress=False)
    for a, b in zip(list_shards(generated), list_shards(other), strict=True):
        assert a.read_bytes() == b.read_bytes()


def test_resume_restores_deleted_and_partial(generated: Path, tmp_path: Path) -> None:
    import shutil

    work = tmp_path / "resume"
    shutil.copytree(generated, work)
    before = {p.name: file_sha256(p) for p in list_shards(work)}
    (work / "shard-00001.npz").unlink()
    (work / ".tmp-shard-00001.npz.abc.part").write_bytes(b"half a shard")
    (work / "shard-00000.npz").write_bytes(b"corrupted")  # listed but hash no longer matches
    index = generate(work, CFG, workers=1, progress=False)
    assert index["complete"]
    after = {p.name: file_sha256(p) for p in list_shards(work)}
    assert after == before
    assert not list(work.glob(".tmp-*"))
    assert sorted(p.name for p in work.glob("shard-*.npz")) == ["shard-00000.npz", "shard-00001.npz"]
    assert len(list(iter_scenes(work))) == 20


def test_resume_refuses_other_arguments(generated: Path, tmp_path: Path) -> None:
    import shutil

    work = tmp_path / "other-args"
    shutil.copytree(generated, work)
    with pytest.raises(ShardError, match="index.json.*different arguments"):
        generate(work, GenerateConfig(scenes=30, seed=2008, shard_size=10), workers=1, progress=False)


def test_cli_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--out", str(tmp_path / "c"), "--scenes", "5", "--seed", "2008",
                              "--workers", "1", "--no-progress"])
    assert cli.run(args) == 0
    assert "leader_follower" in capsys.readouterr().out
    assert load_index(tmp_path / "c")["summary"]["num_scenes"] == 5


def test_cli_with_a_relative_out_leaves_nothing_in_the_working_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--out", "rel", "--scenes", "3", "--seed", "2009", "--workers", "1", "--no-progress"])
    assert cli.run(args) == 0
    assert load_index(tmp_path / "rel")["summary"]["num_scenes"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rel"]  # no stray routes.rou.xml


def test_seeds_of_train_and_test_never_meet() -> None:
    assert unit_seed(TEST_SEED_MIN - 1, 99_999) < unit_seed(TEST_SEED_MIN, 0)
    with pytest.raises(ValueError):
        unit_seed(1, 100_000)
    units = plan_units(GenerateConfig(scenes=1234, seed=3, shard_size=500))
    assert [u.shards for u in units] == [((0, 500),), ((1, 500),), ((2, 234),)]
    assert [u.seed for u in units] == [300_000, 300_001, 300_002]
    assert {network_spec(s).kind for s in range(200)} == set(NETWORK_KINDS)


def test_angle_and_front_bumper_conversion() -> None:
    # SUMO angle 0 = north, 90 = east; position is the front bumper
    vals = np.array([[10.0, 20.0, 0.0, 5.0, 1.0], [0.0, 0.0, 90.0, 3.0, 2.0], [0.0, 0.0, 225.0, 1.0, 0.0]])
    frames = {4: (np.array([0, 1, 2]), vals, np.array([0, -1, 0]))}
    table = _TlTable.__new__(_TlTable)
    table.lane_has_tl = np.zeros(1, dtype=bool)
    w = _dense(frames, 4, 4, [7, 8, 9], [4.0, 10.0, 2.0], [2.0, 2.5, 1.8], {1}, {}, table)
    np.testing.assert_allclose(w.heading[0], [math.pi / 2, 0.0, -3 * math.pi / 4], atol=1e-12)
    np.testing.assert_allclose(w.xy[0, 0], [10.0, 18.0], atol=1e-12)
    np.testing.assert_allclose(w.xy[0, 1], [-5.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(w.xy[0, 2], [math.sqrt(0.5), math.sqrt(0.5)], atol=1e-12)
    assert w.dropped.tolist() == [False, True, False]
    assert w.present[0].all() and w.veh_ids.tolist() == [7, 8, 9]


@pytest.mark.parametrize(
    ("char", "state"),
    [("G", TrafficLightState.GREEN), ("g", TrafficLightState.GREEN), ("y", TrafficLightState.YELLOW),
     ("r", TrafficLightState.RED), ("s", TrafficLightState.RED), ("u", TrafficLightState.RED),
     ("o", TrafficLightState.NONE), ("O", TrafficLightState.NONE)],
    ids=lambda x: str(x),
)
def test_signal_characters(char: str, state: TrafficLightState) -> None:
    assert int(_RANK_TO_STATE[_CHAR_RANK[ord(char)]]) == int(state)
