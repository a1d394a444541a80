"""A strip of frames of one episode (matplotlib, Agg): lanes, vehicles, the ego's candidates, the
chosen plan, the predicted agents (highlighted, labelled by rank and id) and their predicted modes.

Framing rule: each panel is a square that holds the ego, its plan, every agent within
``frame_radius_m`` of the ego (default: the loop's accounting radius, inside which every agent must
be covered by a prediction tier) and every conditionally predicted agent, so no agent whose
prediction is drawn is outside its panel.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.io_utils import atomic_path
from planner_demo.closed_loop import EpisodeMetrics, FrameRecord
from planner_demo.config import LoopConfig
from planner_demo.geometry import box_corners

if TYPE_CHECKING:
    from matplotlib.figure import Figure

FRAME_RADIUS_M: Final = LoopConfig().accounting_radius_m
"""Agents within this distance of the ego are inside their panel [m] (the loop's accounting radius)."""
FRAME_MARGIN_M: Final = 9.0
"""Space between the outermost framed point and the panel's edge [m]."""
MIN_HALF_WIDTH_M: Final = 25.0
"""Smallest half side of a panel [m] (a lone ego still shows its surroundings)."""
# (face, edge) colour of each kind of vehicle
SELECTED_COLOURS: Final = ("tab:orange", "darkorange")
CHEAP_COLOURS: Final = ("mediumseagreen", "seagreen")
UNSEEN_COLOURS: Final = ("0.85", "0.6")
EGO_COLOURS: Final = ("royalblue", "navy")


NEAR_MISS_BEFORE_S: Final = 3.0
NEAR_MISS_AFTER_S: Final = 1.0
"""A strip centred on an event shows the frames from this long before it to this long after it [s]."""


def pick_frames(frames: Sequence[FrameRecord], count: int, around_s: float | None = None) -> list[FrameRecord]:
    """Evenly spaced frames (the first and the last included).

    Args:
        frames: all recorded frames.
        count: how many to keep.
        around_s: only the frames from `NEAR_MISS_BEFORE_S` before this time to `NEAR_MISS_AFTER_S` after
            it (time since the ego's insertion, e.g. the episode's ``near_miss_s``); None: the whole episode.

    Returns:
        The chosen frames.
    """
    if around_s is not None:
        window = [f for f in frames if around_s - NEAR_MISS_BEFORE_S <= f.time_s <= around_s + NEAR_MISS_AFTER_S]
        frames = window or list(frames)
    if len(frames) <= count:
        return list(frames)
    idx = np.unique(np.linspace(0, len(frames) - 1, count).round().astype(int))
    return [frames[i] for i in idx]


def framed_agents(fr: FrameRecord, radius_m: float) -> tuple[str, ...]:
    """The agents a panel must show: those within ``radius_m`` of the ego (centre distance) and the
    conditionally predicted ones.

    Args:
        fr: one frame.
        radius_m: framing radius around the ego's centre [m].

    Returns:
        Their SUMO ids, in snapshot order.
    """
    selected = set(fr.selected)
    d = np.linalg.norm(fr.others.xy - fr.ego.xy[None], axis=1) if fr.others.ids else np.zeros(0)
    return tuple(vid for vid, dist in zip(fr.others.ids, d, strict=True) if dist <= radius_m or vid in selected)


def panel_limits(
    fr: FrameRecord, radius_m: float, margin_m: float = FRAME_MARGIN_M, min_half_width_m: float = MIN_HALF_WIDTH_M
) -> tuple[tuple[float, float], tuple[float, float]]:
    """The square window of one panel (the module's framing rule).

    Args:
        fr: one frame.
        radius_m: agents within this distance of the ego are framed [m].
        margin_m: space around the outermost framed point [m].
        min_half_width_m: smallest half side [m].

    Returns:
        ((x_min, x_max), (y_min, y_max)) [m], of equal spans.
    """
    ego_box = box_corners(fr.ego.xy[None], np.array([fr.ego.heading_rad]), fr.ego_size_lw[None, 0],
                          fr.ego_size_lw[None, 1])[0]
    pts: list[NDArrayFloat] = [ego_box, np.asarray(fr.plan_xy, dtype=np.float64).reshape(-1, 2)]
    row = fr.others.row()
    rows = np.array([row[vid] for vid in framed_agents(fr, radius_m)], dtype=np.int64)
    if rows.size:
        o = fr.others
        pts.append(box_corners(o.xy[rows], o.heading[rows], o.size_lw[rows, 0], o.size_lw[rows, 1]).reshape(-1, 2))
    allp = np.concatenate(pts)
    allp = allp[np.isfinite(allp).all(axis=1)]
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    centre = 0.5 * (lo + hi)
    half = max(0.5 * float((hi - lo).max()) + margin_m, min_half_width_m)
    return ((float(centre[0] - half), float(centre[0] + half)), (float(centre[1] - half), float(centre[1] + half)))


def draw_frames(
    frames: Sequence[FrameRecord], metrics: EpisodeMetrics | None = None, count: int = 6,
    frame_radius_m: float = FRAME_RADIUS_M, around_s: float | None = None,
) -> Figure:
    """Draw a strip of frames (the module's framing rule; selected agents labelled ``#rank id``).

    Args:
        frames: recorded frames of one episode.
        metrics: the episode's metrics (for the title).
        count: frames in the strip.
        frame_radius_m: agents within this distance of the ego are inside their panel [m].
        around_s: centre the strip on this time (`pick_frames`); None: the whole episode.

    Returns:
        The figure (Agg); the caller closes it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.layout_engine import ConstrainedLayoutEngine
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon

    chosen = pick_frames(frames, count, around_s)
    cols = min(3, max(1, len(chosen)))
    rows = int(np.ceil(len(chosen) / cols)) if chosen else 1
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 5.6 * rows), squeeze=False,
                             layout=ConstrainedLayoutEngine(h_pad=0.12))
    for ax in axes.ravel()[len(chosen):]:
        ax.axis("off")
    for ax, fr in zip(axes.ravel(), chosen, strict=False):
        (x0, x1), (y0, y1) = panel_limits(fr, frame_radius_m)
        for lane in fr.lane_xy:
            ax.plot(lane[:, 0], lane[:, 1], color="0.82", lw=1.0, zorder=1)
        rank = {vid: i + 1 for i, vid in enumerate(fr.selected)}
        cheap = set(fr.cheap)
        others = fr.others
        if others.xy.shape[0]:
            boxes = box_corners(others.xy, others.heading, others.size_lw[:, 0], others.size_lw[:, 1])
            for vid, box, xy in zip(others.ids, boxes, others.xy, strict=True):
                fc, ec = SELECTED_COLOURS if vid in rank else CHEAP_COLOURS if vid in cheap else UNSEEN_COLOURS
                ax.add_patch(Polygon(box, closed=True, fc=fc, ec=ec, lw=1.0, alpha=0.95, zorder=4))
                if vid in rank:
                    # odd ranks above, even below (neighbours in a queue do not overlap); never off the panel
                    up = rank[vid] % 2 == 1
                    if float(xy[1]) > y1 - 0.12 * (y1 - y0):
                        up = False
                    elif float(xy[1]) < y0 + 0.12 * (y1 - y0):
                        up = True
                    ax.annotate(f"#{rank[vid]} {vid}", xy=(float(xy[0]), float(xy[1])), xytext=(0, 6 if up else -6),
                                textcoords="offset points", ha="center", va="bottom" if up else "top", fontsize=7,
                                zorder=7,
                                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "darkorange",
                                      "lw": 0.6, "alpha": 0.85},
                                annotation_clip=True)
        for n in range(fr.pred_means.shape[0]):
            for k in range(fr.pred_means.shape[1]):
                p = float(fr.pred_probs[n, k])
                if p < 0.02:
                    continue
                m = fr.pred_means[n, k]
                ax.plot(m[:, 0], m[:, 1], color="tab:red", lw=1.2, alpha=float(np.clip(0.25 + 0.75 * p, 0, 1)),
                        ls="--", zorder=3)
        for cand in fr.candidates_xy:
            ax.plot(cand[:, 0], cand[:, 1], color="tab:cyan", lw=0.7, alpha=0.55, zorder=2)
        ax.plot(fr.plan_xy[:, 0], fr.plan_xy[:, 1], color="navy", lw=2.6, zorder=5)
        ax.plot(fr.plan_xy[::5, 0], fr.plan_xy[::5, 1], "o", color="navy", ms=3, zorder=5)
        ego_box = box_corners(fr.ego.xy[None], np.array([fr.ego.heading_rad]), fr.ego_size_lw[None, 0],
                              fr.ego_size_lw[None, 1])[0]
        ax.add_patch(Polygon(ego_box, closed=True, fc=EGO_COLOURS[0], ec=EGO_COLOURS[1], lw=1.2, zorder=6))
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        status = f"  FALLBACK: {fr.fallback}" if fr.fallback else ""
        ax.set_title(f"t = {fr.time_s:4.1f} s   v = {fr.ego.speed_mps:4.1f} m/s   plan {fr.label}{status}\n"
                     f"{fr.scene_agents} agents: {len(fr.selected)} conditionally predicted, "
                     f"{len(fr.cheap)} cheap tier", fontsize=9)
    handles = [
        Line2D([], [], color="tab:cyan", lw=1, label="candidate plans"),
        Line2D([], [], color="navy", lw=2.6, label="chosen plan (dots: 1 s)"),
        Line2D([], [], color="tab:red", ls="--", label="predicted modes (alpha = prob.)"),
        Polygon(np.zeros((3, 2)), fc=EGO_COLOURS[0], ec=EGO_COLOURS[1], label="ego"),
        Polygon(np.zeros((3, 2)), fc=SELECTED_COLOURS[0], ec=SELECTED_COLOURS[1],
                label="conditionally predicted (#rank id)"),
        Polygon(np.zeros((3, 2)), fc=CHEAP_COLOURS[0], ec=CHEAP_COLOURS[1], label="cheap tier"),
        Polygon(np.zeros((3, 2)), fc=UNSEEN_COLOURS[0], ec=UNSEEN_COLOURS[1], label="outside the scene"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=7, fontsize=9, frameon=False)
    if metrics is not None:
        fig.suptitle(
            f"{metrics.scenario} (seed {metrics.seed}), strategy {metrics.strategy}, budget "
            f"{'all' if metrics.budget < 0 else metrics.budget}: collided={metrics.collided} "
            f"(at fault: {metrics.at_fault}), "
            f"min gap {metrics.min_distance_m:.1f} m, progress {metrics.progress_m:.0f} m, "
            f"fallbacks {metrics.fallbacks}/{metrics.cycles}; panels frame every agent within "
            f"{frame_radius_m:.0f} m" + _near_miss_text(metrics),
            fontsize=11,
        )
    return fig


def _near_miss_text(metrics: EpisodeMetrics) -> str:
    """The title's near-miss part (nuPlan-style TTC, `planner_demo.ttc`)."""
    ttc = "none in the ego's path" if metrics.min_ttc_s is None else f"{metrics.min_ttc_s:.1f} s"
    when = "" if metrics.near_miss_s is None else f" at t = {metrics.near_miss_s:.1f} s"
    return f"\nnear-miss {metrics.near_miss}{when}, min TTC {ttc}"


def save_frames(
    frames: Sequence[FrameRecord], path: Path, metrics: EpisodeMetrics | None = None, count: int = 6,
    frame_radius_m: float = FRAME_RADIUS_M, around_s: float | None = None,
) -> Path:
    """Draw a strip of frames (`draw_frames`) into a PNG (written atomically).

    Args:
        frames: recorded frames of one episode.
        path: destination ``.png``.
        metrics: the episode's metrics (for the title).
        count: frames in the strip.
        frame_radius_m: agents within this distance of the ego are inside their panel [m].
        around_s: centre the strip on this time (`pick_frames`); None: the whole episode.

    Returns:
        The path written.
    """
    fig = draw_frames(frames, metrics, count, frame_radius_m, around_s)
    import matplotlib.pyplot as plt  # after draw_frames chose the Agg backend

    out = Path(path)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
    return out
