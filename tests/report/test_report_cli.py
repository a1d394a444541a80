"""``cbp-prio report`` and ``cbp-prio mine`` end to end on the tiny model and a tiny two-shard folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.cli import main as cli_main
from cbp_prio.report.page import evaluate_targets
from cbp_prio.report.pairs import PairTable

FAKE_TABLE1 = {
    key: {
        "conditional": {
            "wade6": w,
            "wade6_se": 0.01,
            "minade6": 1.0,
            "minade6_se": 0.01,
            "minfde6": 2.0,
            "miss_rate": 0.3,
            "pairs": 10,
        },
        "constant_velocity": {
            "wade6": 5.0,
            "wade6_se": 0.1,
            "minade6": 5.0,
            "minade6_se": 0.1,
            "minfde6": 9.0,
            "miss_rate": 0.9,
            "pairs": 10,
        },
    }
    for key, w in (("none", 3.0), ("early", 2.5), ("late", 2.9))
}


def test_report_writes_page_figures_and_json(
    report_models: Path, report_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    table1 = tmp_path / "table1.json"
    table1.write_text(json.dumps(FAKE_TABLE1))
    out = tmp_path / "paper"
    code = cli_main(
        [
            "report",
            "--data",
            str(report_data),
            "--model",
            str(report_models),
            "--out",
            str(out),
            "--max-scenes",
            "4",
            "--table1",
            str(table1),
            "--examples",
            "1",
            "--no-progress",
        ]
    )
    assert code == 0
    for name in (
        "README.md",
        "results.json",
        "pairs.csv.gz",
        "mi_histogram.png",
        "delta_wade_bands.png",
        "pruning.png",
        "example_1.png",
        "example_2.png",
        "selection_example.png",
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    results = json.loads((out / "results.json").read_text())  # strict JSON (no NaN)
    assert results["data"]["scenes_used"] == 4 and results["pairs"]["count"] > 0
    assert results["pruning"]["scenes"] == 4 and len(results["pruning"]["context"]["mi"]["mean"]) == 8
    assert len(results["bands"]["mi"]["bands"]) == 4
    assert -1.0 <= results["spearman"]["mi_delta_wade"] <= 1.0
    # the cross-check compares the same MI (marginal-head reference, sampled) from the report and from select
    assert results["spearman"]["ego_query_mi_vs_select"] > 0.9, results["spearman"]
    assert results["table1"]["early"]["conditional"]["wade6"] == 2.5
    names = [t["name"] for t in results["targets"]]
    assert len(names) == 4 and results["targets"][0]["met"] is True  # 2.5 vs 3.0: 16.7% lower
    page = (out / "README.md").read_text()
    assert "--max-scenes" in page and "| Early fusion | 2.500" in page and "16.7%" in page
    for ref in ("mi_histogram.png", "delta_wade_bands.png", "pruning.png", "example_1.png"):
        assert f"({ref})" in page
    assert len(PairTable.read_csv(out / "pairs.csv.gz")) == results["pairs"]["count"]
    assert "[MET]" in capsys.readouterr().out


def test_targets_without_table1_are_not_measured() -> None:
    results = {"pairs": {"conditional_wade6_reduction": 0.05, "count": 3}, "spearman": {"mi_delta_wade": 0.5}}
    t = evaluate_targets(results)
    assert t[0]["met"] is None and "not found" in t[0]["detail"]
    assert t[1]["met"] is True


def test_mine_sorted_by_mi_respects_shards_and_merges(report_models: Path, report_data: Path, tmp_path: Path) -> None:
    common = ["--data", str(report_data), "--model", str(report_models), "--no-progress"]
    part0, part1, merged = tmp_path / "p0", tmp_path / "p1", tmp_path / "merged"
    assert cli_main(["mine", *common, "--out", str(part0), "--shards", "0", "--top", "2"]) == 0
    t0 = PairTable.read_csv(part0 / "pairs.csv")
    assert len(t0) > 0 and set(t0["shard"]) == {"shard-00000.npz"}
    assert np.all(np.diff(t0["mi"]) <= 0)
    header = (part0 / "pairs.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["rank_mi", "rank_delta_wade"]
    assert len(list((part0 / "top_mi").glob("*.png"))) == 2
    assert len(list((part0 / "top_delta_wade").glob("*.png"))) == 2
    info = json.loads((part0 / "mine.json").read_text())
    assert info["shards"] == ["shard-00000.npz"] and info["pairs"] == len(t0)

    # re-running resumes the finished shard instead of rescoring it
    assert cli_main(["mine", *common, "--out", str(part0), "--shards", "0", "--top", "0"]) == 0
    assert json.loads((part0 / "mine.json").read_text())["resumed"] == ["shard-00000.npz"]
    assert not list((part0 / "top_mi").glob("*.png"))  # --top 0: old pictures removed

    assert cli_main(["mine", *common, "--out", str(part1), "--shards", "1", "--top", "1"]) == 0
    assert cli_main(["mine", *common, "--out", str(merged), "--merge", str(part0), str(part1), "--top", "1"]) == 0
    t1 = PairTable.read_csv(part1 / "pairs.csv")
    tm = PairTable.read_csv(merged / "pairs.csv")
    assert len(tm) == len(t0) + len(t1) and set(tm["shard"]) == {"shard-00000.npz", "shard-00001.npz"}
    assert np.all(np.diff(tm["mi"]) <= 0)


def test_mine_rejects_bad_shards(report_models: Path, report_data: Path, tmp_path: Path) -> None:
    args = ["mine", "--data", str(report_data), "--model", str(report_models), "--out", str(tmp_path / "x")]
    assert cli_main([*args, "--shards", "7"]) == 2
    assert cli_main([*args, "--shards", "a"]) == 2
