"""WOMD loader: records built with the schema here, written as TFRecord, read back through `load_scenarios`."""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("google.protobuf")
pytest.importorskip("google_crc32c")

from cbp_prio.config import AgentType, FeatureConfig, TrafficLightState  # noqa: E402
from cbp_prio.scene import SceneError  # noqa: E402
from cbp_prio.sources.womd import (  # noqa: E402
    RecordError,
    iter_scenarios,
    load_scenarios,
    read_records,
    write_records,
)
from cbp_prio.sources.womd.tfrecord import masked_crc32c  # noqa: E402
from tests.sources.womd_records import CURRENT, make_scenario, write_womd  # noqa: E402


@pytest.fixture()
def womd_file(tmp_path: Path) -> Path:
    """A file of three records: full 9.1 s, truncated after 6 s of future, full."""
    return write_womd(
        tmp_path / "validation.tfrecord-00000-of-00001",
        [make_scenario("a"), make_scenario("b", num_steps=CURRENT + 61), make_scenario("c")],
    )


def test_masked_crc_known_value() -> None:
    # CRC-32C("123456789") = 0xE3069283 (RFC 3720 check value), then masked by hand
    crc = 0xE3069283
    assert masked_crc32c(b"123456789") == (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def test_round_trip_scene_contents(womd_file: Path) -> None:
    items = list(iter_scenarios(womd_file))
    assert [i.scenario_id for i in items] == ["a", "b", "c"]
    s = items[0].scene
    H, F = s.history_steps, s.future_xy.shape[1]  # type: ignore[union-attr]
    assert (H, F, s.dt_s) == (6, 40, 0.2)
    assert s.ids.tolist() == [17, 5, 9]  # track 3 is not seen in the history
    assert s.types.tolist() == [AgentType.VEHICLE, AgentType.VEHICLE, AgentType.PEDESTRIAN]
    assert s.ego_id == 17
    # 5 Hz, current step last: history times -1.0, -0.8, ..., 0 s
    np.testing.assert_allclose(s.history_xy[0, :, 0], 10.0 * np.arange(-5, 1) * 0.2)
    np.testing.assert_allclose(s.future_xy[0, :, 0], 10.0 * np.arange(1, 41) * 0.2)  # type: ignore[index]
    # track 1 is missing at 10 Hz step 2 = history slot 1 (steps 0, 2, 4, ...)
    assert s.history_valid[1].tolist() == [True, False, True, True, True, True]
    assert s.history_xy[1, 1].tolist() == [0.0, 0.0]
    np.testing.assert_allclose(s.history_heading[1, s.history_valid[1]], np.pi / 2, rtol=1e-6)
    np.testing.assert_allclose(s.history_velocity[0, -1], [10.0, 0.0])
    np.testing.assert_allclose(s.size_lw, [[4.8, 2.1], [4.5, 1.9], [0.6, 0.6]], rtol=1e-6)
    # lanes: 60 m lane 100 -> 2 pieces of 30 m, 40 m lane 101 -> 2 pieces; bike lane dropped
    assert s.lane_xy.shape == (4, 16, 2)
    assert s.lane_is_intersection.tolist() == [False, False, True, True]  # type: ignore[union-attr]
    red = int(TrafficLightState.RED)
    assert s.lane_tl_state.tolist() == [red, red, 0, 0]  # type: ignore[union-attr]
    meta = items[0].metadata()
    assert meta["tracks_to_predict"] == [5, 9] and meta["difficulty"] == [2, 1]
    assert meta["objects_of_interest"] == [17, 5] and meta["record_steps"] == 91
    assert meta["record_index"] == 0


def test_truncated_record_leaves_missing_future_invalid(womd_file: Path) -> None:
    s = list(load_scenarios(womd_file))[1]
    assert s.future_valid is not None and s.future_xy is not None
    assert s.future_valid.shape == (3, 40)
    assert s.future_valid[0, :30].all() and not s.future_valid[:, 30:].any()  # 6 s of 8 s
    assert (s.future_xy[:, 30:] == 0.0).all()


def test_other_rate_and_history_before_record_start(tmp_path: Path) -> None:
    path = write_womd(tmp_path / "f.tfrecord", [make_scenario()])
    s = next(load_scenarios(path, config=FeatureConfig(dt_s=0.1, history_steps=15, future_steps=80)))
    assert s.history_valid[0].tolist() == [False] * 4 + [True] * 11  # 1.4 s asked, 1.0 s recorded
    assert s.future_valid is not None and s.future_valid[0].all()
    with pytest.raises(SceneError, match="not a multiple"):
        next(load_scenarios(path, config=FeatureConfig(dt_s=0.25)))


def _corrupt_data_of_record(path: Path, record: int) -> None:
    buf = bytearray(path.read_bytes())
    pos = 0
    for _ in range(record):
        (length,) = struct.unpack_from("<Q", buf, pos)
        pos += 12 + length + 4
    buf[pos + 12 + 5] ^= 0xFF  # flip a payload byte: the data CRC no longer matches
    path.write_bytes(bytes(buf))


def test_bad_crc_names_file_and_record_and_skip_reads_the_rest(womd_file: Path) -> None:
    _corrupt_data_of_record(womd_file, 1)
    with pytest.raises(SceneError, match=rf"{womd_file.name}: record 1 \(byte \d+\): data CRC mismatch"):
        list(load_scenarios(womd_file))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ids = [i.scenario_id for i in iter_scenarios(womd_file, errors="skip")]
    assert ids == ["a", "c"]
    assert any("record 1" in str(w.message) for w in caught)


def test_bad_length_header_resynchronises(womd_file: Path) -> None:
    buf = bytearray(womd_file.read_bytes())
    buf[0] ^= 0x01  # record 0's length no longer matches its CRC
    womd_file.write_bytes(bytes(buf))
    out = list(read_records(womd_file))
    assert isinstance(out[0], RecordError) and "bad length header" in out[0].problem
    assert [isinstance(r, bytes) for r in out[1:]] == [True, True]


def test_truncated_file_tail_is_reported(womd_file: Path) -> None:
    womd_file.write_bytes(womd_file.read_bytes()[:-7])
    with pytest.raises(SceneError, match="record 2"):
        list(load_scenarios(womd_file))


def test_malformed_scenario_is_named(tmp_path: Path) -> None:
    sc = make_scenario()
    sc.tracks[0].states[CURRENT].valid = False  # the SDC must be seen at the current step
    bad_type = make_scenario()
    bad_type.tracks[2].object_type = 0
    path = write_womd(tmp_path / "m.tfrecord", [sc, bad_type, make_scenario("ok")])
    with pytest.raises(SceneError, match=r"m.tfrecord: record 0: sdc_track_index"):
        next(load_scenarios(path))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ok = [i.scenario_id for i in iter_scenarios(path, errors="skip")]
    assert ok == ["ok"]
    assert any("record 1: tracks[2]: object_type UNSET" in str(w.message) for w in caught)


def test_not_a_scenario_message(tmp_path: Path) -> None:
    path = write_records(tmp_path / "x.tfrecord", [b"\xff\xff\xff"])
    with pytest.raises(SceneError, match="record 0: not a Scenario message"):
        next(load_scenarios(path))


def test_bad_errors_argument(womd_file: Path) -> None:
    with pytest.raises(ValueError, match="errors"):
        next(load_scenarios(womd_file, errors="ignore"))  # type: ignore[arg-type]


def test_far_lanes_are_not_read_unless_asked(tmp_path: Path) -> None:
    sc = make_scenario()
    far = sc.map_features.add(id=777)
    far.lane.type = 2
    for x in (1000.0, 1300.0):  # 1 km from the ego, 300 m long: 10 pieces
        far.lane.polyline.add(x=x, y=0.0)
    long_lane = sc.map_features.add(id=778)
    long_lane.lane.type = 2
    for x in (-2000.0, 2000.0):  # two far points, but the segment passes the ego
        long_lane.lane.polyline.add(x=x, y=5.0)
    path = write_womd(tmp_path / "far.tfrecord", [sc])
    near = next(iter_scenarios(path)).scene
    everything = next(iter_scenarios(path, map_radius_m=None)).scene
    assert everything.num_lanes == 4 + 10 + 134  # 4000 m lane: 134 pieces of 29.9 m
    ego = near.current_xy[near.ego_index]
    dist = lambda s: np.linalg.norm(s.lane_xy - ego, axis=-1).min(axis=1)  # noqa: E731
    within = int((dist(everything) <= 200.0).sum())
    assert within <= near.num_lanes <= within + 2  # every piece within 200 m, at most a neighbour each side more
    assert dist(near).max() <= 200.0 + 30.0 and (near.lane_xy[..., 0] < 900.0).all()  # far lane 777 gone


def test_history_only_record_as_in_the_test_split(tmp_path: Path) -> None:
    """WOMD's testing split stops at the current step: the scene loads with every future step invalid."""
    path = write_womd(tmp_path / "testing.tfrecord", [make_scenario("t", num_steps=CURRENT + 1)])
    (item,) = list(iter_scenarios(path))
    assert item.scene.future_valid is not None and not item.scene.future_valid.any()
    assert item.record_steps == 11 and item.scene.history_valid[0].all()


def test_fields_outside_the_subset_are_ignored(tmp_path: Path) -> None:
    """Full WOMD records carry fields this schema does not declare (lidar, road edges, ...): they parse."""
    base = make_scenario("u").SerializeToString()
    # MapFeature 555 with road_edge (field 5, not declared) = {type: 1}, as raw bytes of map_features (field 8)
    feature = b"\x08" + bytes([0xAB, 0x04]) + b"\x2a\x02\x08\x01"  # id = 555 (varint), field 5 of length 2
    raw = base + b"\x42" + bytes([len(feature)]) + feature + b"\x62\x03abc"  # + field 12 (lidar) bytes
    path = write_records(tmp_path / "full.tfrecord", [raw])
    (item,) = list(iter_scenarios(path))
    plain = next(iter_scenarios(write_womd(tmp_path / "plain.tfrecord", [make_scenario("u")])))
    assert item.scene.num_lanes == plain.scene.num_lanes == 4
    np.testing.assert_array_equal(item.scene.lane_xy, plain.scene.lane_xy)
