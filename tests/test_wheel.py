"""The built wheel in a clean venv holding only numpy + onnxruntime: `select` on the AV2 fixture with the shipped model.

A normal (non-editable) install must find its model as package data and must not
put `export` / `planner_demo` at the top of site-packages. The wheel is built offline from a copy of the
sources (`pip wheel --no-deps --no-build-isolation --no-index`); the clean venv is made with
``--without-pip`` and gets the already-installed numpy and onnxruntime linked in, so the test needs no
network and takes a few seconds.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest

import cbp_prio
from cbp_prio.runtime import Predictor, default_models_dir
from cbp_prio.scene import Scene, save_scene
from tests.conftest import REPO_ROOT

MAX_WHEEL_BYTES = 10_000_000
"""The wheel carries the shipped graphs (encoder + query head 3.2 MB, optional fused select graph 3.8 MB) and the
code, never the checkpoint (2.7 MB)."""


def _build_wheel(tmp: Path) -> Path:
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO_ROOT / name, src / name)
    shutil.copytree(
        REPO_ROOT / "cbp_prio", src / "cbp_prio", ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "model.pt")
    )
    out = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
         "-w", str(tmp / "dist"), str(src)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    (wheel,) = (tmp / "dist").glob("cbp_prio-*.whl")
    return wheel


def _clean_venv(tmp: Path, wheel: Path) -> Path:
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-I", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()
    )  # fmt: skip
    here = Path(sysconfig.get_paths()["purelib"])
    for name in ("numpy", "numpy.libs", "onnxruntime"):  # the runtime dependencies only
        if (here / name).exists():
            (site / name).symlink_to(here / name)
    out = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "-q", "--target", str(site), str(wheel)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    return python


CLEAN_SCRIPT = textwrap.dedent(
    """
    import importlib.util, json, sys
    for name in ("torch", "export", "planner_demo", "casadi", "pyarrow"):
        assert importlib.util.find_spec(name) is None, name + " is importable in the clean venv"
    import cbp_prio
    from cbp_prio.runtime import default_models_dir
    assert "site-packages" in cbp_prio.__file__, cbp_prio.__file__
    models = default_models_dir()
    assert not (models / "model.pt").exists()
    sel = cbp_prio.select(cbp_prio.load_scene(sys.argv[1]), 8)
    print(json.dumps({"models": str(models), "selected": sel.selected_ids.tolist(),
                      "scores": {str(k): v for k, v in sel.scores.items()}, "version": sel.model_version}))
    """
)


def test_wheel_installs_and_selects_without_torch(tmp_path: Path, av2_scene: Scene) -> None:
    wheel = _build_wheel(tmp_path)
    assert wheel.stat().st_size < MAX_WHEEL_BYTES
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"cbp_prio", wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1] + ".dist-info"}, tops
    assert {"cbp_prio/shipped_model/manifest.json", "cbp_prio/shipped_model/cbp_encoder.onnx",
            "cbp_prio/shipped_model/combiner.json"} <= set(names)
    assert not any(n.endswith(".pt") for n in names)

    python = _clean_venv(tmp_path, wheel)
    scene_file = save_scene(av2_scene, tmp_path / "av2_scene.npz")
    env = {"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}  # no CBP_PRIO_MODELS, no PYTHONPATH
    out = subprocess.run(
        [str(python), "-I", "-c", CLEAN_SCRIPT, str(scene_file)],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout)
    assert Path(got["models"]).is_relative_to(tmp_path / "venv")

    # the same selection as the source tree's shipped model in this process
    want = cbp_prio.select(av2_scene, 8, predictor=Predictor.load(default_models_dir()))
    assert got["version"] == want.model_version
    assert got["selected"] == want.selected_ids.tolist()
    np.testing.assert_allclose(
        [got["scores"][str(k)] for k in want.scores], list(want.scores.values()), rtol=1e-6, atol=1e-9
    )


@pytest.mark.parametrize("module", ["export", "planner_demo"])
def test_repo_tools_are_not_packaged(module: str) -> None:
    import tomllib

    config = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
    include = config["tool"]["setuptools"]["packages"]["find"]["include"]
    assert not any(p.split(".")[0].rstrip("*") == module for p in include)
    assert cbp_prio.__name__ in {p.split(".")[0] for p in include}
