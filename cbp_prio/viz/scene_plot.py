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
from dataclasses import dataclass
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


@dataclass(frozen=True)
class PlotOptions:
    """How `plot_scene` draws a scene: everything except the scene and the predictions.

    Attributes:
        highlight_ids: agent ids drawn in the highlight colour and labelled (e.g. the agents a
            selector chose); the ego is always highlighted in its own colour.
        view_radius_m: half-width of the square view [m] (> 0).
        center_xy: (2,) view centre [m] in the world frame; the ego's current position when None.
        show_future: draw the ground-truth future (when the scene has one).
        show_history: draw history tracks.
        label_ids: write the id (original name when the scene has ``id_names``) beside every
            agent; ego and highlighted agents are always labelled.
        legend: draw a legend.
        title: axes title.
    """

    highlight_ids: tuple[int, ...] = ()
    view_radius_m: float = 60.0
    center_xy: tuple[float, float] | None = None
    show_future: bool = True
    show_history: bool = True
    label_ids: bool = False
    legend: bool = True
    title: str | None = None

    def __post_init__(self) -> None:
        """Normalise ids and centre to python numbers and check the view.

        Raises:
            ValueError: ``view_radius_m`` is not a finite positive number or ``center_xy`` is not 2 finite numbers.
        """
        object.__setattr__(self, "highlight_ids", tuple(int(i) for i in self.highlight_ids))
        r = float(self.view_radius_m)
        if not (np.isfinite(r) and r > 0):
            raise ValueError(f"view_radius_m: expected a finite positive number, got {self.view_radius_m!r}")
        object.__setattr__(self, "view_radius_m", r)
        if self.center_xy is not None:
            c = np.asarray(self.center_xy, dtype=np.float64).reshape(-1)
            if c.shape != (2,) or not np.isfinite(c).all():
                raise ValueError(f"center_xy: expected 2 finite numbers, got {self.center_xy!r}")
            object.__setattr__(self, "center_xy", (float(c[0]), float(c[1])))


@dataclass(frozen=True)
class LegendEntry:
    """One legend item: a line (``ls`` / ``marker`` set as needed) or a filled patch (``patch``)."""

    label: str
    color: str
    patch: bool = False
    lw: float = 1.0
    ls: str = "-"
    marker: str = ""


@dataclass(frozen=True)
class AgentGlyph:
    """How one agent is drawn: colour, z-order, tracks [m, world frame] and, when present now, its box.

    Attributes:
        color: box and track colour.
        zorder: base z-order (tracks at it, the box above).
        history_xy: (n, 2) valid history points, or None when not drawn.
        history_alpha: opacity of the history track.
        history_lw: its line width.
        future_xy: (m, 2) ground-truth future from the current position, or None.
        box_xy: (4, 2) oriented box corners (front-left, front-right, rear-right, rear-left), or None
            when the agent is not observed now.
        dot: draw a dot on the box (small objects such as pedestrians).
        heading_xy: (2, 2) from the centre to the middle of the front edge (with ``box_xy``).
        label: text beside the agent, or None.
    """

    color: str
    zorder: float
    history_xy: NDArrayFloat64 | None
    history_alpha: float
    history_lw: float
    future_xy: NDArrayFloat64 | None
    box_xy: NDArrayFloat64 | None
    dot: bool
    heading_xy: NDArrayFloat64 | None
    label: str | None


@dataclass(frozen=True)
class PredictionGlyph:
    """One predicted agent: (K, F, 2) world-frame mode means and their (K,) opacities."""

    color: str
    means_xy: NDArrayFloat64
    alphas: NDArrayFloat64


@dataclass(frozen=True)
class SceneLayout:
    """Everything `draw_layout` puts on the axes, computed from the scene without matplotlib.

    Attributes:
        lanes: per lane style ``(polylines (n_i, 2), colour, z-order)``.
        lights: per signal state ``(lane-end points (n, 2), colour)``.
        agents: in drawing order (others first, the ego and highlighted agents on top).
        predictions: predicted agents.
        legend: legend entries in order (empty when the legend is off).
        xlim: x range of the view [m].
        ylim: y range of the view [m].
        title: axes title or None.
    """

    lanes: tuple[tuple[tuple[NDArrayFloat64, ...], str, float], ...]
    lights: tuple[tuple[NDArrayFloat64, str], ...]
    agents: tuple[AgentGlyph, ...]
    predictions: tuple[PredictionGlyph, ...]
    legend: tuple[LegendEntry, ...]
    xlim: tuple[float, float]
    ylim: tuple[float, float]
    title: str | None


