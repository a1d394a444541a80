"""A few real training steps on a tiny generated set lower the loss; resume continues exactly."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from model_helpers import following_scene, tiny_config

from cbp_prio.model.train import CHECKPOINT_NAME, METRICS_NAME, train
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


def test_warm_start_adds_mode_compat_and_refuses_other_changes(tiny_data: Path, tmp_path: Path) -> None:
    """A model without the query-mode compatibility warm-starts one with it (the new module from
    zero, so its first step sees the same predictions); any other architecture change is refused."""
    cfg = tiny_config(steps=10, log_every=5, checkpoint_every=10)
    first = train(tiny_data, tmp_path / "first", cfg, progress=False)
    short = tiny_config(steps=5, log_every=5, checkpoint_every=5)
    compat = replace(short, model=replace(short.model, mode_compat=True))
    train(tiny_data, tmp_path / "plain", short, init_from=first, progress=False)
    train(tiny_data, tmp_path / "compat", compat, init_from=first, progress=False)
    row = {n: json.loads((tmp_path / n / METRICS_NAME).read_text().splitlines()[0]) for n in ("plain", "compat")}
    assert row["compat"]["loss"] == pytest.approx(row["plain"]["loss"], rel=0.05)
    saved = torch.load(tmp_path / "compat" / "model.pt", weights_only=False)
    assert saved["config"]["model"]["mode_compat"] is True
    assert any(k.startswith("mode_compat.") for k in saved["model"])
    wider = replace(short, model=replace(short.model, hidden=short.model.hidden + 8))
    with pytest.raises(ValueError, match="model config differs"):
        train(tiny_data, tmp_path / "wider", wider, init_from=first, progress=False)
    back = replace(short, model=replace(short.model, mode_compat=False))
    with pytest.raises(ValueError, match="model config differs"):
        train(tiny_data, tmp_path / "back", back, init_from=tmp_path / "compat" / "model.pt", progress=False)
    conflict = replace(short, model=replace(short.model, mode_compat=True, query_conflict=True))
    train(tiny_data, tmp_path / "conflict", conflict, init_from=tmp_path / "compat" / "model.pt", progress=False)
    saved = torch.load(tmp_path / "conflict" / "model.pt", weights_only=False)
    assert saved["config"]["model"]["query_conflict"] is True
    assert any(k.startswith("conflict_in.") for k in saved["model"])
    gated = replace(conflict, model=replace(conflict.model, query_pair_gate=True))
    train(tiny_data, tmp_path / "gated", gated, init_from=tmp_path / "conflict" / "model.pt", progress=False)
    saved = torch.load(tmp_path / "gated" / "model.pt", weights_only=False)
    assert saved["config"]["model"]["query_pair_gate"] is True
    assert any(k.startswith("pair_gain.") for k in saved["model"])


@pytest.mark.parametrize("scale", [0.0, 1.0])
def test_new_module_lr_scale_applies_to_the_added_module_only(tiny_data: Path, tmp_path: Path, scale: float) -> None:
    """``new_module_lr_scale`` multiplies the learning rate of what the warm start added: at 0 the
    zero-initialised compatibility head stays zero while the rest of the network still trains."""
    cfg = tiny_config(steps=5, log_every=5, checkpoint_every=5)
    first = train(tiny_data, tmp_path / "first", cfg, progress=False)
    compat = replace(
        cfg,
        model=replace(cfg.model, mode_compat=True),
        train=replace(cfg.train, new_module_lr_scale=scale, weight_decay=0.0),
    )
    train(tiny_data, tmp_path / "compat", compat, init_from=first, progress=False)
    before = torch.load(first, weights_only=False)["model"]
    after = torch.load(tmp_path / "compat" / "model.pt", weights_only=False)["model"]
    head_moved = float(after["mode_compat.2.weight"].abs().max())
    assert (head_moved == 0.0) == (scale == 0.0)
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_every_checkpoint_gets_a_validation_row_when_log_steps_do_not_align(tiny_data: Path, tmp_path: Path) -> None:
    """Checkpoints every 4 steps, log lines every 5: the validation (and control) metrics are still
    written at steps 4 and 8 (they used to appear only at common multiples, here 20)."""
    cfg = tiny_config(steps=10, log_every=5, checkpoint_every=4)
    train(tiny_data, tmp_path, cfg, progress=False)
    rows = [json.loads(x) for x in (tmp_path / METRICS_NAME).read_text().splitlines()]
    assert [r["step"] for r in rows] == [4, 5, 8, 10]
    assert [r["step"] for r in rows if "val_nll" in r] == [4, 8, 10]


def test_surprise_weights_favour_rows_whose_query_the_marginal_did_not_expect() -> None:
    """Row 0 marginal; row 1's query agent (agent 2) moves exactly as the marginal row predicts it, row
    2's query agent (agent 3) 10 m away from it, row 3's query agent is not predicted: weights 1, below
    1, above 1, 1; the mean over the two scored rows is 1 (the ratio to the batch mean) and strength 0
    or a batch without a marginal row gives all ones."""
    from cbp_prio.model.network import GMMTensors
    from cbp_prio.model.train import surprise_weights

    B, Q, N, K, F = 1, 4, 3, 2, 5
    means = torch.zeros(B, Q, N, K, F, 2)
    means[0, 0, 1, :, :, 0] = torch.arange(1, F + 1, dtype=torch.float32)  # agent 2's marginal: +1 m/step
    means[0, 0, 2, :, :, 1] = 5.0  # agent 3's marginal stays at y = 5
    refined = GMMTensors(
        logits=torch.zeros(B, Q, N, K), means=means, log_sigmas=torch.zeros(B, Q, N, K, F, 2),
        rho=torch.zeros(B, Q, N, K, F),
    )
    query_xy = torch.zeros(B, Q, F, 2)
    query_xy[0, 1, :, 0] = torch.arange(1, F + 1, dtype=torch.float32)  # as predicted
    query_xy[0, 2, :, 1] = 15.0  # 10 m off its marginal
    batch = {
        "query_agent": torch.tensor([[-1, 2, 3, 7]]),
        "query_xy": query_xy,
        "predict_index": torch.tensor([[1, 2, 3]]),
        "predict_valid": torch.ones(B, N),
    }
    w = surprise_weights(refined, batch, 1.0)[0]
    assert float(w[0]) == 1.0 and float(w[3]) == 1.0
    assert float(w[1]) == pytest.approx(0.25) and float(w[2]) == pytest.approx(2.0)  # ratios 0 -> clip, 2
    half = surprise_weights(refined, batch, 0.5)[0]
    assert float(half[2]) == pytest.approx(1.5)
    assert torch.equal(surprise_weights(refined, batch, 0.0), torch.ones(B, Q))
    no_marginal = {**batch, "query_agent": torch.tensor([[1, 2, 3, 7]])}
    assert torch.equal(surprise_weights(refined, no_marginal, 1.0), torch.ones(B, Q))


def test_surprise_weight_trains_and_is_stored(tiny_data: Path, tmp_path: Path) -> None:
    """A few steps with the weighting run, log finite losses and store the weight in the checkpoint."""
    cfg = tiny_config(steps=5, log_every=5, checkpoint_every=5)
    weighted = replace(cfg, loss=replace(cfg.loss, surprise_weight=1.0))
    train(tiny_data, tmp_path, weighted, progress=False)
    row = json.loads((tmp_path / METRICS_NAME).read_text().splitlines()[0])
    assert np.isfinite(row["loss"])
    saved = torch.load(tmp_path / "model.pt", weights_only=False)
    assert saved["config"]["loss"]["surprise_weight"] == 1.0
