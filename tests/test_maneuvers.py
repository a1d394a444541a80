"""Ego maneuver plans (`cbp_prio.maneuvers`): speed profiles, neighbour lanes, the stop before a junction."""

from __future__ import annotations

import numpy as np
import pytest

from cbp_prio.config import FeatureConfig
from cbp_prio.features import build_features
from cbp_prio.maneuvers import MANEUVERS, ManeuverConfig, Maneuvers, ego_maneuvers
from cbp_prio.scene import Scene

pytestmark = pytest.mark.runtime


def _road_scene(speed_mps: float, lane_offsets_m: tuple[float, ...], junction_at_m: float | None = None) -> Scene:
    """The ego alone at the origin heading +x at ``speed_mps``, straight lanes at the given lateral offsets."""
    h = 6
    t = 0.2 * np.arange(-h + 1, 1)
    hist = np.stack([speed_mps * t, np.zeros(h)], axis=-1)[None]
    lanes = [np.stack([np.linspace(-60, 60, 61), np.full(61, off)], axis=-1) for off in lane_offsets_m]
    inter = [False] * len(lanes)
    if junction_at_m is not None:
        lanes.append(np.stack([np.linspace(junction_at_m, junction_at_m + 20, 61), np.zeros(61)], axis=-1))
        inter.append(True)
    return Scene(
        ids=np.array([7], np.int64), types=np.array([1], np.int64), history_xy=hist,
        history_heading=np.zeros((1, h)), history_velocity=np.tile([speed_mps, 0.0], (1, h, 1)),
        history_valid=np.ones((1, h), bool), size_lw=np.array([[4.5, 2.0]]), ego_index=0,
        lane_xy=np.stack(lanes), lane_valid=np.ones((len(lanes), 61), bool), dt_s=0.2,
        lane_is_intersection=np.array(inter),
    )


def _plans(scene: Scene, config: ManeuverConfig | None = None) -> Maneuvers:
    fc = FeatureConfig()
    config = ManeuverConfig() if config is None else config
    return ego_maneuvers(build_features(scene, fc), fc.future_steps, fc.dt_s, fc.position_scale_m, config)


def test_speed_profiles_follow_the_physics() -> None:
    m = _plans(_road_scene(12.0, (0.0,)))
    assert m.names == ("keep", "brake", "accelerate") and m.xy.shape == (3, 40, 2)
    keep, brake, accel = (m.xy[m.index(n)] for n in ("keep", "brake", "accelerate"))
    np.testing.assert_allclose(keep[:, 0], 12.0 * 0.2 * np.arange(1, 41), atol=1e-9)
    assert np.all(np.diff(brake[:, 0]) >= -1e-12)
    np.testing.assert_allclose(brake[-1, 0], 12.0**2 / (2 * 6.0), rtol=1e-3)  # stops after v^2 / 2a
    speed = np.diff(np.concatenate([[0.0], accel[:, 0]])) / 0.2
    assert speed.max() <= 17.0 + 1e-6 and speed[-1] == pytest.approx(17.0, abs=1e-6)  # v + 5 m/s cap
    assert np.all(m.xy[..., 1] == 0.0)


def test_lane_changes_only_where_a_neighbour_lane_exists() -> None:
    none = _plans(_road_scene(10.0, (0.0,)))
    assert "lane_change_left" not in none.names and "lane_change_right" not in none.names
    both = _plans(_road_scene(10.0, (0.0, 3.5, -3.2)))
    left, right = both.xy[both.index("lane_change_left")], both.xy[both.index("lane_change_right")]
    assert left[-1, 1] == pytest.approx(3.5, abs=0.05) and right[-1, 1] == pytest.approx(-3.2, abs=0.05)
    assert left[0, 1] < 0.1 and left[14, 1] == pytest.approx(3.5, abs=0.05)  # the shift ends after 3 s
    np.testing.assert_allclose(left[:, 0], both.xy[both.index("keep")][:, 0])
    # a lane 8 m away is not a neighbour lane
    assert "lane_change_left" not in _plans(_road_scene(10.0, (0.0, 8.0))).names


def test_stop_before_a_junction_when_it_can_brake_for_it() -> None:
    m = _plans(_road_scene(10.0, (0.0,), junction_at_m=30.0))
    stop = m.xy[m.index("stop_before_junction")]
    assert stop[-1, 0] == pytest.approx(28.0, abs=0.05)  # 2 m before the junction point
    assert np.all(np.diff(stop[:, 0]) >= -1e-12)
    too_close = _plans(_road_scene(20.0, (0.0,), junction_at_m=12.0))  # 20^2 / (2 * 10) = 20 m/s^2
    assert "stop_before_junction" not in too_close.names
    assert set(m.names) <= set(MANEUVERS)


def test_bad_config_is_refused() -> None:
    with pytest.raises(ValueError, match="must be > 0"):
        ManeuverConfig(brake_decel_mps2=0.0)