def plot_scene(
    scene: Scene,
    ax: Axes | None = None,
    *,
    gmms: Mapping[int, Prediction] | Sequence[Prediction] | Prediction | None = None,
    gmm_frame: EgoFrame | None = None,
    options: PlotOptions | None = None,
) -> Axes:
    """Draw a scene on a matplotlib axes (`scene_layout`, then `draw_layout`).

    Args:
        scene: any validated scene.
        ax: axes to draw on; a new Agg figure (8 x 8 in) is made when None.
        gmms: predicted trajectories, either a mapping agent id -> prediction (drawn in that
            agent's colour) or a sequence of predictions (drawn in a colour cycle). A prediction is
            an object with ``means`` (K, F, 2) and ``probs``/``probabilities``/``weights`` or
            ``logits`` (K,), a tuple ``(means, probs)``, or a means array (K, F, 2) / (F, 2);
            a single batched prediction (means (N, K, F, 2), e.g. a `cbp_prio.gmm.TrajectoryGMM`
            of batch shape (N,)) is drawn as N predictions. Mode opacity follows its probability.
        gmm_frame: when given, prediction means are in this ego frame and are converted to the
            world frame; when None they are in the world frame.
        options: what to draw and the view (default `PlotOptions()`).

    Returns:
        The axes drawn on.
    """
    if ax is None:
        _, ax = _new_figure((8.0, 8.0))
    return draw_layout(ax, scene_layout(scene, gmms=gmms, gmm_frame=gmm_frame, options=options))


def scene_layout(
    scene: Scene,
    *,
    gmms: Mapping[int, Prediction] | Sequence[Prediction] | Prediction | None = None,
    gmm_frame: EgoFrame | None = None,
    options: PlotOptions | None = None,
) -> SceneLayout:
    """What `plot_scene` draws, as numbers (no matplotlib): lanes, lights, agents, predictions, legend, view.

    Args:
        scene: any validated scene.
        gmms: predictions (see `plot_scene`).
        gmm_frame: the ego frame of the prediction means, or None for world-frame means.
        options: what to draw and the view (default `PlotOptions()`).

    Returns:
        The layout.
    """
    opt = PlotOptions() if options is None else options
    highlight = set(opt.highlight_ids) - {scene.ego_id}
    lanes, lane_legend = _lane_glyphs(scene)
    lights, light_legend = _light_glyphs(scene)
    agents, types_seen = _agent_glyphs(scene, highlight, opt)
    predictions = _prediction_glyphs(scene, gmms, gmm_frame, highlight)
    center = np.asarray(scene.current_xy[scene.ego_index] if opt.center_xy is None else opt.center_xy, np.float64)
    r = opt.view_radius_m
    legend: tuple[LegendEntry, ...] = ()
    if opt.legend:
        legend = (
            *lane_legend,
            *light_legend,
            *_agent_legend(scene, highlight, types_seen, opt),
            *((LegendEntry("prediction (alpha = prob.)", "k", lw=1.6, marker="o"),) if predictions else ()),
        )
    return SceneLayout(
        lanes=lanes,
        lights=lights,
        agents=agents,
        predictions=predictions,
        legend=legend,
        xlim=(float(center[0] - r), float(center[0] + r)),
        ylim=(float(center[1] - r), float(center[1] + r)),
        title=opt.title,
    )


def _lane_glyphs(
    scene: Scene,
) -> tuple[tuple[tuple[tuple[NDArrayFloat64, ...], str, float], ...], list[LegendEntry]]:
    """Lane polylines grouped by style (junction lanes below the others) and their legend entries."""
    junction_of = (
        scene.lane_is_intersection if scene.lane_is_intersection is not None else np.zeros(scene.num_lanes, bool)
    )
    groups = []
    legend = []
    for junction, color, label, z in (
        (True, JUNCTION_LANE_COLOR, "junction lane", 1.0),
        (False, LANE_COLOR, "lane", 1.1),
    ):
        segs = tuple(
            np.asarray(scene.lane_xy[i][scene.lane_valid[i]], dtype=np.float64)
            for i in range(scene.num_lanes)
            if bool(junction_of[i]) == junction and scene.lane_valid[i].sum() >= 2
        )
        if segs:
            groups.append((segs, color, z))
            legend.append(LegendEntry(label, color))
    return tuple(groups), legend


