"""``python -m planner_demo``: closed-loop episodes of the demo planner in SUMO.

Examples::

    python -m planner_demo --scenario merge --episodes 3 --budget 4 --strategy cv --seed 0 \\
        --json out/merge.json --frames out/merge.png
    python -m planner_demo --demo            # one short episode per scenario, summary table, picture
    python -m planner_demo --suite hard --scenario cut_in --seed 0 --episodes 2 --strategy mi --budget 4 \\
        --selector stateful --json out/cut_in.json
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Final

from planner_demo import hard_suite  # noqa: F401 - registers the hard suite in SCENARIOS and SUITES
from planner_demo.config import LoopConfig
from planner_demo.predictions import (
    CHEAP_TIERS,
    DEFAULT_CHEAP_TIER,
    PROVIDERS,
    ProviderUnavailableError,
    make_provider,
)
from planner_demo.scenarios import SCENARIOS, SUITES
from planner_demo.stateful import SELECTORS, provider_name

DEMO_SCENARIOS: Final = SUITES["easy"]
DEMO_DURATION_S: Final = 20.0
EPISODE_DURATION_S: Final = 30.0
DEFAULT_WORKDIR: Final = Path(tempfile.gettempdir()) / "cbp_prio_planner_demo"
MIN_DURATION_S: Final = LoopConfig().sim_step_s * LoopConfig().replan_every_steps
"""Shortest episode: one planner cycle [s]."""
MAX_DURATION_S: Final = 3600.0
"""Longest episode [s] (an hour of simulated traffic; the demo's are 20-30 s)."""
SEED_LIMIT: Final = 2**31
"""Seeds are in ``[0, SEED_LIMIT)``: SUMO's ``--seed`` is a 32-bit signed int, numpy's must be >= 0."""


def parse_budget(text: str) -> int | None:
    """``"all"`` or a non-negative integer.

    Args:
        text: the command-line value.

    Returns:
        None for all, else the integer.

    Raises:
        argparse.ArgumentTypeError: anything else.
    """
    if text.lower() == "all":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"budget must be an integer or 'all', got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError("budget must be >= 0")
    return value


def _parse_int(text: str, low: int, high: int | None = None) -> int:
    """``text`` as an integer in ``[low, high)`` (no upper end when ``high`` is None)."""
    span = f">= {low}" if high is None else f"in [{low}, {high})"
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer {span}, got {text!r}") from None
    if value < low or (high is not None and value >= high):
        raise argparse.ArgumentTypeError(f"must be {span}, got {value}")
    return value


def parse_count(text: str) -> int:
    """A count (episodes, workers): an integer >= 1.

    Args:
        text: the command-line value.

    Returns:
        The integer.

    Raises:
        argparse.ArgumentTypeError: anything else.
    """
    return _parse_int(text, 1)


def parse_seed(text: str) -> int:
    """A seed: an integer in ``[0, SEED_LIMIT)``.

    Args:
        text: the command-line value.

    Returns:
        The integer.

    Raises:
        argparse.ArgumentTypeError: anything else.
    """
    return _parse_int(text, 0, SEED_LIMIT)


def parse_duration_s(text: str) -> float:
    """An episode length [s]: finite, in ``[MIN_DURATION_S, MAX_DURATION_S]``.

    Args:
        text: the command-line value.

    Returns:
        The length [s].

    Raises:
        argparse.ArgumentTypeError: anything else.
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and MIN_DURATION_S <= value <= MAX_DURATION_S):
        raise argparse.ArgumentTypeError(
            f"must be finite, in [{MIN_DURATION_S:g}, {MAX_DURATION_S:g}] s (one planner cycle to an hour), "
            f"got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser.

    Returns:
        The parser.
    """
    p = argparse.ArgumentParser(prog="python -m planner_demo", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", choices=sorted(SCENARIOS), default="merge")
    p.add_argument("--episodes", type=parse_count, default=1)
    p.add_argument("--budget", type=parse_budget, default=8, help="predicted agents at most, or 'all'")
    p.add_argument("--strategy", choices=sorted(PROVIDERS), default="cv")
    p.add_argument("--cheap-tier", choices=CHEAP_TIERS, default=DEFAULT_CHEAP_TIER,
                   help="prediction of the agents outside the budget: the model's marginal or constant velocity")
    p.add_argument("--seed", type=parse_seed, default=0, help="seed of the first episode (then +1 per episode)")
    p.add_argument("--duration-s", type=parse_duration_s, default=None,
                   help=f"simulated seconds per episode (default {EPISODE_DURATION_S:.0f}; "
                   f"{DEMO_DURATION_S:.0f} with --demo)")
    p.add_argument("--json", type=Path, default=None, help="write per-episode and summary figures here")
    p.add_argument("--frames", type=Path, default=None, help="PNG strip of frames of the first episode")
    p.add_argument("--frames-at-event", action="store_true",
                   help="centre the strip on the episode's first near-miss or collision (3 s before to 1 s after)")
    p.add_argument("--workdir", type=Path, default=DEFAULT_WORKDIR, help="networks and demand (cached)")
    p.add_argument("--demo", action="store_true", help="one short episode per scenario, table and picture")
    p.add_argument("--suite", choices=sorted(SUITES), default=None,
                   help="the scenario must belong to this suite; with --demo, one episode per scenario of it")
    p.add_argument("--selector", choices=SELECTORS, default="stateless",
                   help="stateful: the selection strategy through cbp_prio.Selector (hysteresis)")
    p.add_argument("--knobs", type=Path, default=None,
                   help="JSON of hard-suite knob overrides (as planner_demo.experiment --knobs), e.g. to rerun one "
                        "episode of a calibration round")
    return p


def run(args: argparse.Namespace) -> int:
    """Run the episodes the arguments ask for.

    Args:
        args: parsed arguments.

    Returns:
        Exit code.
    """
    from tqdm import tqdm

    from planner_demo.closed_loop import EpisodeResult, run_episode
    from planner_demo.frames import save_frames
    from planner_demo.io import format_table, summarize, write_json_atomic
    from planner_demo.outcomes import outcome_summary

    strategy = provider_name(args.strategy, args.selector)
    if args.suite is not None and not args.demo and args.scenario not in SUITES[args.suite]:
        print(f"error: scenario {args.scenario!r} is not in the {args.suite} suite ({', '.join(SUITES[args.suite])})",
              file=sys.stderr)
        return 2
    try:
        provider = make_provider(strategy, args.cheap_tier)
    except ProviderUnavailableError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.demo:
        demo_scenarios = DEMO_SCENARIOS if args.suite is None else SUITES[args.suite]
        jobs = [(name, args.seed) for name in demo_scenarios]
        duration = DEMO_DURATION_S if args.duration_s is None else args.duration_s
        frames_path = args.frames or (args.workdir / "demo_frames.png")
        frames_scenario = "left_turn" if "left_turn" in demo_scenarios else demo_scenarios[0]
    else:
        jobs = [(args.scenario, args.seed + i) for i in range(args.episodes)]
        duration = EPISODE_DURATION_S if args.duration_s is None else args.duration_s
        frames_path = args.frames
        frames_scenario = args.scenario
    loop_cfg = replace(LoopConfig(), duration_s=duration)
    t0 = time.perf_counter()
    results: list[EpisodeResult] = []
    frame_done = False
    for name, seed in tqdm(jobs, desc="episodes", unit="ep"):
        want_frames = frames_path is not None and not frame_done and name == frames_scenario
        res = run_episode(name, seed, strategy, args.budget, args.workdir, loop_cfg, record=want_frames,
                          provider=provider)
        results.append(res)
        if want_frames and frames_path is not None:
            m = res.metrics
            collision_s = m.first_collision_s if math.isfinite(m.first_collision_s) else None
            event_s = (m.near_miss_s if m.near_miss_s is not None else collision_s) if args.frames_at_event else None
            save_frames(res.frames, frames_path, m, around_s=event_s)
            frame_done = True
    wall = time.perf_counter() - t0
    rows = [(f"{r.metrics.scenario}/{r.metrics.seed}", summarize([r])) for r in results]
    summary = {**summarize(results), **outcome_summary(results)}
    rows.append(("all", summary))
    budget = "all" if args.budget is None else str(args.budget)
    print(f"\nstrategy {strategy}, budget {budget}, {len(results)} episodes of {duration:.0f} s "
          f"in {wall:.1f} s wall time")
    print(format_table(rows))
    if args.json is not None:
        write_json_atomic(args.json, {
            "strategy": strategy, "budget": budget, "cheap_tier": args.cheap_tier, "duration_s": duration,
            "suite": args.suite, "hard_knobs_digest": hard_suite.knobs_digest(),
            "wall_time_s": wall,
            "episodes": [r.metrics.to_json() for r in results], "summary": summary,
        })
        print(f"figures written to {args.json}")
    if frame_done:
        print(f"picture written to {frames_path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m planner_demo``.

    Args:
        argv: arguments without the program name (default ``sys.argv[1:]``).

    Returns:
        Exit code.
    """
    args = build_parser().parse_args(argv)
    knobs = None
    if args.knobs is not None:
        try:
            knobs, _ = hard_suite.read_knobs_file(args.knobs)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    with hard_suite.use_knobs(knobs):
        return run(args)
