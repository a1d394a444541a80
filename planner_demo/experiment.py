"""``python -m planner_demo.experiment``: prediction strategies x budgets in closed loop.

Runs every (strategy, budget) of the grid on the same fixed episodes (episode i: scenario
``scenarios[i % len(scenarios)]``, seed ``seed + i``) and writes into ``--out``:

- ``runs/<strategy>-<budget>.jsonl``: one line per finished episode with the provider's model version
  (the run resumes from these; lines of another model version are not reused);
- ``planner_experiment.json`` and ``planner_experiment.md``: the summary table;
- ``planner_experiment.png``: collision rate and route completion against the budget.

Duplicates are skipped: with budget "all" every model strategy predicts everyone, so only ``all``
(and ``cv``) run at that budget, and ``all`` runs only there. Strategies whose model is not
available are reported as such and skipped.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Final

from planner_demo.cli import DEFAULT_WORKDIR, DEMO_SCENARIOS, parse_budget
from planner_demo.closed_loop import EpisodeMetrics, EpisodeResult
from planner_demo.config import LoopConfig

DEFAULT_STRATEGIES: Final = ("mi", "distance", "all", "cv")
DEFAULT_BUDGETS: Final = ("1", "2", "4", "8", "all")


def grid(strategies: Sequence[str], budgets: Sequence[int | None]) -> list[tuple[str, int | None]]:
    """The (strategy, budget) runs without duplicates.

    Args:
        strategies: strategy names.
        budgets: budgets (None = all).

    Returns:
        The runs, in order.
    """
    out: list[tuple[str, int | None]] = []
    for s in strategies:
        for b in budgets:
            if s == "all" and b is not None:
                continue
            if s in ("mi", "distance") and b is None and "all" in strategies:
                continue
            out.append((s, b))
    return out


def _label(strategy: str, budget: int | None) -> str:
    return f"{strategy}-{'all' if budget is None else budget}"


def _load(path: Path, version: str | None) -> dict[int, dict[str, Any]]:
    """Stored episodes of a run; those made with another model version (when known) are ignored."""
    done: dict[int, dict[str, Any]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                if version is None or rec.get("provider_version") == version:
                    done[int(rec["episode"])] = rec
    return done


def _result_from(rec: dict[str, Any]) -> EpisodeResult:
    m = dict(rec["metrics"])
    for key in ("first_collision_s", "min_distance_m", "min_ttc_s", "cycle_ms_p50", "cycle_ms_p99"):
        if m.get(key) is None:
            m[key] = float("inf") if key in ("min_distance_m", "min_ttc_s") else float("nan")
    return EpisodeResult(metrics=EpisodeMetrics(**m), cycle_times_ms=tuple(rec.get("cycle_times_ms", ())))


def save_plot(summaries: dict[str, dict[str, Any]], runs: list[tuple[str, int | None]], path: Path) -> Path:
    """Collision rate and route completion against the budget, one line per strategy.

    Args:
        summaries: summary per run label.
        runs: the grid.
        path: destination ``.png``.

    Returns:
        The path written.
    """
    import os
    import tempfile

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    budgets = sorted({b for _, b in runs}, key=lambda b: 1e9 if b is None else b)
    xs = {b: i for i, b in enumerate(budgets)}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for key, ax, title in (("collision_rate", axes[0], "collision rate"),
                           ("route_completion_mean", axes[1], "route completion (mean)"),
                           ("min_distance_m_mean", axes[2], "min gap to any agent [m] (mean)")):
        for strategy in dict.fromkeys(s for s, _ in runs):
            pts = [(xs[b], summaries[_label(s, b)].get(key)) for s, b in runs
                   if s == strategy and summaries.get(_label(s, b), {}).get("episodes")]
            pts = [(x, y) for x, y in pts if y is not None]
            if strategy == "all" and pts:  # everyone predicted: a reference level for every budget
                ax.axhline(pts[0][1], color="k", ls="--", lw=1.2, label="all (every agent predicted)")
            elif pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=strategy)
        ax.set_xticks(range(len(budgets)), ["all" if b is None else str(b) for b in budgets])
        ax.set_xlabel("budget (predicted agents)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(bottom=0.0)
    axes[0].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        Path(tmp).unlink(missing_ok=True)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """Run the experiment.

    Args:
        argv: arguments without the program name.

    Returns:
        Exit code.
    """
    p = argparse.ArgumentParser(prog="python -m planner_demo.experiment", description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--out", type=Path, default=Path("reports/planner"))
    p.add_argument("--strategies", default=",".join(DEFAULT_STRATEGIES))
    p.add_argument("--budgets", default=",".join(DEFAULT_BUDGETS))
    p.add_argument("--scenarios", default=",".join(DEMO_SCENARIOS))
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--duration-s", type=float, default=20.0)
    p.add_argument("--workdir", type=Path, default=DEFAULT_WORKDIR)
    args = p.parse_args(argv)

    from tqdm import tqdm

    from planner_demo.closed_loop import run_episode
    from planner_demo.io import format_table, summarize, write_json_atomic
    from planner_demo.predictions import ProviderUnavailableError, make_provider

    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    budgets = [parse_budget(b.strip()) for b in args.budgets.split(",") if b.strip()]
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    runs = grid(strategies, budgets)
    episodes = [(i, scenarios[i % len(scenarios)], args.seed + i) for i in range(args.episodes)]
    loop_cfg = replace(LoopConfig(), duration_s=args.duration_s)
    runs_dir = args.out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    summaries: dict[str, dict[str, Any]] = {}
    unavailable: dict[str, str] = {}
    errors: list[str] = []
    providers: dict[str, Any] = {}
    total = len(runs) * len(episodes)
    with tqdm(total=total, desc="episodes", unit="ep") as bar:
        for strategy, budget in runs:
            label = _label(strategy, budget)
            path = runs_dir / f"{label}.jsonl"
            if strategy not in providers and strategy not in unavailable:
                try:
                    providers[strategy] = make_provider(strategy)
                except ProviderUnavailableError as exc:
                    unavailable[strategy] = str(exc)
            version = str(getattr(providers[strategy], "version", strategy)) if strategy in providers else None
            done = _load(path, version)
            results: list[EpisodeResult] = []
            for i, scenario, seed in episodes:
                if i in done:
                    results.append(_result_from(done[i]))
                    bar.update(1)
                    continue
                if strategy in unavailable:  # keep what earlier runs stored, run nothing new
                    bar.update(1)
                    continue
                bar.set_postfix_str(f"{label} {scenario}/{seed}")
                try:
                    res = run_episode(scenario, seed, strategy, budget, args.workdir, loop_cfg,
                                      provider=providers[strategy])
                except Exception as exc:  # noqa: BLE001 - one broken episode must not end the run
                    errors.append(f"{label} {scenario}/{seed}: {type(exc).__name__}: {exc}")
                    print(f"episode failed: {errors[-1]}", file=sys.stderr)
                    bar.update(1)
                    continue
                rec = {"episode": i, "provider_version": version, "metrics": res.metrics.to_json(),
                       "cycle_times_ms": list(res.cycle_times_ms)}
                with path.open("a") as fh:
                    fh.write(json.dumps(rec) + "\n")
                results.append(res)
                bar.update(1)
            summaries[label] = summarize(results)
            if strategy in unavailable:
                summaries[label]["unavailable"] = unavailable[strategy]
    table = format_table([(label, summaries[label]) for label in (_label(s, b) for s, b in runs)])
    header = (f"# Planner experiment\n\n{args.episodes} episodes per run ({', '.join(scenarios)}; seeds "
              f"{args.seed}..{args.seed + args.episodes - 1}; {args.duration_s:.0f} s each).\n\n")
    notes = "".join(f"\n- `{s}` unavailable: {msg}" for s, msg in unavailable.items())
    notes += "".join(f"\n- failed episode: {e}" for e in errors)
    args.out.mkdir(parents=True, exist_ok=True)
    md = args.out / "planner_experiment.md"
    tmp = md.with_suffix(".md.tmp")
    tmp.write_text(header + table + "\n" + (("\n" + notes.strip() + "\n") if notes else ""))
    tmp.replace(md)
    write_json_atomic(args.out / "planner_experiment.json", {
        "episodes": args.episodes, "scenarios": scenarios, "seed": args.seed, "duration_s": args.duration_s,
        "runs": {label: summaries[label] for label in summaries}, "unavailable": unavailable,
        "failed_episodes": errors,
    })
    save_plot(summaries, runs, args.out / "planner_experiment.png")
    print(table)
    if unavailable:
        print("\n".join(f"unavailable: {s}: {m}" for s, m in unavailable.items()), file=sys.stderr)
    print(f"written: {md}, {args.out / 'planner_experiment.json'}, {args.out / 'planner_experiment.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
