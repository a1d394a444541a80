"""`cbp-prio evaluate --convention`: the plumbing around `cbp_prio.metrics` conventions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from cbp_prio.gmm import TrajectoryGMM  # noqa: E402
from cbp_prio.metrics import av2_metrics, extend_constant_velocity  # noqa: E402
from cbp_prio.model.evaluate import convention_scores  # noqa: E402


def test_extend_constant_velocity() -> None:
    xy = np.zeros((2, 6, 2))
    xy[0, :3] = [[1.0, 0.0], [2.0, 0.0], [3.0, 0.5]]
    xy[1, :3] = [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    xy[:, 3:] = 99.0  # unknown steps are never read
    out = extend_constant_velocity(xy, 3, 0.2)
    np.testing.assert_allclose(out[0, 3:], [[4.0, 1.0], [5.0, 1.5], [6.0, 2.0]])
    np.testing.assert_allclose(out[1, 3:], 0.0)
    np.testing.assert_array_equal(extend_constant_velocity(xy, 6, 0.2), xy)


def test_convention_scores_keys_and_values() -> None:
    F = 40
    truth = np.stack([np.arange(1.0, F + 1), np.zeros(F)], axis=-1)[None]
    means = (truth + [0.0, 0.5])[:, None]  # (1, K=1, F, 2): 0.5 m to the left all along
    g = TrajectoryGMM(np.zeros((1, 1)), means, np.zeros((1, 1, F, 2)), np.zeros((1, 1, F)))
    valid = np.ones((1, F), dtype=bool)
    args = (g, truth, valid, np.zeros(1), np.array([10.0]), 0.2)
    assert convention_scores("paper", *args) == {}
    av2 = convention_scores("av2", *args)
    assert av2.keys() == {f"av2/{k}" for k in av2_metrics(g, truth, valid)}
    np.testing.assert_allclose(av2["av2/minfde6"], 0.5)
    womd = convention_scores("womd", *args)
    np.testing.assert_allclose(womd["womd/minade@8s"], 0.5)
    # 0.5 m lateral at ~10 m/s (scale 0.95): inside 1.0 * 0.95 m at 3 s -> hit
    np.testing.assert_array_equal(womd["womd/miss_rate@3s"], 0.0)
    with pytest.raises(ValueError, match="convention"):
        convention_scores("nuplan", *args)


def test_tiny_model_scores_womd_records_in_both_conventions(tmp_path: Path) -> None:
    """Records built here -> convert -> score_pairs with a tiny untrained model, WOMD and AV2 conventions."""
    pytest.importorskip("google.protobuf")
    pytest.importorskip("google_crc32c")
    from model_helpers import tiny_config

    from cbp_prio.model.evaluate import score_pairs, summarise
    from cbp_prio.model.train import build_model
    from cbp_prio.sources.convert import ConvertConfig, convert
    from cbp_prio.sources.shards import iter_scenes
    from tests.sources.womd_records import CURRENT, make_scenario, write_womd

    write_womd(tmp_path / "src" / "x.tfrecord", [make_scenario("a"), make_scenario("b", CURRENT + 61)])
    convert(tmp_path / "src", tmp_path / "data", ConvertConfig("womd"), progress=False)
    model = build_model(tiny_config()).eval()
    for conv, key in (("womd", "minade@8s"), ("av2", "brier_minfde6")):
        s = summarise(score_pairs(model, list(iter_scenes(tmp_path / "data")), progress=False, convention=conv))
        assert s["marginal"][conv][f"{key}_rows"] > 0 and np.isfinite(s["marginal"][conv][key])
        # the record cut at 6 s has F = 40 with the last 2 s invalid: no vehicle is known over the
        # whole horizon, so it has no query (unlike AV2 data, whose scenes end at F = 30)
        assert s["scenes"] == 1


def test_designated_tracks_scored_once_each_per_type(tmp_path: Path) -> None:
    """WOMD tracks_to_predict (a vehicle and a pedestrian per record) -> per-type means and their mean."""
    pytest.importorskip("google.protobuf")
    pytest.importorskip("google_crc32c")
    from model_helpers import tiny_config

    from cbp_prio.model.designated import designated_ids, iter_designated, score_designated, summarise_designated
    from cbp_prio.model.train import build_model
    from cbp_prio.sources.convert import ConvertConfig, convert
    from tests.sources.womd_records import CURRENT, make_scenario, write_womd

    write_womd(tmp_path / "src" / "x.tfrecord", [make_scenario("a"), make_scenario("b", CURRENT + 61)])
    convert(tmp_path / "src", tmp_path / "data", ConvertConfig("womd"), progress=False)
    model = build_model(tiny_config()).eval()
    scores = score_designated(model, iter_designated(tmp_path / "data", "womd"), "womd", progress=False)
    s = summarise_designated(scores, "womd")
    assert (s["tracks"], s["scenes"], s["not_in_features"]) == (4, 2, 0)
    assert set(s["marginal"]["by_type"]) == {"vehicle", "pedestrian"}
    key = "minade@3s"
    per_type = [s["marginal"]["by_type"][t][key] for t in ("vehicle", "pedestrian")]
    assert s["marginal"]["mean_over_types"][key] == pytest.approx(np.mean(per_type))
    assert s["marginal"][f"{key}_rows"] == 4
    assert s["marginal"]["minfde@8s_rows"] == 2  # the 6 s record has no truth at 8 s
    assert designated_ids({"focal_id": 7}, "av2") == [7] and designated_ids({"focal_id": None}, "av2") == []
    with pytest.raises(ValueError, match="av2 or womd|convention"):
        designated_ids({}, "paper")
