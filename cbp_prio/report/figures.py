"""The report's figures: matplotlib on its own Agg canvas (no pyplot, no global state), written atomically.

- `histogram_figure`: interactivity scores over all pairs, log-scale counts (paper Fig. 2);
- `bands_figure`: Delta wADE against the MI and KL percentiles with inner-percentile bands (Fig. 3);
- `pruning_figure`: ego error after pruning, agents removed vs kept as context (Fig. 4);
- `pair_figure`: one pair, marginal (left) vs conditional given the query's future (right) (Figs. 5-6);
- `selection_figure`: one scene's selections side by side, e.g. MI vs distance (the paper's pruning example).
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.io_utils import write_bytes_atomic
from cbp_prio.scene import Scene

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from cbp_prio.report.pairs import PairPrediction

QUERY_COLOR: Final = "#2ca02c"
PREDICTION_COLOR: Final = "#17becf"
STRATEGY_COLORS: Final[Mapping[str, str]] = {"mi": "#1f77b4", "distance": "#ff7f0e", "hybrid": "#2ca02c"}
BAND_COLOR: Final = "#1f77b4"
DPI: Final = 130


def new_figure(width_in: float, height_in: float, ncols: int = 1) -> tuple[Figure, list[Axes]]:
    """A figure with its own Agg canvas and ``ncols`` axes in one row.

    Args:
        width_in: width [inch].
        height_in: height [inch].
        ncols: axes side by side.

    Returns:
        The figure and its axes.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in))
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def save_figure(fig: Figure, path: str | os.PathLike[str], dpi: int = DPI) -> Path:
    """Render a figure to PNG atomically.

    Args:
        fig: the figure.
        path: destination ``.png``.
        dpi: resolution.

    Returns:
        The path written.
    """
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", pad_inches=0.1)
    return write_bytes_atomic(path, buf.getvalue())


def histogram_figure(hist: Mapping[str, Any], path: str | os.PathLike[str], label: str = "MI [nats]") -> Path:
    """Histogram of interactivity scores with a log-scale count axis (paper Fig. 2).

    Args:
        hist: `cbp_prio.report.stats.log_histogram` output.
        path: destination PNG.
        label: x-axis label.

    Returns:
        The path written.
    """
    fig, (ax,) = new_figure(6.0, 3.6)
    edges = np.asarray(hist["edges"], dtype=np.float64)
    counts = np.asarray(hist["counts"], dtype=np.float64)
    if counts.size:
        ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color=BAND_COLOR, edgecolor="white", lw=0.3)
    ax.set_yscale("log")
    ax.set_xlabel(label)
    ax.set_ylabel("pairs")
    ax.set_title(f"Interactivity score of {hist['n']:,} (query, target) pairs")
    ax.grid(True, which="both", lw=0.3, alpha=0.4)
    return save_figure(fig, path)


def _bands_axes(ax: Axes, binned: Mapping[str, Any], xlabel: str, title: str) -> None:
    x = np.asarray(binned["centers"], dtype=np.float64)
    bands = binned["bands"]
    for j, band in enumerate(bands):
        lo = np.asarray(band["lower"], dtype=np.float64)
        hi = np.asarray(band["upper"], dtype=np.float64)
        ax.fill_between(
            x,
            lo,
            hi,
            color=BAND_COLOR,
            alpha=0.15 + 0.12 * j,
            lw=0,
            label=f"{band['low']:g}-{band['high']:g}th pct.",
        )
    ax.plot(x, np.asarray(binned["median"], dtype=np.float64), color="k", lw=1.2, label="median")
    ax.plot(x, np.asarray(binned["mean"], dtype=np.float64), color="#d62728", lw=1.2, ls="--", label="mean")
    ax.axhline(0.0, color="k", lw=0.6, alpha=0.6)
    ax.set_xlim(0.0, 100.0)
    values = [np.asarray(b[k], dtype=np.float64) for b in bands[:1] for k in ("lower", "upper")]
    values.append(np.asarray(binned["mean"], dtype=np.float64))
    finite = np.concatenate([v[np.isfinite(v)] for v in values]) if values else np.zeros(0)
    if finite.size:
        y_lo, y_hi = float(finite.min()), float(finite.max())
        pad = 0.08 * max(y_hi - y_lo, 1e-3)
        ax.set_ylim(y_lo - pad, y_hi + pad)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("ΔwADE = wADE marginal − wADE conditional [m]")
    ax.set_title(title, fontsize=10)
    ax.grid(True, lw=0.3, alpha=0.4)
    ax.legend(fontsize=7, loc="upper left")


