"""Learning curves of training runs from their ``metrics.jsonl``: ``python -m cbp_prio.model.curves``.

Five panels over scene-samples seen (steps x batch size x processes): train and validation NLL;
validation minADE^6 with the controls' marginal / conditional wADE^6 and constant velocity; the
controls' conditional gain and wrong-query gain (relative wADE^6 reductions); the brake test's
median predicted follower shift; the interventional endpoint-shift ratio and plan-conditional gain.
Several runs can be overlaid (``--run A --run B``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from cbp_prio.io_utils import read_jsonl


def read_metrics(run: str | Path) -> list[dict[str, Any]]:
    """Rows of a run's ``metrics.jsonl`` (`cbp_prio.io_utils.read_jsonl`: a torn last line is dropped).

    Args:
        run: run folder.

    Returns:
        One dict per logged step.

    Raises:
        FileNotFoundError: the run has no ``metrics.jsonl``.
    """
    path = Path(run) / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no metrics log")
    return read_jsonl(path)


def _samples_per_step(run: Path) -> int:
    """Scene-samples per step where a log predates its ``samples`` key (one process assumed)."""
    cfg = json.loads((run / "config.json").read_text())
    return int(cfg["train"]["batch_size"])


def _thousands(x: float, _pos: int) -> str:
    """Tick label in thousands (``120k``): full sample counts overlap on a narrow panel."""
    return f"{x / 1000:g}k" if x else "0"


def plot(runs: list[Path], out: Path, labels: list[str] | None = None) -> Path:
    """Draw the four panels for the runs into ``out`` (PNG).

    Args:
        runs: run folders.
        out: image path.
        labels: legend names (default: folder names).

    Returns:
        ``out``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    from cbp_prio.io_utils import atomic_path

    fig, axes = plt.subplots(1, 5, figsize=(22, 4))
    for i, run in enumerate(runs):
        name = labels[i] if labels else run.name
        rows = read_metrics(run)
        per = _samples_per_step(run)

        def series(key: str, rows: list[dict[str, Any]] = rows, per: int = per) -> tuple[list[float], list[float]]:
            pts = [(r.get("samples", r["step"] * per), r[key]) for r in rows if key in r and r[key] == r[key]]
            return [p[0] for p in pts], [p[1] for p in pts]

        axes[0].plot(*series("nll"), label=f"{name} train", alpha=0.6)
        axes[0].plot(*series("val_nll"), "o-", label=f"{name} val")
        axes[1].plot(*series("val_minade"), "o-", label=f"{name} val minADE6")
        axes[1].plot(*series("ctrl_marginal_wade6"), "s--", label=f"{name} ctrl marginal wADE6")
        axes[1].plot(*series("ctrl_conditional_wade6"), "^--", label=f"{name} ctrl conditional wADE6")
        axes[1].plot(*series("ctrl_cv_ade"), ":", label="constant velocity ADE" if i == 0 else None, color="k")
        axes[2].plot(*series("ctrl_conditional_gain"), "o-", label=f"{name} conditional gain")
        axes[2].plot(*series("ctrl_wrong_query_gain"), "x--", label=f"{name} wrong-query gain")
        axes[2].plot(*series("ctrl_lf_cross_gain"), "^-", label=f"{name} gain on leader/follower+crossing")
        axes[3].plot(*series("ctrl_brake_shift_m"), "o-", label=f"{name} predicted")
        axes[3].plot(*series("ctrl_brake_required_m"), ":", label=f"{name} required (kinematic)")
        axes[4].plot(*series("ctrl_cf_shift_ratio"), "o-", label=f"{name} endpoint shift ratio")
        axes[4].plot(*series("ctrl_cf_plan_gain"), "x--", label=f"{name} plan-conditional gain")
    titles = (
        "NLL",
        "ADE [m]",
        "wADE6 reduction vs marginal",
        "brake test: follower shift [m]",
        "interventional (SUMO branches)",
    )
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title)
        ax.set_xlabel("scene-samples")
        ax.xaxis.set_major_formatter(FuncFormatter(_thousands))
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
    axes[2].axhline(0.0, color="k", lw=0.5)
    axes[0].set_yscale("symlog")
    axes[4].axhline(1.0, color="k", lw=0.5)
    axes[4].axhline(0.0, color="k", lw=0.5)
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return out


def main() -> None:
    """Command line: ``--run DIR [--run DIR ...] [--label NAME ...] --out PNG``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", required=True)
    p.add_argument("--label", action="append", default=None)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    print(plot([Path(r) for r in args.run], Path(args.out), args.label))


if __name__ == "__main__":
    main()
