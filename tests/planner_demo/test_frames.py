"""The demo picture's framing rule on numbers: each panel's window holds every agent within the framing
radius and every conditionally predicted agent; selected agents are labelled ``#rank id``; the three
kinds of vehicle (selected, cheap tier, outside the scene) have their own colours."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import pytest
from matplotlib.axes import Axes
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from matplotlib.text import Annotation

from planner_demo.closed_loop import FrameRecord
from planner_demo.frames import (
    CHEAP_COLOURS,
    NEAR_MISS_AFTER_S,
    NEAR_MISS_BEFORE_S,
    SELECTED_COLOURS,
    UNSEEN_COLOURS,
    draw_frames,
    framed_agents,
    pick_frames,
)
from planner_demo.geometry import box_corners
from planner_demo.scene_builder import AgentSnapshot
from planner_demo.state import EgoState

RADIUS_M = 50.0
# id: (x, y) relative to the ego [m]; "behind" and "side" are outside a window centred ahead of the ego
AGENTS = {"behind": (-46.0, 8.0), "side": (5.0, -48.0), "far_sel": (80.0, 30.0), "cheap": (20.0, 3.5),
          "unseen": (300.0, 0.0)}
SELECTED = ("far_sel", "behind")  # best first
CHEAP = ("side", "cheap")


def _frame(ego: EgoState, t_s: float) -> FrameRecord:
    ids = tuple(AGENTS)
    c, s = np.cos(ego.heading_rad), np.sin(ego.heading_rad)
    rel = np.array([AGENTS[i] for i in ids])
    xy = ego.xy + rel @ np.array([[c, s], [-s, c]])  # relative offsets in the ego frame
    n = len(ids)
    others = AgentSnapshot(time_s=t_s, ids=ids, xy=xy, heading=np.full(n, ego.heading_rad),
                           velocity=np.zeros((n, 2)), size_lw=np.tile([4.8, 1.9], (n, 1)))
    f = 10
    plan = ego.xy + np.linspace(0.0, 30.0, f + 1)[:, None] * np.array([c, s])
    means = np.repeat(xy[[ids.index(v) for v in SELECTED]][:, None, None], f, axis=2)  # (N, 1, F, 2)
    return FrameRecord(
        time_s=t_s, ego=ego, ego_size_lw=np.array([4.8, 1.9]), others=others, selected=SELECTED,
        pred_probs=np.ones((len(SELECTED), 1)), pred_means=means, candidates_xy=plan[None, 1:],
        plan_xy=plan, fallback="", lane_xy=np.zeros((0, 2, 2)), scene_agents=4, label="keep/keep", cheap=CHEAP,
    )


FRAMES = (_frame(EgoState(100.0, 200.0, 0.0, 8.0), 0.0), _frame(EgoState(-40.0, 15.0, 2.2, 3.0, time_s=1.0), 1.0))


@pytest.fixture(scope="module")
def figure() -> Iterator[Figure]:
    import matplotlib.pyplot as plt

    fig = draw_frames(FRAMES, frame_radius_m=RADIUS_M)
    yield fig
    plt.close(fig)


def _panels(fig: Figure, frames: Sequence[FrameRecord]) -> list[tuple[Axes, FrameRecord]]:
    return list(zip(fig.axes[: len(frames)], frames, strict=True))


def test_framed_agents_are_those_within_the_radius_and_the_selected() -> None:
    assert set(framed_agents(FRAMES[0], RADIUS_M)) == {"behind", "side", "far_sel", "cheap"}


def test_every_agent_within_the_radius_and_every_selected_agent_is_inside_its_panel(figure: Figure) -> None:
    for ax, fr in _panels(figure, FRAMES):
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        assert x1 - x0 == pytest.approx(y1 - y0)  # square: equal aspect keeps these limits
        o = fr.others
        corners = box_corners(o.xy, o.heading, o.size_lw[:, 0], o.size_lw[:, 1])
        d = np.linalg.norm(o.xy - fr.ego.xy, axis=1)
        must = [(d[i] <= RADIUS_M) or vid in fr.selected for i, vid in enumerate(o.ids)]
        assert sum(must) == 4
        for i, vid in enumerate(o.ids):
            inside = bool(np.all((corners[i, :, 0] > x0) & (corners[i, :, 0] < x1)
                                 & (corners[i, :, 1] > y0) & (corners[i, :, 1] < y1)))
            assert inside or not must[i], f"{vid} at {o.xy[i]} outside x {x0, x1}, y {y0, y1}"
        assert not (x0 < o.xy[-1, 0] < x1 and y0 < o.xy[-1, 1] < y1)  # 300 m away: not framed
        assert x0 < fr.plan_xy[:, 0].min() and fr.plan_xy[:, 0].max() < x1


def test_selected_agents_are_labelled_by_rank_and_id(figure: Figure) -> None:
    for ax, fr in _panels(figure, FRAMES):
        labels = {t.get_text(): t.xy for t in ax.texts if isinstance(t, Annotation)}
        assert set(labels) == {"#1 far_sel", "#2 behind"}
        for rank, vid in enumerate(fr.selected, start=1):
            np.testing.assert_allclose(labels[f"#{rank} {vid}"], fr.others.xy[fr.others.ids.index(vid)])


def test_each_kind_of_vehicle_has_its_own_colour(figure: Figure) -> None:
    want = {"far_sel": SELECTED_COLOURS[0], "behind": SELECTED_COLOURS[0], "side": CHEAP_COLOURS[0],
            "cheap": CHEAP_COLOURS[0], "unseen": UNSEEN_COLOURS[0]}
    assert len({SELECTED_COLOURS[0], CHEAP_COLOURS[0], UNSEEN_COLOURS[0]}) == 3
    for ax, fr in _panels(figure, FRAMES):
        faces = {}
        for patch in ax.patches:
            assert isinstance(patch, Polygon)
            centre = patch.get_xy()[:4].mean(axis=0)
            d = np.linalg.norm(fr.others.xy - centre, axis=1)
            if d.min() < 1e-6:
                faces[fr.others.ids[int(d.argmin())]] = patch.get_facecolor()
        assert set(faces) == set(want)
        for vid, colour in want.items():
            assert faces[vid][:3] == pytest.approx(to_rgba(colour)[:3]), vid
    legend = {t.get_text() for t in figure.legends[0].get_texts()}
    assert {"cheap tier", "outside the scene", "conditionally predicted (#rank id)"} <= legend


def test_strip_centred_on_an_event() -> None:
    ego = EgoState(0.0, 0.0, 0.0, 5.0)
    frames = [_frame(ego, 0.2 * i) for i in range(100)]  # 20 s at 5 Hz
    whole = pick_frames(frames, 6)
    assert whole[0].time_s == 0.0 and whole[-1].time_s == frames[-1].time_s
    around = pick_frames(frames, 6, around_s=10.0)
    times = [f.time_s for f in around]
    assert len(around) == 6 and times == sorted(times)
    assert times[0] >= 10.0 - NEAR_MISS_BEFORE_S - 1e-9 and times[-1] <= 10.0 + NEAR_MISS_AFTER_S + 1e-9
    assert times[-1] - times[0] >= NEAR_MISS_BEFORE_S  # the whole window, not its start
    assert pick_frames(frames, 6, around_s=99.0) == whole  # no frame near the time: the whole episode
