"""A few real training steps on a tiny generated set lower the loss; resume continues exactly."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from model_helpers import following_scene, tiny_config

from cbp_prio.model.checkpoint import CHECKPOINT_NAME
from cbp_prio.model.train import METRICS_NAME, train
from cbp_prio.sources.shards import write_index, write_shard


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("data")
    rng = np.random.default_rng(0)
    records = []
    for shard in range(2):
        name = f"shard-{shard:05d}.npz"
        write_shard(root / name, [following_scene(rng, int(rng.integers(3, 9))) for _ in range(40)])
        records.append({"file": name, "num_scenes": 40})
    write_index(root, {"shards": records})
    return root


def test_training_lowers_the_loss(tiny_data: Path, tmp_path: Path) -> None:
    cfg = tiny_config(steps=60, log_every=10, checkpoint_every=60)
    train(tiny_data, tmp_path, cfg, progress=False)
    rows = [json.loads(x) for x in (tmp_path / METRICS_NAME).read_text().splitlines()]
    assert rows[-1]["step"] == 60
    assert rows[-1]["loss"] < 0.7 * rows[0]["loss"], rows
    assert rows[-1]["wade"] < rows[0]["wade"]


def test_resume_continues_exactly(tiny_data: Path, tmp_path: Path) -> None:
    cfg = tiny_config(steps=8, checkpoint_every=4, log_every=2)
    straight = tmp_path / "straight"
    train(tiny_data, straight, cfg, progress=False)
    resumed = tmp_path / "resumed"
    train(tiny_data, resumed, replace(cfg, train=replace(cfg.train, steps=4)), progress=False)
    # same config as the straight run from here on: resume from step 4 to 8
    blob = torch.load(resumed / CHECKPOINT_NAME, weights_only=False)
    blob["config"] = cfg.to_dict()
    torch.save(blob, resumed / CHECKPOINT_NAME)
    train(tiny_data, resumed, cfg, resume=True, progress=False)
    a = torch.load(straight / CHECKPOINT_NAME, weights_only=False)["model"]
    b = torch.load(resumed / CHECKPOINT_NAME, weights_only=False)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6)
    steps = [json.loads(x)["step"] for x in (resumed / METRICS_NAME).read_text().splitlines()]
    assert steps == sorted(set(steps))


def test_a_run_stopped_between_checkpoints_resumes_exactly(tiny_data: Path, tmp_path: Path) -> None:
    cfg = tiny_config(steps=6, checkpoint_every=4, log_every=2)
    straight = tmp_path / "straight"
    train(tiny_data, straight, cfg, progress=False)
    stopped = tmp_path / "stopped"
    train(tiny_data, stopped, cfg, progress=False, stop_at_step=3)
    assert torch.load(stopped / CHECKPOINT_NAME, weights_only=False)["step"] == 3
    train(tiny_data, stopped, cfg, resume=True, progress=False)
    a = torch.load(straight / CHECKPOINT_NAME, weights_only=False)
    b = torch.load(stopped / CHECKPOINT_NAME, weights_only=False)
    assert a["step"] == b["step"] == 6
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="stop_at_step"):
        train(tiny_data, tmp_path / "bad", cfg, progress=False, stop_at_step=0)


def test_resume_refuses_a_different_config(tiny_data: Path, tmp_path: Path) -> None:
    cfg = tiny_config(steps=2, checkpoint_every=2, log_every=1)
    train(tiny_data, tmp_path, cfg, progress=False)
    with pytest.raises(ValueError, match="config differs"):
        train(
            tiny_data, tmp_path, replace(cfg, train=replace(cfg.train, learning_rate=1.0)), resume=True, progress=False
        )


class _Exploit:
    """Unpickling this runs ``os.system`` (what a crafted checkpoint does under weights_only=False)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        import os

        return os.system, (f"touch {self.marker}",)


def test_resume_refuses_code_in_a_checkpoint(tiny_data: Path, tmp_path: Path) -> None:
    from cbp_prio.errors import ModelFileError

    cfg = tiny_config(steps=2, checkpoint_every=2, log_every=1)
    marker = tmp_path / "pwned"
    tmp_path.joinpath("run").mkdir()
    torch.save({"config": cfg.to_dict(), "model": {}, "meta": _Exploit(marker)}, tmp_path / "run" / CHECKPOINT_NAME)
    with pytest.raises(ModelFileError, match="not a weights-only checkpoint"):
        train(tiny_data, tmp_path / "run", cfg, resume=True, progress=False)
    assert not marker.exists()


def test_warm_start_begins_where_the_model_left_off(tiny_data: Path, tmp_path: Path) -> None:
    cfg = tiny_config(steps=40, log_every=5, checkpoint_every=40)
    first = train(tiny_data, tmp_path / "first", cfg, progress=False)
    short = tiny_config(steps=5, log_every=5, checkpoint_every=5)
    train(tiny_data, tmp_path / "fresh", short, progress=False)
    train(tiny_data, tmp_path / "warm", short, init_from=first, progress=False)
    fresh = json.loads((tmp_path / "fresh" / METRICS_NAME).read_text().splitlines()[0])
    warm = json.loads((tmp_path / "warm" / METRICS_NAME).read_text().splitlines()[0])
    assert warm["loss"] < fresh["loss"]
    meta = torch.load(tmp_path / "warm" / "model.pt", weights_only=False)["meta"]
    assert meta["init_from"] == str(first) and meta["prior_steps"] == 40
    wider = replace(short, model=replace(short.model, hidden=short.model.hidden + 8))
    with pytest.raises(ValueError, match="model config differs"):
        train(tiny_data, tmp_path / "wider", wider, init_from=first, progress=False)


def test_every_checkpoint_gets_a_validation_row_when_log_steps_do_not_align(tiny_data: Path, tmp_path: Path) -> None:
    """Checkpoints every 4 steps, log lines every 5: the validation (and control) metrics are still
    written at steps 4 and 8 (they used to appear only at common multiples, here 20)."""
    cfg = tiny_config(steps=10, log_every=5, checkpoint_every=4)
    train(tiny_data, tmp_path, cfg, progress=False)
    rows = [json.loads(x) for x in (tmp_path / METRICS_NAME).read_text().splitlines()]
    assert [r["step"] for r in rows] == [4, 5, 8, 10]
    assert [r["step"] for r in rows if "val_nll" in r] == [4, 8, 10]
