"""causal-bench: ranking metrics exactly, and the command on the committed tiny model (JSON keys, page, figures)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.causal.bench import auroc, average_precision
from cbp_prio.metrics import top_k_overlap

TINY_MODEL = Path(__file__).resolve().parents[1] / "data" / "tiny_model"


@pytest.mark.parametrize(
    ("scores", "labels", "want"),
    [
        ([3.0, 2.0, 1.0], [1, 0, 0], 1.0),
        ([1.0, 2.0, 3.0], [1, 0, 0], 0.0),
        ([1.0, 1.0, 1.0, 1.0], [1, 0, 1, 0], 0.5),  # ties count half
        ([0.9, 0.8, 0.7, 0.1], [1, 0, 1, 0], 0.75),
        ([1.0, 2.0], [1, 1], math.nan),
    ],
    ids=["perfect", "reversed", "all-tied", "one-swap", "one-class"],
)
def test_auroc(scores: list[float], labels: list[int], want: float) -> None:
    got = auroc(np.asarray(scores), np.asarray(labels, dtype=bool))
    assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(want)


def test_average_precision() -> None:
    pos = np.asarray([True, False, True, False])
    assert average_precision(np.asarray([0, 2, 1, 3]), pos) == pytest.approx(1.0)
    assert average_precision(np.asarray([1, 0, 3, 2]), pos) == pytest.approx((1 / 2 + 2 / 4) / 2)
    assert math.isnan(average_precision(np.asarray([0, 1]), np.asarray([False, False])))


def test_top_k_overlap() -> None:
    a = np.asarray([5, 1, 2, 9, 7])
    assert top_k_overlap(a, a, 3) == 1.0
    assert top_k_overlap(a, np.asarray([2, 7, 1, 5, 9]), 3) == pytest.approx(2 / 3)
    assert top_k_overlap(a, np.asarray([9, 7, 3, 5, 1]), 2) == 0.0
    with pytest.raises(ValueError, match="at least 8 agents"):
        top_k_overlap(a, a, 8)


def test_causal_bench_on_the_tiny_model(cf_folder: Path, cf_folder_reseeded: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from cbp_prio.causal import bench_cli

    out = tmp_path / "bench.json"
    parser = argparse.ArgumentParser()
    bench_cli.add_arguments(parser)
    args = parser.parse_args(["--data", str(cf_folder), "--model", str(TINY_MODEL), "--json", str(out),
                              "--no-progress", "--relabelled", str(cf_folder_reseeded)])
    assert bench_cli.run(args) == 0
    res = json.loads(out.read_text())
    assert set(res) >= {"ranking", "interventional", "non_causal_invariance", "pairs", "scenes", "label_stats",
                        "model_version"}
    assert res["scenes"] == 4 and res["pairs"] > 0
    for strategy in ("mi", "mi_mixture", "distance", "hybrid", "influence"):
        for label in ("reacts_to_ego", "affects_ego", "either"):
            m = res["ranking"][strategy][label]
            assert "auroc" in m and "average_precision" in m
            assert set(m["precision_at"]) == set(m["recall_at"]) == {"1", "2", "4", "8"}
            p4 = m["precision_at"]["4"]
            assert p4 is None or 0.0 <= p4 <= 1.0
    orc = res["label_stats"]["oracle_either"]
    assert orc["all"]["either"]["auroc"] == 1.0  # the oracle is perfect on its own label
    aurocs = [orc["all"][n]["auroc"] for n in ("reacts_to_ego", "affects_ego")]
    assert all(v is None or 0.0 <= v <= 1.0 for v in aurocs), aurocs  # None: no scene with both classes
    assert set(orc) - {"all"} <= {"grid", "highway", "random", "roundabout"} and "oracle_either" not in res["ranking"]
    ov = dict(res["top_k_overlap_with_exact"])
    assert ov.pop("reference") == "mi_mixture" and res["default_strategy"] == "mi"
    assert "mi_mixture" not in ov and all(m["k"] == 8 and 0.0 <= m["mean"] <= 1.0 for m in ov.values())
    assert ov["distance"]["scenes"] > 0 and ov["mi"]["mean"] < 1.0 + 1e-12
    iv = res["interventional"]
    assert set(iv["wade6"]) == {"marginal", "conditional_intervened", "conditional_factual"}
    assert "endpoint_shift_ratio" in iv and iv["pairs"] >= 0
    nc = res["non_causal_invariance"]
    assert "remove_non_causal_m" in nc and "remove_causal_m" in nc
    mi = res["mi_nats_by_label"]
    assert set(mi) == {"neither", "reacts_to_ego", "affects_ego", "either"}
    assert mi["neither"]["pairs"] + mi["either"]["pairs"] == res["pairs"]  # every labelled agent is scored
    assert mi["either"]["pairs"] >= max(mi["reacts_to_ego"]["pairs"], mi["affects_ego"]["pairs"])
    mix = res["mi_nats_by_label_query_mixture"]
    assert {k: v["pairs"] for k, v in mix.items()} == {k: v["pairs"] for k, v in mi.items()}
    assert all(v["p25"] > -1e-6 for v in mix.values() if v["pairs"])  # the exact MI of a mixture is >= 0
    ls = res["label_stats"]
    assert 0.0 <= ls["reacts_to_ego_fraction"] <= 1.0 and 0.0 <= ls["affects_ego_fraction"] <= 1.0
    assert ls["rate_scenes_per_min"] > 0
    assert set(ls["ceiling_auroc"]) == {"reacts_to_ego", "affects_ego", "either"}
    assert ls["ceiling"]["second_reseeded"] and ls["ceiling"]["ceiling_auroc"] == ls["ceiling_auroc"]
    assert res["model_version"]
    page = out.with_suffix(".md").read_text()
    assert "| mi | reacts_to_ego |" in page and "| mi_mixture | reacts_to_ego |" in page
    assert "reference: the query mixture" in page
    assert "Ceiling of the labels" in page and "perfect on \"either\"" in page
    assert (tmp_path / "bench_roc.png").stat().st_size > 1000
    assert (tmp_path / "bench_endpoint_shift.png").stat().st_size > 1000


def test_agent_plan_accuracy(cf_folder_agent_plans: Path, cf_folder: Path, tmp_path: Path) -> None:
    from cbp_prio.causal import bench_cli
    from cbp_prio.causal.bench import agent_plan_accuracy, has_agent_plans
    from cbp_prio.causal.labels import LabelThresholds
    from cbp_prio.runtime import Predictor

    pred = Predictor.load(TINY_MODEL)
    assert has_agent_plans(cf_folder_agent_plans) and not has_agent_plans(cf_folder)
    assert not has_agent_plans(tmp_path)  # not a data folder at all
    res = agent_plan_accuracy(cf_folder_agent_plans, pred, progress=False)
    assert res["scenes"] == 4 and res["pairs"] > 0
    assert set(res["wade6"]) == {"marginal", "conditional_intervened", "conditional_factual"}
    assert all(np.isfinite(v) and v > 0 for v in res["wade6"].values())
    assert set(res["by_kind"]) <= {"agent_brake", "agent_accelerate", "agent_lane_change"}
    assert sum(b["pairs"] for b in res["by_kind"].values()) == res["pairs"]
    # a higher threshold keeps only the branches that moved the ego further
    strict = agent_plan_accuracy(cf_folder_agent_plans, pred, LabelThresholds(affects_m=50.0), progress=False)
    assert strict["pairs"] < res["pairs"]
    with pytest.raises(ValueError, match="without --agent-plans"):
        agent_plan_accuracy(cf_folder, pred, progress=False)
    parser = argparse.ArgumentParser()
    bench_cli.add_arguments(parser)
    out = tmp_path / "b.json"
    base = ["--data", str(cf_folder), "--model", str(TINY_MODEL), "--json", str(out), "--no-progress", "--no-figures"]
    with pytest.raises(SystemExit, match="made with --agent-plans"):
        bench_cli.run(parser.parse_args([*base, "--agent-plan-data", str(cf_folder)]))
    assert bench_cli.run(parser.parse_args([*base, "--agent-plan-data", str(cf_folder_agent_plans)])) == 0
    summary = json.loads(out.read_text())
    assert summary["interventional_agent_plans"]["pairs"] == res["pairs"]
    assert "The ego given an agent's plan" in out.with_suffix(".md").read_text()
