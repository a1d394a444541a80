"""Shared fixtures: a small synthetic scene as keyword arrays, and the Argoverse 2 sample scenario.

The AV2 fixture is read from ``../shared/fixtures/av2/`` beside the repository (never copied into
it); tests that need it are skipped with a message when it is absent.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbp_prio.scene import Scene

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_FIXTURES = REPO_ROOT.parent / "shared" / "fixtures"
AV2_SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
AV2_SCENARIO_DIR = SHARED_FIXTURES / "av2" / AV2_SCENARIO_ID
TEST_DATA = REPO_ROOT / "tests" / "data"
TINY_MODEL_DIR = TEST_DATA / "tiny_model"
"""The committed tiny random model (graphs + manifest; `python -m export.tiny_model` rewrites it)."""
GOLDEN_DIR = TEST_DATA / "golden"
"""Golden scenes and outputs of the tiny model (`export.tiny_model`)."""


def pytest_configure(config: pytest.Config) -> None:
    """With ``CBP_PRIO_RUNTIME_ONLY=1`` (``make test-runtime``), refuse to run unless torch is absent and
    ``cbp_prio`` is the installed package (not the source tree)."""
    if os.environ.get("CBP_PRIO_RUNTIME_ONLY") != "1":
        return
    import importlib.util

    import cbp_prio

    if importlib.util.find_spec("torch") is not None:
        raise pytest.UsageError("CBP_PRIO_RUNTIME_ONLY=1 but torch is importable: this job must run without torch")
    if "site-packages" not in Path(cbp_prio.__file__).parts:
        raise pytest.UsageError(f"CBP_PRIO_RUNTIME_ONLY=1 but cbp_prio comes from {cbp_prio.__file__}, not an install")


EXPORTED_MODEL_USERS = ("tests/export/", "tests/bench/test_bench_select.py")
"""Test files that take the tiny model exported in this run (`export.testing.cached_tiny_models`)."""


def _uses_exported_model(item: pytest.Item) -> bool:
    path = Path(str(item.path)).resolve()
    return path.is_relative_to(REPO_ROOT) and path.relative_to(REPO_ROOT).as_posix().startswith(EXPORTED_MODEL_USERS)


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    """Run the tests that need this run's tiny export last, and start that export in the background.

    The export (`python -m export.testing`, tens of CPU seconds) then overlaps the rest of the suite
    instead of stalling a worker; the tests wait for it through the cache's file lock. Started by one
    process only: the plain run, or xdist's first worker.
    """
    items.sort(key=_uses_exported_model)  # stable: the order within each part is kept
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker not in (None, "gw0") or not any(_uses_exported_model(item) for item in items):
        return
    import importlib.util
    import sys

    if importlib.util.find_spec("torch") is None or not (REPO_ROOT / "export" / "testing.py").is_file():
        return
    config.stash[_WARMUP] = subprocess.Popen(
        [sys.executable, "-m", "export.testing"], cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )


_WARMUP = pytest.StashKey[subprocess.Popen[bytes]]()


def pytest_unconfigure(config: pytest.Config) -> None:
    """Stop the background export if the run ends before a test waited for it."""
    warmup = config.stash.get(_WARMUP, None)
    if warmup is not None and warmup.poll() is None:
        warmup.terminate()
        warmup.wait()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Fail the run when a test changed a shared tiny model of `export.testing` (they are read-only)."""
    import sys

    testing = sys.modules.get("export.testing")
    if testing is None:
        return
    try:
        testing.verify_handed_out()
    except RuntimeError as exc:
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None:
            reporter.write_line(f"ERROR: {exc}", red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def make_scene_kwargs() -> dict[str, Any]:
    """Keyword arrays of a small valid scene with every optional field.

    A=3 agents (ego at index 1), H=6, F=4, L=2 lanes of P=5 points, dt 0.2 s. Agent 2 is missing
    at the first history step and its entries there are NaN (allowed where invalid).
    """
    A, H, F, L, P = 3, 6, 4, 2, 5
    t = np.arange(H) * 0.2
    history_xy = np.zeros((A, H, 2))
    history_xy[0] = np.stack([10.0 + 5.0 * t, np.full(H, 3.0)], axis=-1)
    history_xy[1] = np.stack([8.0 * t, np.zeros(H)], axis=-1)
    history_xy[2] = np.stack([np.full(H, -4.0), 20.0 - 1.0 * t], axis=-1)
    history_heading = np.zeros((A, H))
    history_heading[2] = -np.pi / 2
    history_velocity = np.zeros((A, H, 2))
    history_velocity[0, :, 0] = 5.0
    history_velocity[1, :, 0] = 8.0
    history_velocity[2, :, 1] = -1.0
    history_valid = np.ones((A, H), dtype=bool)
    history_valid[2, 0] = False
    history_xy[2, 0] = np.nan
    history_heading[2, 0] = np.nan
    history_velocity[2, 0] = np.nan
    tf = 1.0 + np.arange(1, F + 1) * 0.2
    future_xy = np.stack(
        [
            np.stack([10.0 + 5.0 * tf, np.full(F, 3.0)], axis=-1),
            np.stack([8.0 * tf, np.zeros(F)], axis=-1),
            np.stack([np.full(F, -4.0), 20.0 - 1.0 * tf], axis=-1),
        ]
    )
    future_valid = np.ones((A, F), dtype=bool)
    future_valid[0, -1] = False
    future_xy[0, -1] = np.nan
    lane_x = np.linspace(-20.0, 40.0, P)
    lane_xy = np.stack(
        [
            np.stack([lane_x, np.zeros(P)], axis=-1),
            np.stack([np.full(P, -4.0), np.linspace(40.0, -20.0, P)], axis=-1),
        ]
    )
    lane_valid = np.ones((L, P), dtype=bool)
    return {
        "ids": np.array([101, 7, 55], dtype=np.int64),
        "types": np.array([1, 1, 2], dtype=np.int64),
        "history_xy": history_xy,
        "history_heading": history_heading,
        "history_velocity": history_velocity,
        "history_valid": history_valid,
        "size_lw": np.array([[4.5, 2.0], [4.8, 2.1], [0.5, 0.5]]),
        "ego_index": 1,
        "lane_xy": lane_xy,
        "lane_valid": lane_valid,
        "dt_s": 0.2,
        "future_xy": future_xy,
        "future_valid": future_valid,
        "lane_tl_state": np.array([1, 3], dtype=np.int64),
        "lane_is_intersection": np.array([False, True]),
        "id_names": np.array(["car_a", "ego", "ped"]),
    }


@pytest.fixture
def scene_kwargs() -> dict[str, Any]:
    """A fresh dict of keyword arrays of a valid scene (see `make_scene_kwargs`)."""
    return make_scene_kwargs()


@pytest.fixture(scope="session")
def scene_kwargs_factory() -> Callable[[], dict[str, Any]]:
    """`make_scene_kwargs` itself (session scope, so hypothesis tests can use it)."""
    return make_scene_kwargs


@pytest.fixture
def small_scene() -> Scene:
    """The valid scene of `make_scene_kwargs`."""
    return Scene(**make_scene_kwargs())


@pytest.fixture
def scene_factory() -> Callable[..., Scene]:
    """``scene_factory(**overrides)``: the scene of `make_scene_kwargs` with fields replaced."""

    def build(**overrides: Any) -> Scene:
        kwargs = make_scene_kwargs()
        kwargs.update(overrides)
        return Scene(**kwargs)

    return build


@pytest.fixture(scope="session")
def tiny_model_dir() -> Path:
    """The committed tiny model's folder (torch-free: no export at test time)."""
    return TINY_MODEL_DIR


@pytest.fixture(scope="session")
def av2_scenario_dir() -> Path:
    """Folder of the Argoverse 2 sample scenario; skips the test when the fixture is absent."""
    if not (AV2_SCENARIO_DIR / f"scenario_{AV2_SCENARIO_ID}.parquet").is_file():
        pytest.skip(f"AV2 fixture not found at {AV2_SCENARIO_DIR} (expected ../shared beside the repo)")
    pytest.importorskip("pyarrow", reason="the AV2 loader needs pyarrow (extra 'av2')")
    return AV2_SCENARIO_DIR


@pytest.fixture(scope="session")
def av2_scene(av2_scenario_dir: Path) -> Scene:
    """The Argoverse 2 sample scenario loaded at 5 Hz (loaded once per session)."""
    from cbp_prio.sources.av2 import load_scenario

    return load_scenario(av2_scenario_dir)
