"""Bird's-eye plot of a `Scene`: lanes, agents, history, ground truth and predicted trajectories.

Drawn in the world frame, centred on the ego. Lanes are grey (junction lanes lighter), with the
traffic-light state as a coloured square at the lane end; agents are boxes oriented by heading,
coloured by type (ego red, extra highlighted agents orange); history is a solid line, the
ground-truth future dashed, predicted modes thin lines whose opacity follows the mode probability.

matplotlib is imported only inside the functions, and figures are made with the Agg canvas
directly (no pyplot, no global backend switch), so this module is safe in headless jobs.
"""

from __future__ import annotations

import os
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat, NDArrayFloat64
from cbp_prio.config import AgentType, TrafficLightState
from cbp_prio.features import EgoFrame
from cbp_prio.io_utils import open_atomic
from cbp_prio.scene import Scene

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

TYPE_COLORS: Final[Mapping[int, str]] = {
    int(AgentType.VEHICLE): "#1f77b4",
    int(AgentType.PEDESTRIAN): "#e377c2",
    int(AgentType.CYCLIST): "#9467bd",
    int(AgentType.OTHER): "#7f7f7f",
}
"""Box and track colour per `AgentType`."""
EGO_COLOR: Final = "#d62728"
HIGHLIGHT_COLOR: Final = "#ff7f0e"
LANE_COLOR: Final = "#9a9a9a"
JUNCTION_LANE_COLOR: Final = "#d4d4d4"
TL_COLORS: Final[Mapping[int, str]] = {
    int(TrafficLightState.GREEN): "#2ca02c",
    int(TrafficLightState.YELLOW): "#f2c200",
    int(TrafficLightState.RED): "#d62728",
}
"""Marker colour per signalised `TrafficLightState`."""
_MIN_BOX_M: Final = 1.5
_PREDICTION_CYCLE: Final = ("#17becf", "#bcbd22", "#8c564b", "#2ca02c", "#9467bd")

Prediction = Any
"""A predicted trajectory set: an object with ``means`` (K, F, 2) and one of ``probs`` /
``probabilities`` / ``weights`` (K,) or ``logits`` (K,); a tuple ``(means, probs)``; or an array of
means (K, F, 2) or (F, 2) (equal weights)."""