def _light_glyphs(scene: Scene) -> tuple[tuple[tuple[NDArrayFloat64, str], ...], list[LegendEntry]]:
    """Last valid point of every signalised lane, per signal state, and the legend entries."""
    if scene.lane_tl_state is None:
        return (), []
    out = []
    legend = []
    for state, color in TL_COLORS.items():
        lanes = np.flatnonzero((scene.lane_tl_state == state) & scene.lane_valid.any(axis=1))
        if lanes.size == 0:
            continue
        ends = np.stack([scene.lane_xy[i][np.flatnonzero(scene.lane_valid[i])[-1]] for i in lanes])
        out.append((np.asarray(ends, dtype=np.float64), color))
        legend.append(LegendEntry(f"light {TrafficLightState(state).name.lower()}", color, ls="", marker="s"))
    return tuple(out), legend


def _agent_glyphs(scene: Scene, highlight: set[int], opt: PlotOptions) -> tuple[tuple[AgentGlyph, ...], set[int]]:
    """Agents in drawing order, and the types of the plain (not ego, not highlighted) agents drawn now."""
    ego = scene.ego_index
    order = sorted(range(scene.num_agents), key=lambda i: (i == ego, int(scene.ids[i]) in highlight))
    glyphs = []
    types_seen: set[int] = set()
    for i in order:
        important = i == ego or int(scene.ids[i]) in highlight
        now = bool(scene.current_valid[i])
        if now and not important:
            types_seen.add(int(scene.types[i]))
        box = heading = None
        if now:
            box = _box_corners(scene.current_xy[i], float(scene.history_heading[i, -1]), scene.size_lw[i])
            heading = np.stack([np.asarray(scene.current_xy[i], np.float64), 0.5 * (box[0] + box[1])])
        name = str(scene.id_names[i]) if scene.id_names is not None else str(int(scene.ids[i]))
        glyphs.append(
            AgentGlyph(
                color=_agent_color(scene, i, highlight),
                zorder=5.0 if important else 3.0,
                history_xy=_history_track(scene, i) if opt.show_history else None,
                history_alpha=0.9 if now else 0.35,
                history_lw=2.0 if important else 1.4,
                future_xy=_future_track(scene, i) if opt.show_future else None,
                box_xy=box,
                dot=now and float(np.max(scene.size_lw[i])) < _MIN_BOX_M,  # keep small objects visible
                heading_xy=heading,
                label=name if now and (opt.label_ids or important) else None,
            )
        )
    return tuple(glyphs), types_seen


def _history_track(scene: Scene, i: int) -> NDArrayFloat64 | None:
    """(n, 2) valid history points of agent row ``i``, or None with fewer than 2."""
    hv = scene.history_valid[i]
    return np.asarray(scene.history_xy[i][hv], dtype=np.float64) if hv.sum() >= 2 else None


def _future_track(scene: Scene, i: int) -> NDArrayFloat64 | None:
    """Ground-truth future of agent row ``i`` (from its current position when observed now), or None."""
    if scene.future_xy is None or scene.future_valid is None or not scene.future_valid[i].any():
        return None
    pts = np.asarray(scene.future_xy[i][scene.future_valid[i]], dtype=np.float64)
    if scene.current_valid[i]:
        pts = np.concatenate([np.asarray(scene.current_xy[i], np.float64)[None], pts])
    return pts


def _agent_legend(scene: Scene, highlight: set[int], types_seen: set[int], opt: PlotOptions) -> list[LegendEntry]:
    """Legend entries of the agents and tracks."""
    out = [LegendEntry("ego", EGO_COLOR, patch=True)]
    if highlight:
        out.append(LegendEntry("highlighted", HIGHLIGHT_COLOR, patch=True))
    out += [
        LegendEntry(AgentType(t).name.lower(), TYPE_COLORS.get(t, "#7f7f7f"), patch=True) for t in sorted(types_seen)
    ]
    if opt.show_history:
        out.append(LegendEntry("history", "k", lw=1.4))
    if opt.show_future and scene.future_xy is not None:
        out.append(LegendEntry("ground-truth future", "k", lw=1.2, ls="--"))
    return out


def _prediction_glyphs(
    scene: Scene,
    gmms: Mapping[int, Prediction] | Sequence[Prediction] | Prediction | None,
    gmm_frame: EgoFrame | None,
    highlight: set[int],
) -> tuple[PredictionGlyph, ...]:
    """World-frame modes and opacities of every prediction, coloured by agent or by a colour cycle."""
    if gmms is None:
        return ()
    items: list[tuple[str, Prediction]]
    if isinstance(gmms, Mapping):
        items = []
        for agent_id, pred in gmms.items():
            idx = np.flatnonzero(scene.ids == int(agent_id))
            items.append((_agent_color(scene, int(idx[0]), highlight) if idx.size else _PREDICTION_CYCLE[0], pred))
    else:
        preds = _split_batch(gmms) if hasattr(gmms, "means") or isinstance(gmms, np.ndarray) else list(gmms)
        items = [(_PREDICTION_CYCLE[k % len(_PREDICTION_CYCLE)], pred) for k, pred in enumerate(preds)]
    out = []
    for color, pred in items:
        means, probs = prediction_modes(pred)
        if gmm_frame is not None:
            means = np.asarray(gmm_frame.to_world(means), dtype=np.float64)
        alphas = 0.15 + 0.85 * probs / max(float(probs.max()), 1e-12)
        out.append(PredictionGlyph(color, means, alphas))
    return tuple(out)


