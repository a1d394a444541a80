"""Other processes for the crash and lock tests: a run killed at a seeded random point, a lock holder."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cbp_prio.io_utils import LOCK_NAME

REPO_ROOT = Path(__file__).resolve().parents[2]


def kill_at_random_point(code: str, args: list[str], folder: Path, seconds: float, seed: int, log: Path) -> None:
    """Run ``python -c code *args`` and SIGKILL its process group at a seeded random point of its work.

    The point is drawn uniformly from the first 80 % of ``seconds`` (how long the uninterrupted run
    took), counted from when the run holds ``folder``'s lock (imports done). The whole group dies,
    the command and the tools it runs, as when a terminal or a scheduler kills a job.

    Args:
        code: the Python program.
        args: its arguments.
        folder: the output folder the run locks.
        seconds: duration of the uninterrupted run [s].
        seed: seed of the kill point.
        log: where the run's stderr goes (shown when it ended before the kill).
    """
    with log.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-c", code, *args], cwd=REPO_ROOT, stderr=err,
                                start_new_session=True)
    deadline = time.monotonic() + 60
    while not (folder / LOCK_NAME).exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(float(np.random.default_rng(seed).uniform(0.0, 0.8 * seconds)))
    assert proc.poll() is None, f"the run ended before the kill: {log.read_text()[-2000:]}"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


_HOLDER = """
import sys
from cbp_prio.io_utils import folder_lock
with folder_lock(sys.argv[1], sys.argv[2]):
    print("held", flush=True)
    sys.stdin.readline()
"""


@contextlib.contextmanager
def held_lock(folder: Path, command: str) -> Iterator[int]:
    """Another process holding ``folder``'s lock for the duration of the block.

    Args:
        folder: the folder.
        command: the command the lock names.

    Yields:
        The holder's pid.
    """
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(folder), command], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, cwd=REPO_ROOT)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        yield holder.pid
    finally:
        assert holder.stdin is not None
        holder.stdin.close()  # the holder's readline returns: it releases the lock and exits
        holder.wait(timeout=30)
