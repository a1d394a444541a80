"""Table I formatting shared by `cbp-prio fusion-table` and the report page."""

from __future__ import annotations

from pathlib import Path

import pytest

from cbp_prio.report.page import table1_markdown


def _row(wade: float) -> dict[str, float | int]:
    return {
        "wade6": wade,
        "wade6_se": 0.01,
        "minade6": wade / 2,
        "minade6_se": 0.005,
        "minfde6": wade * 2,
        "miss_rate": 0.5,
        "pairs": 10,
    }


def test_table1_rows_in_paper_order_with_cv_and_missing_variants_left_out() -> None:
    table = {
        "late": {"conditional": _row(3.0), "constant_velocity": _row(6.0)},
        "none": {"conditional": _row(4.0), "constant_velocity": _row(6.0)},
    }
    lines = table1_markdown(table).strip().splitlines()
    assert [ln.split("|")[1].strip() for ln in lines[2:]] == ["Non-conditional", "Late fusion", "Constant velocity"]
    assert "| Late fusion | 3.000 ± 0.0100 | 1.500 ± 0.0050 | 6.000 | 0.500 | – | – | 10 |" in lines


def test_table1_shows_the_controls_and_extra_runs_after_the_variants() -> None:
    table = {
        "shipped recipe": {
            "conditional": _row(2.0),
            "constant_velocity": _row(6.0),
            "conditional_wade6_reduction": 0.05,
            "conditional_shuffled_wade6_reduction": -0.02,
            "by_pair_type": {"leader_follower+crossing": {"pairs": 7, "conditional_wade6_reduction": 0.125}},
        },
        "early": {"conditional": _row(3.0), "constant_velocity": _row(6.0)},
    }
    lines = table1_markdown(table).strip().splitlines()
    assert [ln.split("|")[1].strip() for ln in lines[2:]] == ["Early fusion", "shipped recipe", "Constant velocity"]
    assert (
        "| shipped recipe | 2.000 ± 0.0100 | 1.000 ± 0.0050 | 4.000 | 0.500 | 5.0 % / -2.0 % | 12.5 % (7 pairs) | 10 |"
        in lines
    )


def test_fusion_table_extra_runs_are_checked(tmp_path: Path) -> None:
    """``--extra LABEL=RUN``: a malformed option, a missing checkpoint, a label that would overwrite a
    variant's row or another extra's are refused with the option in the message."""
    from cbp_prio.report.fusion_table_cli import _extra_runs

    run = tmp_path / "v3"
    run.mkdir()
    (run / "model.pt").write_bytes(b"x")
    assert _extra_runs([f"shipped={run}", f"file={run / 'model.pt'}"], {"early"}) == {
        "shipped": run / "model.pt", "file": run / "model.pt"}
    for specs, match in (([f"early={run}"], "already a row"), ([f"a={run}", f"a={run}"], "already a row"),
                         (["shipped"], "expected LABEL=RUN"), ([f"=={run}"], "expected LABEL=RUN"),
                         ([f"x={tmp_path / 'none'}"], "neither a model.pt")):
        with pytest.raises(SystemExit, match=match):
            _extra_runs(specs, {"early"})