def draw_layout(ax: Axes, layout: SceneLayout) -> Axes:
    """Put a `SceneLayout` on matplotlib axes.

    Args:
        ax: the axes.
        layout: from `scene_layout`.

    Returns:
        ``ax``.
    """
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    for segs, color, z in layout.lanes:
        ax.add_collection(LineCollection(list(segs), colors=color, linewidths=1.0, zorder=z))
    for ends, color in layout.lights:
        ax.scatter(ends[:, 0], ends[:, 1], s=22, marker="s", color=color, edgecolors="k", linewidths=0.4, zorder=2)
    for g in layout.agents:
        z = g.zorder
        if g.history_xy is not None:
            ax.plot(
                g.history_xy[:, 0], g.history_xy[:, 1], color=g.color, lw=g.history_lw, alpha=g.history_alpha, zorder=z
            )
        if g.future_xy is not None:
            ax.plot(g.future_xy[:, 0], g.future_xy[:, 1], color=g.color, lw=1.2, ls="--", alpha=0.75, zorder=z - 0.5)
        if g.box_xy is None or g.heading_xy is None:
            continue
        ax.add_patch(Polygon(g.box_xy, closed=True, facecolor=g.color, edgecolor="k", lw=0.6, alpha=0.95, zorder=z + 1))
        centre = g.heading_xy[0]
        if g.dot:
            ax.scatter([centre[0]], [centre[1]], s=16, color=g.color, edgecolors="k", linewidths=0.5, zorder=z + 1)
        ax.plot(g.heading_xy[:, 0], g.heading_xy[:, 1], color="k", lw=0.7, zorder=z + 1.1)
        if g.label is not None:
            ax.annotate(
                g.label,
                xy=(float(centre[0]), float(centre[1])),
                xytext=(4, 4),
                textcoords="offset points",
                fontsize=7,
                color="k",
                zorder=z + 2,
                clip_on=True,
            )
    for p in layout.predictions:
        for k in np.argsort(p.alphas, kind="stable"):
            m, a = p.means_xy[k], float(p.alphas[k])
            ax.plot(m[:, 0], m[:, 1], color=p.color, lw=1.6, alpha=a, zorder=6)
            ax.scatter(m[-1:, 0], m[-1:, 1], s=10, color=p.color, alpha=a, zorder=6)
    ax.set_xlim(*layout.xlim)
    ax.set_ylim(*layout.ylim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, lw=0.3, alpha=0.4)
    if layout.title is not None:
        ax.set_title(layout.title)
    if layout.legend:
        handles = [
            Patch(facecolor=e.color, edgecolor="k", label=e.label)
            if e.patch
            else Line2D(
                [],
                [],
                color=e.color,
                lw=e.lw,
                ls=e.ls,
                marker=e.marker,
                ms=3 if e.marker == "o" else 6,
                mec="k" if e.marker == "s" else None,
                mew=0.4 if e.marker == "s" else None,
                label=e.label,
            )
            for e in layout.legend
        ]
        ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    return ax


def save_scene_plot(
    scene: Scene,
    path: str | os.PathLike[str],
    *,
    gmms: Mapping[int, Prediction] | Sequence[Prediction] | Prediction | None = None,
    gmm_frame: EgoFrame | None = None,
    options: PlotOptions | None = None,
    figsize_in: tuple[float, float] = (8.0, 8.0),
    dpi: int = 150,
) -> Path:
    """Render a scene with `plot_scene` to an image file, written atomically.

    Args:
        scene: any validated scene.
        path: destination; the format follows the suffix (``.png``, ``.pdf``, ``.svg``, ...).
        gmms: predictions (see `plot_scene`).
        gmm_frame: the ego frame of the prediction means, or None for world-frame means.
        options: what to draw and the view (default `PlotOptions()`).
        figsize_in: figure size [inch].
        dpi: resolution of raster formats.

    Returns:
        The path written.
    """
    out = Path(path)
    fig, ax = _new_figure(figsize_in)
    plot_scene(scene, ax, gmms=gmms, gmm_frame=gmm_frame, options=options)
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
