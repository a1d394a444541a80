"""Plots of scenes and predictions (matplotlib, imported only when something is drawn).

`plot_scene` draws any `cbp_prio.Scene` (lanes, agents, history, ground truth, predictions) on a
matplotlib ``Axes``; `save_scene_plot` renders one to an image file. ``cbp-prio show`` is the
command-line front end (`cbp_prio.viz.cli`).
"""

from __future__ import annotations

from cbp_prio.viz.scene_plot import plot_scene, save_scene_plot

__all__ = ["plot_scene", "save_scene_plot"]