def plot_scene(
    scene: Scene,
    ax: Axes | None = None,
    *,
    highlight_ids: Collection[int] = (),
    gmms: Mapping[int, Prediction] | Sequence[Prediction] | None = None,
    gmm_frame: EgoFrame | None = None,
    view_radius_m: float = 60.0,
    center_xy: Sequence[float] | None = None,
    show_future: bool = True,
    show_history: bool = True,
    label_ids: bool = False,
    legend: bool = True,
    title: str | None = None,
) -> Axes:
    """Draw a scene on a matplotlib axes.

    Args:
        scene: any validated scene.
        ax: axes to draw on; a new Agg figure (8 x 8 in) is made when None.
        highlight_ids: agent ids drawn in the highlight colour and labelled (e.g. the agents a
            selector chose); the ego is always highlighted in its own colour.
        gmms: predicted trajectories, either a mapping agent id -> prediction (drawn in that
            agent's colour) or a sequence of predictions (drawn in a colour cycle). A prediction is
            an object with ``means`` (K, F, 2) and ``probs``/``probabilities``/``weights`` or
            ``logits`` (K,), a tuple ``(means, probs)``, or a means array (K, F, 2) / (F, 2);
            a single batched prediction (means (N, K, F, 2), e.g. a `cbp_prio.gmm.TrajectoryGMM`
            of batch shape (N,)) is drawn as N predictions. Mode opacity follows its probability.
        gmm_frame: when given, prediction means are in this ego frame and are converted to the
            world frame; when None they are in the world frame.
        view_radius_m: half-width of the square view [m].
        center_xy: (2,) view centre [m] in the world frame; the ego's current position when None.
        show_future: draw the ground-truth future (when the scene has one).
        show_history: draw history tracks.
        label_ids: write the id (original name when the scene has ``id_names``) beside every
            agent; ego and highlighted agents are always labelled.
        legend: draw a legend.
        title: axes title.

    Returns:
        The axes drawn on.
    """
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    if ax is None:
        _, ax = _new_figure((8.0, 8.0))
    ego = scene.ego_index
    center = np.asarray(scene.current_xy[ego] if center_xy is None else center_xy, dtype=np.float64)
    highlight = {int(i) for i in highlight_ids} - {scene.ego_id}
    handles: list[Any] = []

    # Lanes.
    lane_junction = (
        scene.lane_is_intersection
        if scene.lane_is_intersection is not None
        else np.zeros(scene.num_lanes, dtype=bool)
    )
    for junction, color, label, z in (
        (True, JUNCTION_LANE_COLOR, "junction lane", 1.0),
        (False, LANE_COLOR, "lane", 1.1),
    ):
        segs = [
            np.asarray(scene.lane_xy[i][scene.lane_valid[i]], dtype=np.float64)
            for i in range(scene.num_lanes)
            if bool(lane_junction[i]) == junction and scene.lane_valid[i].sum() >= 2
        ]
        if segs:
            ax.add_collection(LineCollection(segs, colors=color, linewidths=1.0, zorder=z))
            handles.append(Line2D([], [], color=color, lw=1.0, label=label))
    if scene.lane_tl_state is not None:
        for state, color in TL_COLORS.items():
            lanes = np.flatnonzero((scene.lane_tl_state == state) & scene.lane_valid.any(axis=1))
            if lanes.size == 0:
                continue
            ends = np.stack([scene.lane_xy[i][np.flatnonzero(scene.lane_valid[i])[-1]] for i in lanes])
            ax.scatter(
                ends[:, 0],
                ends[:, 1],
                s=22,
                marker="s",
                color=color,
                edgecolors="k",
                linewidths=0.4,
                zorder=2,
            )
            name = TrafficLightState(state).name.lower()
            handles.append(
                Line2D([], [], ls="", marker="s", color=color, mec="k", mew=0.4, label=f"light {name}")
            )

    # Agents: others first so the ego and highlighted ones are drawn on top.
    order = sorted(range(scene.num_agents), key=lambda i: (i == ego, int(scene.ids[i]) in highlight))
    types_seen: set[int] = set()
    for i in order:
        color = _agent_color(scene, i, highlight)
        important = i == ego or int(scene.ids[i]) in highlight
        z = 5.0 if important else 3.0
        hv = scene.history_valid[i]
        if show_history and hv.sum() >= 2:
            pts = scene.history_xy[i][hv]
            alpha = 0.9 if scene.current_valid[i] else 0.35
            ax.plot(pts[:, 0], pts[:, 1], color=color, lw=2.0 if important else 1.4, alpha=alpha, zorder=z)
        if show_future and scene.future_xy is not None and scene.future_valid is not None:
            fv = scene.future_valid[i]
            if fv.any():
                pts = scene.future_xy[i][fv]
                if scene.current_valid[i]:
                    pts = np.concatenate([scene.current_xy[i][None], pts])
                ax.plot(pts[:, 0], pts[:, 1], color=color, lw=1.2, ls="--", alpha=0.75, zorder=z - 0.5)
        if not scene.current_valid[i]:
            continue
        if i != ego and int(scene.ids[i]) not in highlight:
            types_seen.add(int(scene.types[i]))
        corners = _box_corners(scene.current_xy[i], float(scene.history_heading[i, -1]), scene.size_lw[i])
        ax.add_patch(
            Polygon(corners, closed=True, facecolor=color, edgecolor="k", lw=0.6, alpha=0.95, zorder=z + 1)
        )
        if float(np.max(scene.size_lw[i])) < _MIN_BOX_M:  # keep pedestrians and small objects visible
            x, y = float(scene.current_xy[i][0]), float(scene.current_xy[i][1])
            ax.scatter([x], [y], s=16, color=color, edgecolors="k", linewidths=0.5, zorder=z + 1)
        front = 0.5 * (corners[0] + corners[1])
        ax.plot(
            [scene.current_xy[i][0], front[0]],
            [scene.current_xy[i][1], front[1]],
            color="k",
            lw=0.7,
            zorder=z + 1.1,
        )
        if label_ids or important:
            name = str(scene.id_names[i]) if scene.id_names is not None else str(int(scene.ids[i]))
            ax.annotate(
                name,
                xy=(float(scene.current_xy[i][0]), float(scene.current_xy[i][1])),
                xytext=(4, 4),
                textcoords="offset points",
                fontsize=7,
                color="k",
                zorder=z + 2,
                clip_on=True,
            )

    handles.append(Patch(facecolor=EGO_COLOR, edgecolor="k", label="ego"))
    if highlight:
        handles.append(Patch(facecolor=HIGHLIGHT_COLOR, edgecolor="k", label="highlighted"))
    for t in sorted(types_seen):
        handles.append(
            Patch(facecolor=TYPE_COLORS.get(t, "#7f7f7f"), edgecolor="k", label=AgentType(t).name.lower())
        )
    if show_history:
        handles.append(Line2D([], [], color="k", lw=1.4, label="history"))
    if show_future and scene.future_xy is not None:
        handles.append(Line2D([], [], color="k", lw=1.2, ls="--", label="ground-truth future"))

    # Predictions.
    if gmms is not None:
        items: list[tuple[str, Prediction]]
        if isinstance(gmms, Mapping):
            items = []
            for agent_id, pred in gmms.items():
                idx = np.flatnonzero(scene.ids == int(agent_id))
                color = _agent_color(scene, int(idx[0]), highlight) if idx.size else _PREDICTION_CYCLE[0]
                items.append((color, pred))
        else:
            preds = (
                _split_batch(gmms) if hasattr(gmms, "means") or isinstance(gmms, np.ndarray) else list(gmms)
            )
            items = [(_PREDICTION_CYCLE[k % len(_PREDICTION_CYCLE)], pred) for k, pred in enumerate(preds)]
        for color, pred in items:
            means, probs = prediction_modes(pred)
            if gmm_frame is not None:
                means = np.asarray(gmm_frame.to_world(means), dtype=np.float64)
            alphas = 0.15 + 0.85 * probs / max(float(probs.max()), 1e-12)
            for k in np.argsort(probs):
                m = means[k]
                ax.plot(m[:, 0], m[:, 1], color=color, lw=1.6, alpha=float(alphas[k]), zorder=6)
                ax.scatter(m[-1:, 0], m[-1:, 1], s=10, color=color, alpha=float(alphas[k]), zorder=6)
        if items:
            handles.append(
                Line2D([], [], color="k", lw=1.6, marker="o", ms=3, label="prediction (alpha = prob.)")
            )

    r = float(view_radius_m)
    ax.set_xlim(center[0] - r, center[0] + r)
    ax.set_ylim(center[1] - r, center[1] + r)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3, alpha=0.4)
    if title is not None:
        ax.set_title(title)
    if legend:
        ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    return ax


