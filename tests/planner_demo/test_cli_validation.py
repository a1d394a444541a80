"""Planner input validation: the command lines refuse a bad ``--duration-s``, ``--episodes`` or
``--seed`` with a one-line argparse error (exit code 2); `EgoState` refuses absurd speeds and
positions naming the field; the planner re-checks its last-resort plan."""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pytest

from planner_demo import bench, cli, experiment
from planner_demo.lanes import LaneGraph
from planner_demo.planner import PredictivePlanner
from planner_demo.predictions import make_provider
from planner_demo.state import EgoState, PlannerInput, PlannerInputError

Fixture = Callable[..., Any]
"""A fixture factory of conftest.py."""
MAINS: dict[str, Callable[[Sequence[str] | None], int]] = {
    "planner_demo": cli.main, "planner_demo.experiment": experiment.main, "planner_demo.bench": bench.main,
}
BAD_FLAGS = [
    ("--duration-s", "nan", "must be finite"), ("--duration-s", "inf", "must be finite"),
    ("--duration-s", "0", "must be finite"), ("--duration-s", "-5", "must be finite"),
    ("--duration-s", "1e9", "must be finite"), ("--duration-s", "20s", "expected a number"),
    ("--episodes", "0", "must be >= 1"), ("--episodes", "-2", "must be >= 1"), ("--episodes", "1.5", "integer"),
    ("--seed", "-1", rf"must be in \[0, {2**31}\)"), ("--seed", str(2**31), rf"must be in \[0, {2**31}\)"),
    ("--seed", "x", "expected an integer"),
]


@pytest.mark.parametrize("module", sorted(MAINS))
@pytest.mark.parametrize(("flag", "value", "message"), BAD_FLAGS, ids=[f"{f}={v}" for f, v, _ in BAD_FLAGS])
def test_bad_flag_is_a_one_line_error_with_exit_code_2(
    module: str, flag: str, value: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        MAINS[module]([flag, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"python -m {module}: error: argument {flag}: ")
    assert re.search(message, last), last


def test_good_flags_parse() -> None:
    args = cli.build_parser().parse_args(["--duration-s", "0.2", "--episodes", "3", "--seed", str(2**31 - 1)])
    assert (args.duration_s, args.episodes, args.seed) == (0.2, 3, 2**31 - 1)
    args = experiment.build_parser().parse_args(["--duration-s", "3600", "--episodes", "1", "--seed", "0",
                                                 "--workers", "2"])
    assert (args.duration_s, args.episodes, args.seed, args.workers) == (3600.0, 1, 0, 2)
    with pytest.raises(SystemExit):
        experiment.build_parser().parse_args(["--workers", "0"])


def test_module_entry_point_exits_2_on_a_non_finite_duration() -> None:
    proc = subprocess.run([sys.executable, "-m", "planner_demo", "--duration-s", "nan"], capture_output=True,
                          text=True, timeout=60, check=False)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("python -m planner_demo: error: argument --duration-s")


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [("speed_mps", 1e308, "must be <= 100 m/s"), ("speed_mps", 100.5, "must be <= 100 m/s"),
     ("x_m", 1e300, "must be within"), ("y_m", -2e7, "must be within")],
    ids=["speed-1e308", "speed-100.5", "x-1e300", "y--2e7"],
)
def test_absurd_ego_state_names_the_field(field: str, value: float, message: str) -> None:
    kw = {"x_m": 0.0, "y_m": 0.0, "heading_rad": 0.0, "speed_mps": 5.0, field: value}
    with pytest.raises(PlannerInputError, match=f"EgoState.{field}: {message}"):
        EgoState(**kw)
    assert isinstance(EgoState(1e7, -1e7, 0.0, 100.0), EgoState)


def _unchecked_ego(**values: float) -> EgoState:
    """An `EgoState` built without its checks (as a deserialiser or a subclass could)."""
    ego = object.__new__(EgoState)
    for name, value in {"accel_mps2": 0.0, "curvature_1pm": 0.0, "time_s": 0.0, **values}.items():
        object.__setattr__(ego, name, value)
    return ego


def test_planner_rechecks_its_last_resort_plan(
    highway_graph: LaneGraph, make_scene: Fixture, ego_on_m0: Fixture
) -> None:
    ego = ego_on_m0(60.0, 15.0)
    scene = make_scene(ego, [(ego.x_m + 30.0, ego.y_m, ego.heading_rad, 10.0)])
    fast = _unchecked_ego(x_m=ego.x_m, y_m=ego.y_m, heading_rad=ego.heading_rad, speed_mps=1e308)
    planner = PredictivePlanner(highway_graph, make_provider("cv"))
    with np.errstate(all="ignore"):
        out = planner.compute_planner_trajectory(PlannerInput(fast, scene, ("m0", "m1", "m2", "m3"), budget=1))
    assert out.trajectory.is_finite()
    np.testing.assert_allclose(out.trajectory.xy, np.tile(ego.xy, (out.trajectory.xy.shape[0], 1)))
    assert np.all(out.trajectory.speed_mps == 0.0)
    assert out.fallback in ("comfort_brake", "hard_brake")
    assert out.fallback_reason.endswith("non_finite_fallback")
    assert planner.counters["non_finite_fallbacks"] == 1
