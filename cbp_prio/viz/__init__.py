"""Plots of scenes and predictions (matplotlib, imported only when something is drawn).

`plot_scene` draws any `cbp_prio.Scene` (lanes, agents, history, ground truth, predictions) on a
matplotlib ``Axes`` in two steps: `scene_layout` computes what to draw (numpy only, options in a
frozen `PlotOptions`), `draw_layout` puts it on the axes. `save_scene_plot` renders one to an
image file; ``cbp-prio show`` is the command-line front end (`cbp_prio.viz.cli`).
"""

from __future__ import annotations

from cbp_prio.viz.scene_plot import PlotOptions, SceneLayout, plot_scene, save_scene_plot, scene_layout

__all__ = ["PlotOptions", "SceneLayout", "plot_scene", "save_scene_plot", "scene_layout"]
