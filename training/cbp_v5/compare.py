"""Print the issue-15 numbers of several `cbp-prio evaluate --json` files side by side (same scenes).

    python training/cbp_v5/compare.py NAME=EVAL.json [NAME=EVAL.json ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def row(d: dict) -> dict[str, float]:
    """The compared numbers of one evaluation JSON."""
    by = d["by_pair_type"]
    inter = d.get("interventional") or {}
    return {
        "marginal wADE6 [m]": d["marginal"]["wade6"],
        "conditional wADE6 [m]": d["conditional"]["wade6"],
        "conditional gain, all pairs": d["conditional_wade6_reduction"],
        "wrong-query gain (control)": d["conditional_shuffled_wade6_reduction"],
        "leader/follower gain": by["leader_follower"]["conditional_wade6_reduction"],
        "crossing gain": by["crossing"]["conditional_wade6_reduction"],
        "other gain": by["other"]["conditional_wade6_reduction"],
        "leader/follower + crossing gain": by["leader_follower+crossing"]["conditional_wade6_reduction"],
        "brake shift median [m]": d["brake_test"]["predicted_shift_m_median"],
        "brake share >= half": d["brake_test"]["share_predicted_ge_half_required"],
        "interventional shift ratio (median)": inter.get("endpoint_shift_ratio", float("nan")),
        "plan-conditional gain (reacting)": inter.get("conditional_plan_reduction", float("nan")),
        "factual-future control gain": 1.0 - inter.get("wade6_conditional_factual", float("nan"))
        / inter.get("wade6_marginal", float("nan")),
    }


def _fmt(key: str, value: float) -> str:
    """Metres and ratios as numbers, gains and shares as percentages."""
    if "[m]" in key or "ratio" in key:
        return f"{value:.3f}"
    return f"{100 * value:.2f} %"


def main(argv: list[str]) -> int:
    """Print a markdown table, one column per NAME=FILE."""
    cols = [(name, row(json.loads(Path(path).read_text()))) for name, path in (a.split("=", 1) for a in argv)]
    print("| | " + " | ".join(n for n, _ in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for key in cols[0][1]:
        print(f"| {key} | " + " | ".join(_fmt(key, c[key]) for _, c in cols) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
