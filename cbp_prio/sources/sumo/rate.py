"""Measure the generator's rate: ``python -m cbp_prio.sources.sumo.rate --scenes 5000 --workers 2``.

Generates into a temporary folder (fresh networks, so network building and randomTrips count) and
prints scenes per minute (wall clock, and per CPU time of this process and its children, i.e. what
``--workers`` free cores would give on a machine shared with other jobs) and mean agents per scene.
A command, not a test.
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path


def _cpu_s() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(argv: list[str] | None = None) -> int:
    """Run the measurement.

    Args:
        argv: command-line arguments (``--scenes``, ``--workers``, ``--seed``).

    Returns:
        Exit code.
    """
    from cbp_prio.sources.sumo.cli import format_summary
    from cbp_prio.sources.sumo.generate import GenerateConfig, generate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=5000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=999, help="run seed (data is thrown away)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="cbp-rate-") as tmp:
        t0 = time.perf_counter()
        cpu0 = _cpu_s()
        index = generate(Path(tmp), GenerateConfig(scenes=args.scenes, seed=args.seed), workers=args.workers)
        seconds = time.perf_counter() - t0
        cpu = _cpu_s() - cpu0
    summary = index["summary"]
    print(format_summary(summary))
    print(
        f"rate: {summary['num_scenes'] / seconds * 60:.0f} scenes/min "
        f"({summary['num_scenes']} scenes in {seconds:.1f} s, {args.workers} workers), "
        f"mean agents/scene {summary['mean_agents_per_scene']:.1f}"
    )
    print(
        f"cpu: {cpu:.1f} s in total, {cpu / summary['num_scenes'] * 1000:.1f} ms/scene; with {args.workers} "
        f"free cores: {summary['num_scenes'] / cpu * 60 * args.workers:.0f} scenes/min "
        f"(load average now {os.getloadavg()[0]:.1f})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