def bands_figure(
    by_mi: Mapping[str, Any],
    by_kl: Mapping[str, Any],
    path: str | os.PathLike[str],
    spearman_mi: float,
    spearman_kl: float,
) -> Path:
    """Delta wADE against MI percentile (a) and KL-given-ground-truth percentile (b) (paper Fig. 3).

    Args:
        by_mi: `cbp_prio.report.stats.binned_percentiles` of (MI, Delta wADE).
        by_kl: the same of (KL, Delta wADE).
        path: destination PNG.
        spearman_mi: Spearman of MI and Delta wADE (for the title).
        spearman_kl: Spearman of KL and Delta wADE.

    Returns:
        The path written.
    """
    fig, (a, b) = new_figure(11.0, 4.2, ncols=2)
    _bands_axes(a, by_mi, "MI percentile", f"(a) ΔwADE vs mutual information (Spearman {spearman_mi:.3f})")
    _bands_axes(b, by_kl, "KL percentile", f"(b) ΔwADE vs KL given the query's truth (Spearman {spearman_kl:.3f})")
    return save_figure(fig, path)


def pruning_figure(summary: Mapping[str, Any], path: str | os.PathLike[str]) -> Path:
    """Ego error after pruning minus the full scene's, per budget and strategy (paper Fig. 4).

    Args:
        summary: `cbp_prio.report.pruning.PruningSummary.to_dict` output.
        path: destination PNG.

    Returns:
        The path written.
    """
    fig, axes = new_figure(11.0, 4.0, ncols=2)
    budgets = np.asarray(summary["budgets"], dtype=np.float64)
    strategies = list(summary["strategies"])
    width = 0.8 / max(len(strategies), 1)
    titles = {
        "removed": "(a) other agents removed from the scene",
        "context": "(b) other agents kept as context (not predicted)",
    }
    for ax, mode in zip(axes, ("removed", "context"), strict=True):
        for k, s in enumerate(strategies):
            mean = np.asarray(summary[mode][s]["mean"], dtype=np.float64)
            se = np.nan_to_num(np.asarray(summary[mode][s]["se"], dtype=np.float64))
            ax.bar(
                budgets + (k - (len(strategies) - 1) / 2) * width,
                mean,
                width=width,
                yerr=se,
                capsize=2,
                color=STRATEGY_COLORS.get(s, "#7f7f7f"),
                label=s,
                error_kw={"lw": 0.8},
            )
        ax.axhline(0.0, color="k", lw=0.7)
        ax.set_xticks(budgets)
        ax.set_xlabel("N agents kept")
        ax.set_ylabel("ego wADE^6 pruned − full [m]")
        ax.set_title(titles[mode], fontsize=10)
        ax.grid(True, axis="y", lw=0.3, alpha=0.4)
        ax.legend(fontsize=8)
    fig.suptitle(f"Agent pruning, {summary['scenes']} scenes (± standard error)", fontsize=10)
    return save_figure(fig, path)


def _draw_modes(ax: Axes, gmm: TrajectoryGMM, color: str, ls: str = "--", top_k: int = 6) -> None:
    top = gmm.top_k(min(top_k, gmm.num_modes))
    means = np.asarray(top.means, dtype=np.float64)
    probs = np.asarray(top.mode_probs(), dtype=np.float64)
    alphas = np.clip(0.2 + 0.8 * probs / max(float(probs.max()), 1e-12), 0.0, 1.0)
    for k in np.argsort(probs):
        ax.plot(means[k, :, 0], means[k, :, 1], color=color, ls=ls, lw=1.5, alpha=float(alphas[k]), zorder=7)
        ax.scatter(means[k, -1:, 0], means[k, -1:, 1], s=9, color=color, alpha=float(alphas[k]), zorder=7)


def _box(
    points: Sequence[NDArrayFloat], pad_m: float = 10.0, min_half_m: float = 20.0, max_half_m: float = 150.0
) -> tuple[tuple[float, float], tuple[float, float]]:
    """x and y limits of a view fitting the points (padded, each half-extent clipped)."""
    pts = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in points])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    center = 0.5 * (lo + hi)
    half = np.clip(0.5 * (hi - lo) + pad_m, min_half_m, max_half_m)
    half = np.maximum(half, 0.5 * half[::-1])  # keep the box's aspect within [1/2, 2]
    return (
        (float(center[0] - half[0]), float(center[0] + half[0])),
        (float(center[1] - half[1]), float(center[1] + half[1])),
    )