def save_scene_plot(
    scene: Scene,
    path: str | os.PathLike[str],
    *,
    figsize_in: tuple[float, float] = (8.0, 8.0),
    dpi: int = 150,
    **plot_kwargs: Any,
) -> Path:
    """Render a scene with `plot_scene` to an image file, written atomically.

    Args:
        scene: any validated scene.
        path: destination; the format follows the suffix (``.png``, ``.pdf``, ``.svg``, ...).
        figsize_in: figure size [inch].
        dpi: resolution of raster formats.
        **plot_kwargs: passed to `plot_scene` (``highlight_ids``, ``gmms``, ``title``, ...).

    Returns:
        The path written.
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = _new_figure(figsize_in)
    plot_scene(scene, ax, **plot_kwargs)
    fig.tight_layout()
    fmt = out.suffix.lstrip(".").lower() or "png"
    with open_atomic(out) as fh:
        fig.savefig(fh, format=fmt, dpi=dpi)
    return out


def prediction_modes(pred: Prediction) -> tuple[NDArrayFloat64, NDArrayFloat64]:
    """Means and normalised probabilities of one prediction (see `plot_scene`'s ``gmms``).

    Args:
        pred: an object with ``means`` and ``probs``/``probabilities``/``weights``/``logits``
            (e.g. `cbp_prio.gmm.TrajectoryGMM` of batch shape () or (1,)), a tuple
            ``(means, probs)``, or a means array (K, F, 2) or (F, 2).

    Returns:
        ``(means, probs)``: (K, F, 2) means and (K,) probabilities summing to 1.

    Raises:
        ValueError: the means are not (K, F, 2) / (F, 2) or the probabilities do not match K.
    """
    means, probs = _raw_modes(pred)
    m = np.asarray(means, dtype=np.float64)
    if m.ndim == 2:
        m = m[None]
    while m.ndim > 3 and m.shape[0] == 1:  # a batch of one, e.g. TrajectoryGMM of batch shape (1,)
        m = m[0]
    if m.ndim != 3 or m.shape[-1] != 2:
        raise ValueError(f"prediction means: expected (K, F, 2) or (F, 2), got {m.shape}")
    K = m.shape[0]
    p = np.full(K, 1.0 / K) if probs is None else np.asarray(probs, dtype=np.float64).reshape(-1)
    if p.shape != (K,):
        raise ValueError(f"prediction probabilities: expected ({K},), got {p.shape}")
    p = np.clip(p, 0.0, None)
    total = float(p.sum())
    return m, (p / total if total > 0 else np.full(K, 1.0 / K))


def _raw_modes(pred: Prediction) -> tuple[Any, Any]:
    """``(means, probs or None)`` of a prediction in any accepted form, shapes unchecked."""
    if isinstance(pred, tuple) and len(pred) == 2:
        return pred[0], pred[1]
    if not hasattr(pred, "means"):
        return pred, None
    for name in ("probs", "probabilities", "weights"):
        value = getattr(pred, name, None)
        if value is not None and not callable(value):
            return pred.means, value
    logits = getattr(pred, "logits", None)
    if logits is None:
        return pred.means, None
    z = np.asarray(logits, dtype=np.float64)
    z = np.exp(z - z.max(axis=-1, keepdims=True))
    return pred.means, z / z.sum(axis=-1, keepdims=True)


def _split_batch(pred: Prediction) -> list[Prediction]:
    """One prediction per leading index when the means are batched (N, K, F, 2), else ``[pred]``."""
    means, probs = _raw_modes(pred)
    m = np.asarray(means, dtype=np.float64)
    if m.ndim != 4:
        return [pred]
    p = None if probs is None else np.asarray(probs, dtype=np.float64).reshape(m.shape[0], m.shape[1])
    return [(m[n], None if p is None else p[n]) for n in range(m.shape[0])]


def _new_figure(figsize_in: tuple[float, float]) -> tuple[Figure, Axes]:
    """Axes on a new figure with its own Agg canvas (no pyplot, no global backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize_in)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _agent_color(scene: Scene, i: int, highlight: Collection[int]) -> str:
    if i == scene.ego_index:
        return EGO_COLOR
    if int(scene.ids[i]) in highlight:
        return HIGHLIGHT_COLOR
    return TYPE_COLORS.get(int(scene.types[i]), "#7f7f7f")


def _box_corners(xy: NDArrayFloat, heading_rad: float, size_lw: NDArrayFloat) -> NDArrayFloat64:
    """(4, 2) corners of an oriented box: front-left, front-right, rear-right, rear-left."""
    half_l, half_w = 0.5 * float(size_lw[0]), 0.5 * float(size_lw[1])
    local = np.array([[half_l, half_w], [half_l, -half_w], [-half_l, -half_w], [-half_l, half_w]])
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(xy, dtype=np.float64) + local @ rot.T
