"""The optional extras agree with each other: libsumo's bundled libarrow and the av2 extra's pyarrow."""

from __future__ import annotations

import importlib.metadata
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _extra(name: str) -> list[str]:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    return list(project["optional-dependencies"][name])


def _libsumo_arrow_so_version() -> str:
    """libsumo's ``buildConfig.ARROW_SO_VERSION`` (e.g. ``"2300"`` for libarrow 23.0), read in a quiet subprocess."""
    code = "import libsumo; print(libsumo.simulation.getParameter('', 'buildConfig.ARROW_SO_VERSION'))"
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env={"LIBSUMO_AS_TRACI": "quiet", "PATH": ""},
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1]


def test_av2_pyarrow_pin_is_the_libarrow_libsumo_bundles() -> None:
    pytest.importorskip("libsumo")
    (pin,) = [r for r in _extra("av2") if r.startswith("pyarrow")]
    m = re.fullmatch(r"pyarrow>=(\d+)\.(\d+),<(\d+)\.(\d+)", pin)
    assert m, f"av2 extra: expected a one-minor pyarrow pin, got {pin!r}"
    major, minor = int(m[1]), int(m[2])
    assert (int(m[3]), int(m[4])) == (major, minor + 1), pin
    assert f"{major}{minor:02d}" == _libsumo_arrow_so_version()
    sim = _extra("sim")
    sumo_version = importlib.metadata.version("libsumo")
    mm = ".".join(sumo_version.split(".")[:2])
    assert any(r.startswith(f"libsumo>={mm},<") for r in sim), f"sim extra does not pin libsumo {mm}: {sim}"


def test_importing_libsumo_prints_no_pyarrow_warning() -> None:
    pytest.importorskip("libsumo")
    pytest.importorskip("pyarrow")
    out = subprocess.run([sys.executable, "-c", "import libsumo"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "pyarrow" not in out.stdout + out.stderr