def pair_figure(
    scene: Scene,
    query_id: int,
    target_id: int,
    prediction: PairPrediction,
    path: str | os.PathLike[str],
    title: str,
    stats: Mapping[str, float] | None = None,
) -> Path:
    """One pair: the target's marginal (left) and its prediction given the query's ground truth (right).

    The query's ground-truth future is solid green in both panels, the target's predicted modes
    dashed cyan (opacity = probability), its ground truth dotted black.

    Args:
        scene: the scene.
        query_id: the query agent's id.
        target_id: the target agent's id.
        prediction: `cbp_prio.report.pairs.pair_prediction` output (world frame).
        path: destination PNG.
        title: figure title.
        stats: numbers for the panel titles (``wade_marginal``, ``wade_conditional``, ...).

    Returns:
        The path written.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from cbp_prio.viz.scene_plot import EGO_COLOR, HIGHLIGHT_COLOR, PlotOptions, plot_scene

    qi, ti = scene.index_of(int(query_id)), scene.index_of(int(target_id))
    target_truth = None
    if scene.future_xy is not None and scene.future_valid is not None:
        target_truth = scene.future_xy[ti][scene.future_valid[ti]]
    # the view fits both agents, the target's truth and its likeliest predicted modes (the query's
    # future may leave it: it is context, the target is the subject)
    pts = [scene.current_xy[[qi, ti]], prediction.query_future[:10]]
    for g in (prediction.marginal, prediction.conditional):
        pts.append(g.top_k(min(2, g.num_modes)).means)
    if target_truth is not None and len(target_truth):
        pts.append(target_truth)
    xlim, ylim = _box(pts)
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])  # equal axis scales: the panels take the box's shape
    fig, axes = new_figure(12.0, 5.6 * aspect + 1.0, ncols=2)
    s = dict(stats or {})
    panels = (
        (prediction.marginal, f"marginal: wADE {s.get('wade_marginal', float('nan')):.2f} m"),
        (prediction.conditional, f"given the query's future: wADE {s.get('wade_conditional', float('nan')):.2f} m"),
    )
    for ax, (gmm, sub) in zip(axes, panels, strict=True):
        plot_scene(
            scene,
            ax,
            options=PlotOptions(highlight_ids=(int(query_id), int(target_id)), show_future=False, legend=False),
        )
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        q = np.concatenate([scene.current_xy[qi][None], prediction.query_future])
        ax.plot(q[:, 0], q[:, 1], color=QUERY_COLOR, lw=2.6, zorder=8)
        _draw_modes(ax, gmm, PREDICTION_COLOR)
        if target_truth is not None and len(target_truth):
            t = np.concatenate([scene.current_xy[ti][None], target_truth])
            ax.plot(t[:, 0], t[:, 1], color="k", lw=1.4, ls=":", zorder=8)
        for idx, tag in ((qi, "query"), (ti, "target")):
            ax.annotate(
                tag,
                xy=(float(scene.current_xy[idx][0]), float(scene.current_xy[idx][1])),
                xytext=(6, -12),
                textcoords="offset points",
                fontsize=8,
                weight="bold",
                zorder=9,
                clip_on=True,
            )
        ax.set_title(sub, fontsize=10)
    handles = [
        Line2D([], [], color=QUERY_COLOR, lw=2.6, label="query ground-truth future"),
        Line2D([], [], color=PREDICTION_COLOR, lw=1.5, ls="--", label="target prediction (alpha = prob.)"),
        Line2D([], [], color="k", lw=1.4, ls=":", label="target ground-truth future"),
        Patch(facecolor=EGO_COLOR, edgecolor="k", label="ego"),
        Patch(facecolor=HIGHLIGHT_COLOR, edgecolor="k", label="query / target"),
    ]
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=5, fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def selection_figure(
    scene: Scene,
    panels: Sequence[tuple[str, Sequence[int], TrajectoryGMM | None]],
    path: str | os.PathLike[str],
    title: str,
    view_radius_m: float = 60.0,
) -> Path:
    """One scene, one panel per selection: selected agents highlighted with their predictions.

    Args:
        scene: the scene.
        panels: per panel ``(subtitle, selected ids, world-frame marginals of batch (N,) or None)``.
        path: destination PNG.
        title: figure title.
        view_radius_m: smallest half-width of the view [m]; it grows (up to 2.5x) to fit every selected agent.

    Returns:
        The path written.
    """
    from cbp_prio.viz.scene_plot import PlotOptions, plot_scene

    # one view for all panels, fitting the ego and every selected agent
    rows = [scene.ego_index] + [scene.index_of(int(i)) for _, ids, _ in panels for i in ids]
    pts = np.asarray(scene.current_xy[rows], dtype=np.float64)
    center = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    radius = float(np.clip(np.abs(pts - center).max() + 15.0, view_radius_m, 2.5 * view_radius_m))
    fig, axes = new_figure(6.0 * len(panels), 6.2, ncols=len(panels))
    for ax, (sub, ids, gmm) in zip(axes, panels, strict=True):
        gmms = None
        if gmm is not None and gmm.batch_shape and gmm.batch_shape[0]:
            gmms = {int(i): gmm[k] for k, i in enumerate(ids)}
        view = PlotOptions(
            highlight_ids=tuple(int(i) for i in ids),
            show_future=False,
            view_radius_m=radius,
            center_xy=(float(center[0]), float(center[1])),
            title=sub,
        )
        plot_scene(scene, ax, gmms=gmms, options=view)
        for rank, i in enumerate(ids, start=1):
            xy = scene.current_xy[scene.index_of(int(i))]
            ax.annotate(
                f"#{rank}",
                xy=(float(xy[0]), float(xy[1])),
                xytext=(5, -12),
                textcoords="offset points",
                fontsize=8,
                weight="bold",
                color="#7f3f00",
                zorder=9,
                clip_on=True,
            )
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)
