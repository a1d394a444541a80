"""A strip of frames of one episode (matplotlib, Agg): lanes, vehicles, the ego's candidates, the
chosen plan, the predicted agents (highlighted) and their predicted modes."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cbp_prio.io_utils import atomic_path
from planner_demo.closed_loop import EpisodeMetrics, FrameRecord
from planner_demo.geometry import box_corners


def pick_frames(frames: Sequence[FrameRecord], count: int) -> list[FrameRecord]:
    """Evenly spaced frames (the first and the last included).

    Args:
        frames: all recorded frames.
        count: how many to keep.

    Returns:
        The chosen frames.
    """
    if len(frames) <= count:
        return list(frames)
    idx = np.unique(np.linspace(0, len(frames) - 1, count).round().astype(int))
    return [frames[i] for i in idx]


def save_frames(
    frames: Sequence[FrameRecord], path: Path, metrics: EpisodeMetrics | None = None, count: int = 6,
    half_width_m: float = 45.0,
) -> Path:
    """Draw a strip of frames into a PNG (written atomically).

    Args:
        frames: recorded frames of one episode.
        path: destination ``.png``.
        metrics: the episode's metrics (for the title).
        count: frames in the strip.
        half_width_m: half the side of each panel's window around the ego.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon

    chosen = pick_frames(frames, count)
    cols = min(3, max(1, len(chosen)))
    rows = int(np.ceil(len(chosen) / cols)) if chosen else 1
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 5.2 * rows), squeeze=False)
    for ax in axes.ravel()[len(chosen):]:
        ax.axis("off")
    for ax, fr in zip(axes.ravel(), chosen, strict=False):
        # window centred ahead of the ego (a third of the half width along its heading)
        cx = fr.ego.x_m + half_width_m / 3.0 * float(np.cos(fr.ego.heading_rad))
        cy = fr.ego.y_m + half_width_m / 3.0 * float(np.sin(fr.ego.heading_rad))
        for lane in fr.lane_xy:
            ax.plot(lane[:, 0], lane[:, 1], color="0.82", lw=1.0, zorder=1)
        selected = set(fr.selected)
        others = fr.others
        if others.xy.shape[0]:
            boxes = box_corners(others.xy, others.heading, others.size_lw[:, 0], others.size_lw[:, 1])
            for vid, box in zip(others.ids, boxes, strict=True):
                sel = vid in selected
                ax.add_patch(Polygon(box, closed=True, fc="tab:orange" if sel else "0.6",
                                     ec="darkorange" if sel else "0.35", lw=1.0, alpha=0.95, zorder=4))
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
        ax.add_patch(Polygon(ego_box, closed=True, fc="royalblue", ec="navy", lw=1.2, zorder=6))
        ax.set_xlim(cx - half_width_m, cx + half_width_m)
        ax.set_ylim(cy - half_width_m, cy + half_width_m)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        status = f"  FALLBACK: {fr.fallback}" if fr.fallback else ""
        ax.set_title(f"t = {fr.time_s:4.1f} s   v = {fr.ego.speed_mps:4.1f} m/s   plan {fr.label}\n"
                     f"predicted {len(fr.selected)} of {fr.scene_agents} agents{status}", fontsize=9)
    handles = [
        Line2D([], [], color="tab:cyan", lw=1, label="candidate plans"),
        Line2D([], [], color="navy", lw=2.6, label="chosen plan (dots: 1 s)"),
        Line2D([], [], color="tab:red", ls="--", label="predicted modes (alpha = prob.)"),
        Polygon(np.zeros((3, 2)), fc="royalblue", ec="navy", label="ego"),
        Polygon(np.zeros((3, 2)), fc="tab:orange", ec="darkorange", label="conditionally predicted agent"),
        Polygon(np.zeros((3, 2)), fc="0.6", ec="0.35", label="other agent (cheap tier)"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=6, fontsize=9, frameon=False)
    if metrics is not None:
        fig.suptitle(
            f"{metrics.scenario} (seed {metrics.seed}), strategy {metrics.strategy}, budget "
            f"{'all' if metrics.budget < 0 else metrics.budget}: collided={metrics.collided} "
            f"(at fault: {metrics.at_fault}), "
            f"min gap {metrics.min_distance_m:.1f} m, progress {metrics.progress_m:.0f} m, "
            f"fallbacks {metrics.fallbacks}/{metrics.cycles}",
            fontsize=11,
        )
    fig.tight_layout(rect=(0, 0.04, 1, 0.96))
    out = Path(path)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
    return out
