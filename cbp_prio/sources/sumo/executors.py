"""Where the work units of a generation run execute: local processes or Ray tasks.

Both executors run the same module-level function on the same jobs, so they write the same bytes:

- ``local``: a pool of ``spawn``-ed processes (``workers`` of them). One libsumo simulation per
  process at a time, and the pool workers are single-threaded, so a unit may ``os.fork`` its
  simulation (the counterfactual branches do). ``workers <= 1`` without ``isolate`` runs in this
  process.
- ``ray``: one Ray task per unit (``ray.init(address=...)`` for a cluster, else a local instance
  with ``num_cpus=workers``; every task asks for one CPU). A Ray worker process is multi-threaded
  and reused between tasks, which is unsafe for forking and for libsumo's one-simulation-per-process
  rule, so each task runs its unit in a fresh Python subprocess (`run_in_subprocess`). Workers write
  their shards to the output folder themselves: on a cluster it must be on a shared file system.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Final, TypeVar

EXECUTORS: Final = ("local", "ray")

J = TypeVar("J")
R = TypeVar("R")


def run_in_subprocess(fn: Callable[[J], R], job: J) -> R:
    """Run ``fn(job)`` in a fresh Python interpreter and return its result.

    Args:
        fn: a module-level function (pickled by reference).
        job: its picklable argument.

    Returns:
        ``fn(job)``.

    Raises:
        RuntimeError: the subprocess failed (its exit code and error output in the message).
    """
    with tempfile.TemporaryDirectory(prefix="cbp-unit-") as tmp:
        job_file, result_file = Path(tmp) / "job.pkl", Path(tmp) / "result.pkl"
        job_file.write_bytes(pickle.dumps((fn, job)))
        proc = subprocess.run(
            [sys.executable, "-m", "cbp_prio.sources.sumo.executors", str(job_file), str(result_file)],
            capture_output=True, text=True, check=False,
        )
        if proc.returncode != 0 or not result_file.exists():
            raise RuntimeError(f"unit subprocess failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
        result: R = pickle.loads(result_file.read_bytes())
        return result


def _ray_task(fn: Callable[[J], R], job: J) -> R:
    return run_in_subprocess(fn, job)


def map_units(
    fn: Callable[[J], R],
    jobs: Sequence[J],
    workers: int,
    executor: str = "local",
    isolate: bool = False,
    ray_address: str | None = None,
) -> Iterator[R]:
    """Run ``fn`` on every job, yielding results as they finish (any order).

    Args:
        fn: module-level function of one job.
        jobs: the jobs.
        workers: parallel processes (local) or CPUs of a local Ray instance.
        executor: ``"local"`` or ``"ray"``.
        isolate: run every job outside this process even when ``workers <= 1`` (needed by
            functions that fork).
        ray_address: address of a running Ray cluster; None starts (and stops) a local instance.

    Yields:
        ``fn(job)`` per job.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if not jobs:
        return
    if executor == "ray":
        yield from _map_ray(fn, jobs, workers, ray_address)
    elif workers <= 1 and not isolate:
        yield from map(fn, jobs)
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(workers, len(jobs)), maxtasksperchild=20) as pool:
            yield from pool.imap_unordered(fn, jobs)


def _map_ray(fn: Callable[[J], R], jobs: Sequence[J], workers: int, address: str | None) -> Iterator[R]:
    try:
        import ray
    except ImportError as e:
        raise RuntimeError("--executor ray needs the 'ray' package: pip install 'cbp-prio[ray]'") from e
    started = not ray.is_initialized()
    if started:
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    try:
        task: Any = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        pending = [task.remote(fn, job) for job in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
    finally:
        if started:
            ray.shutdown()


def _subprocess_main(argv: list[str]) -> int:
    job_file, result_file = Path(argv[0]), Path(argv[1])
    fn, job = pickle.loads(job_file.read_bytes())
    result = fn(job)
    tmp = result_file.with_name(result_file.name + ".part")
    tmp.write_bytes(pickle.dumps(result))
    os.replace(tmp, result_file)
    return 0


if __name__ == "__main__":
    raise SystemExit(_subprocess_main(sys.argv[1:]))
