"""`cbp_prio.viz.scene_plot`: the computed layout (no matplotlib) and the options it is computed from."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cbp_prio.features import build_features
from cbp_prio.scene import Scene
from cbp_prio.sources.synthetic import synthetic_scene
from cbp_prio.viz.scene_plot import EGO_COLOR, HIGHLIGHT_COLOR, PlotOptions, scene_layout
from tests.conftest import make_scene_kwargs


@pytest.fixture
def scene() -> Scene:
    return synthetic_scene(10, seed=4, num_invalid=2)


def test_layout_draws_ego_last_and_boxes_only_agents_seen_now(scene: Scene) -> None:
    other = int(scene.ids[0])
    layout = scene_layout(scene, options=PlotOptions(highlight_ids=(other, scene.ego_id)))
    assert len(layout.agents) == scene.num_agents
    assert layout.agents[-1].color == EGO_COLOR and layout.agents[-2].color == HIGHLIGHT_COLOR
    boxed = sum(g.box_xy is not None for g in layout.agents)
    assert boxed == int(scene.current_valid.sum()) == scene.num_agents - 2
    ego = layout.agents[-1]
    assert ego.box_xy is not None and ego.heading_xy is not None
    np.testing.assert_allclose(ego.heading_xy[0], scene.current_xy[scene.ego_index])
    np.testing.assert_allclose(ego.box_xy.mean(axis=0), scene.current_xy[scene.ego_index], atol=1e-9)
    assert ego.label == str(scene.ego_id)
    assert [g.label is not None for g in layout.agents].count(True) == 2  # ego + highlighted only


def test_layout_view_legend_and_toggles(scene: Scene) -> None:
    layout = scene_layout(scene)
    cx, cy = scene.current_xy[scene.ego_index]
    assert layout.xlim == pytest.approx((cx - 60.0, cx + 60.0)) and layout.ylim == pytest.approx((cy - 60.0, cy + 60.0))
    labels = [e.label for e in layout.legend]
    assert labels[:1] == ["lane"] and "ego" in labels and "history" in labels and "ground-truth future" in labels
    assert "highlighted" not in labels and "prediction (alpha = prob.)" not in labels
    off = scene_layout(
        scene, options=PlotOptions(show_history=False, show_future=False, legend=False, center_xy=(1, 2))
    )
    assert off.legend == ()
    assert all(g.history_xy is None and g.future_xy is None for g in off.agents)
    assert off.xlim == (-59.0, 61.0) and off.ylim == (-58.0, 62.0)


def test_layout_predictions_are_world_frame_with_probability_opacity(scene: Scene) -> None:
    f = build_features(scene)
    means_ego = np.stack([np.stack([np.arange(1.0, 6.0), np.zeros(5)], -1), np.zeros((5, 2))])  # (K=2, F=5, 2)
    layout = scene_layout(scene, gmms={scene.ego_id: (means_ego, np.array([3.0, 1.0]))}, gmm_frame=f.frame)
    (p,) = layout.predictions
    assert p.color == EGO_COLOR
    np.testing.assert_allclose(p.means_xy, f.frame.to_world(means_ego))
    np.testing.assert_allclose(p.alphas, [1.0, 0.15 + 0.85 / 3])
    assert layout.legend[-1].label == "prediction (alpha = prob.)"
    batched = scene_layout(scene, gmms=np.zeros((3, 2, 5, 2)))  # (N, K, F, 2): three predictions
    assert len(batched.predictions) == 3 and len({q.color for q in batched.predictions}) == 3


def test_layout_lights_and_junction_lanes() -> None:
    sc = Scene(**make_scene_kwargs())  # lane 0 green light, lane 1 a junction lane with a red light
    layout = scene_layout(sc)
    assert [(len(segs), z) for segs, _, z in layout.lanes] == [(1, 1.0), (1, 1.1)]
    assert [c for _, c in layout.lights] == ["#2ca02c", "#d62728"]
    assert {"junction lane", "lane", "light green", "light red"} <= {e.label for e in layout.legend}


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        pytest.param("view_radius_m", 0.0, "view_radius_m", id="zero-radius"),
        pytest.param("view_radius_m", float("nan"), "view_radius_m", id="nan-radius"),
        pytest.param("center_xy", (1.0, float("inf")), "center_xy", id="inf-centre"),
        pytest.param("center_xy", (1.0, 2.0, 3.0), "center_xy", id="3d-centre"),
    ],
)
def test_plot_options_reject_bad_views(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PlotOptions(**{field: value})  # type: ignore[arg-type]


def test_plot_options_normalise_and_stay_frozen() -> None:
    opt = PlotOptions(highlight_ids=[np.int64(3), 4], center_xy=np.array([1, 2]))  # type: ignore[arg-type]
    assert opt.highlight_ids == (3, 4) and opt.center_xy == (1.0, 2.0)
    assert all(type(i) is int for i in opt.highlight_ids)
    with pytest.raises(dataclasses.FrozenInstanceError):
        opt.title = "x"  # type: ignore[misc]
