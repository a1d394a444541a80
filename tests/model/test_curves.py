"""The learning-curve plot reads a run folder's log and writes a PNG."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cbp_prio.model.config import ExperimentConfig
from cbp_prio.model.curves import plot, read_metrics


def test_plot_writes_a_png(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(ExperimentConfig().to_dict()))
    rows = [
        {"step": 10, "samples": 640, "nll": 9.0},
        {"step": 20, "samples": 1280, "nll": 8.0, "val_nll": 8.5, "ctrl_conditional_gain": 0.01},
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert read_metrics(run) == rows
    out = plot([run], tmp_path / "curves.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
