"""Seed-derived traffic demand: heterogeneous driver types and randomTrips trips.

Drivers: a ``vTypeDistribution`` (id ``mix``) of `NUM_CAR_TYPES` car types and a few truck types,
each drawn from the seed: car-following model EIDM or IDM, ``tau`` (desired time headway), ``accel``,
``decel``, ``speedFactor`` (a normal distribution per type), junction-model gap acceptance
(``jmIgnoreFoeProb``, ``jmTimegapMinor``, ``jmDriveAfterRedTime``), ``impatience`` and lane-change
eagerness (``lcAssertive``, ``lcSpeedGain``, ``lcCooperative``). About 5-10 % are trucks (vClass truck,
length 10-14 m). Trips come from SUMO's ``randomTrips.py`` (run with the venv's python) with
``--seed``, ``--period`` and ``--fringe-factor`` drawn per work unit.

Both files are written atomically, and a rerun reuses them only when complete: `write_vtypes`
rewrites a file that differs from the text the unit's generator gives (an empty or damaged file
included), `write_trips` runs randomTrips in a private scratch folder (``.build-*`` beside the trips
file, removed afterwards), so that parallel units never share its ``routes.rou.xml``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from cbp_prio.io_utils import BUILD_PREFIX, write_text_atomic

NUM_CAR_TYPES: Final = 10
NUM_TRUCK_TYPES: Final = 2


class DemandError(RuntimeError):
    """randomTrips failed; the message holds its error output."""


@dataclass(frozen=True)
class DemandSpec:
    """Demand parameters of one work unit.

    Attributes:
        period_s: mean time between trip departures [s] (randomTrips ``--period``).
        fringe_factor: randomTrips ``--fringe-factor`` (trips starting/ending at the border).
        truck_share: share of trucks in the type distribution.
    """

    period_s: float
    fringe_factor: float
    truck_share: float


def sumo_tools_dir() -> Path:
    """SUMO's ``tools`` folder (holding ``randomTrips.py``).

    Returns:
        The folder, from ``$SUMO_HOME`` or the eclipse-sumo package.
    """
    home = os.environ.get("SUMO_HOME")
    if home and (Path(home) / "tools" / "randomTrips.py").exists():
        return Path(home) / "tools"
    import sumo

    return Path(sumo.SUMO_HOME) / "tools"


def write_vtypes(path: Path, rng: np.random.Generator, truck_share: float) -> bool:
    """Write the ``mix`` vType distribution of heterogeneous drivers to an additional file (atomically).

    A file that already holds exactly this text is kept; any other content (an empty file, a
    damaged one, another unit's) is replaced.

    Args:
        path: destination ``.add.xml``.
        rng: generator of this work unit.
        truck_share: probability mass of the truck types.

    Returns:
        Whether the file was (re)written.
    """
    text = vtypes_text(rng, truck_share)
    try:
        if Path(path).read_text(encoding="utf-8") == text:
            return False
    except (FileNotFoundError, UnicodeDecodeError):
        pass
    write_text_atomic(path, text)
    return True


def vtypes_text(rng: np.random.Generator, truck_share: float) -> str:
    """The additional file of `write_vtypes` (a pure function of the generator's state).

    Args:
        rng: generator of this work unit.
        truck_share: probability mass of the truck types.

    Returns:
        The XML text.
    """
    lines = ["<additional>", '  <vTypeDistribution id="mix">']
    car_w = (1.0 - truck_share) / NUM_CAR_TYPES
    for i in range(NUM_CAR_TYPES):
        model = "EIDM" if rng.random() < 0.6 else "IDM"
        tau = rng.uniform(0.6, 2.0)
        accel = rng.uniform(1.5, 3.5)
        decel = rng.uniform(3.5, 6.0)
        sf_mean = rng.uniform(0.85, 1.2)
        length = rng.uniform(3.8, 5.2)
        width = rng.uniform(1.7, 2.0)
        drive_after_red = -1.0 if rng.random() < 0.6 else rng.uniform(0.0, 1.5)
        lines.append(
            f'    <vType id="car{i}" vClass="passenger" probability="{car_w:.4f}" carFollowModel="{model}" '
            f'tau="{tau:.2f}" accel="{accel:.2f}" decel="{decel:.2f}" emergencyDecel="9" '
            f'sigma="{rng.uniform(0.0, 0.5):.2f}" length="{length:.2f}" width="{width:.2f}" '
            f'minGap="{rng.uniform(1.5, 3.0):.2f}" '
            f'speedFactor="normc({sf_mean:.2f},0.08,0.6,1.6)" impatience="{rng.uniform(0.0, 0.8):.2f}" '
            f'jmIgnoreFoeProb="{rng.uniform(0.0, 0.05):.3f}" jmIgnoreFoeSpeed="{rng.uniform(0.0, 5.0):.1f}" '
            f'jmTimegapMinor="{rng.uniform(0.5, 2.5):.2f}" jmDriveAfterRedTime="{drive_after_red:.1f}" '
            f'lcAssertive="{rng.uniform(0.8, 2.5):.2f}" lcSpeedGain="{rng.uniform(0.5, 3.0):.2f}" '
            f'lcCooperative="{rng.uniform(0.3, 1.0):.2f}"/>'
        )
    truck_w = truck_share / NUM_TRUCK_TYPES
    for i in range(NUM_TRUCK_TYPES):
        lines.append(
            f'    <vType id="truck{i}" vClass="truck" probability="{truck_w:.4f}" carFollowModel="IDM" '
            f'tau="{rng.uniform(1.2, 2.2):.2f}" accel="{rng.uniform(0.8, 1.4):.2f}" '
            f'decel="{rng.uniform(3.0, 4.5):.2f}" '
            f'length="{rng.uniform(10.0, 14.0):.2f}" width="2.5" minGap="{rng.uniform(2.0, 3.5):.2f}" '
            f'maxSpeed="25" speedFactor="normc(0.95,0.05,0.7,1.2)" '
            f'jmTimegapMinor="{rng.uniform(1.5, 3.0):.2f}" '
            f'lcAssertive="{rng.uniform(0.5, 1.2):.2f}"/>'
        )
    lines += ["  </vTypeDistribution>", "</additional>", ""]
    return "\n".join(lines)


def demand_spec(rng: np.random.Generator, kind: str, total_lane_km: float) -> DemandSpec:
    """Draw demand parameters so that scenes are busy (>= 15 agents on average near the ego).

    Args:
        rng: generator of this work unit.
        kind: network kind.
        total_lane_km: total length of the network's normal lanes [km].

    Returns:
        The spec.
    """
    # vehicles per second of departures per lane-km: denser on junction networks
    rate_per_km = {"random": 0.18, "grid": 0.24, "roundabout": 0.45, "highway": 0.60}[kind]
    rate = rate_per_km * max(total_lane_km, 0.5) * rng.uniform(0.8, 1.25)
    return DemandSpec(
        period_s=float(1.0 / rate),
        fringe_factor=float(rng.uniform(3.0, 20.0)),
        truck_share=float(rng.uniform(0.05, 0.10)),
    )


def write_trips(net_file: Path, out_file: Path, seed: int, spec: DemandSpec, end_s: float) -> None:
    """Generate trips with randomTrips (subprocess of this python).

    Args:
        net_file: ``.net.xml``.
        out_file: destination trips file.
        seed: randomTrips ``--seed``.
        spec: demand parameters.
        end_s: last departure time [s].

    Raises:
        DemandError: randomTrips failed.
    """
    cmd = [
        sys.executable, str(sumo_tools_dir() / "randomTrips.py"),
        "-n", str(Path(net_file).resolve()), "-o", str(Path(out_file).resolve()), "--seed", str(seed % (2**31 - 1)),
        "-b", "0", "-e", f"{end_s:.1f}", "--period", f"{spec.period_s:.4f}",
        "--fringe-factor", f"{spec.fringe_factor:.2f}", "--min-distance", "150",
        "--trip-attributes", 'type="mix" departLane="best" departSpeed="max"',
        "--validate", "--remove-loops", "--lanes",
    ]
    env = dict(os.environ)
    env.setdefault("SUMO_HOME", str(sumo_tools_dir().parent))
    # --validate makes randomTrips leave a routes.rou.xml in its working folder: a private one per call
    parent = Path(out_file).resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=parent, prefix=BUILD_PREFIX) as workdir:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env, cwd=workdir)
    if proc.returncode != 0 or not out_file.exists():
        raise DemandError(f"randomTrips failed ({proc.returncode}) on {net_file}: {proc.stderr[-2000:]}")
