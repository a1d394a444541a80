"""The onnxruntime `Predictor`: loading checks, encode/predict, world frame, torch-free import, threads."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.runtime import (
    ENCODER_FILE,
    MANIFEST_FILE,
    MARGINAL,
    MODELS_ENV_VAR,
    QUERY_HEAD_FILE,
    ModelFileError,
    Predictor,
    Queries,
    default_models_dir,
    rotate_translate,
)
from cbp_prio.scene import Scene, SceneError
from cbp_prio.sources.synthetic import synthetic_scene

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny untrained model exported once per session (shared with the other runtime tests)."""
    from export.testing import tiny_models_dir

    return tiny_models_dir(tmp_path_factory.getbasetemp() / "cbp_tiny_model")


@pytest.fixture(scope="session")
def predictor(tiny_models: Path) -> Predictor:
    """The tiny model's predictor."""
    return Predictor.load(tiny_models)


def _copy_models(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# ---------------------------------------------------------------------- loading
def test_load_reads_manifest(predictor: Predictor, tiny_models: Path) -> None:
    manifest = json.loads((tiny_models / MANIFEST_FILE).read_text())
    assert predictor.model_version == manifest["model_version"]
    assert predictor.feature_config.max_agents == manifest["feature_config"]["max_agents"]
    assert predictor.num_modes == 6 and predictor.hidden == 32
    assert predictor.future_steps == 40


@pytest.mark.parametrize("graph", [ENCODER_FILE, QUERY_HEAD_FILE])
def test_corrupted_graph_is_refused_naming_the_file(tiny_models: Path, tmp_path: Path, graph: str) -> None:
    models = _copy_models(tiny_models, tmp_path / "models")
    path = models / graph
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match=graph.replace(".", r"\.")) as err:
        Predictor.load(models)
    assert "sha256" in str(err.value)


def test_missing_graph_and_manifest_are_refused(tiny_models: Path, tmp_path: Path) -> None:
    models = _copy_models(tiny_models, tmp_path / "models")
    (models / QUERY_HEAD_FILE).unlink()
    with pytest.raises(ModelFileError, match=QUERY_HEAD_FILE):
        Predictor.load(models)
    with pytest.raises(ModelFileError, match=MANIFEST_FILE):
        Predictor.load(tmp_path / "nowhere")


def test_unknown_format_version_is_refused(tiny_models: Path, tmp_path: Path) -> None:
    models = _copy_models(tiny_models, tmp_path / "models")
    manifest = json.loads((models / MANIFEST_FILE).read_text())
    manifest["format_version"] = 99
    (models / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(ModelFileError, match="format_version"):
        Predictor.load(models)


def test_default_uses_env_var(tiny_models: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(MODELS_ENV_VAR, str(tiny_models))
    assert default_models_dir() == tiny_models
    assert Predictor.default() is Predictor.default()
    monkeypatch.delenv(MODELS_ENV_VAR)
    assert default_models_dir() == REPO_ROOT / "models"


# ---------------------------------------------------------------------- inference
def test_encode_and_predict_shapes(predictor: Predictor) -> None:
    scene = synthetic_scene(10, seed=3, num_invalid=2)
    enc = predictor.encode(scene)
    assert enc.num_agents == 8 and enc.ego_id == scene.ego_id
    assert enc.agent_emb.shape == (1, 8, 32)
    assert set(enc.invalid_ids.tolist()) | set(enc.ids.tolist()) == set(scene.ids.tolist())
    others = enc.ids[1:4]
    plans = scene.current_xy[scene.ego_index] + np.arange(1, 41)[:, None] * np.array([1.5, 0.0])
    queries = Queries(np.stack([plans, plans]), np.array([MARGINAL, scene.ego_id]))
    gmm = predictor.predict(enc, queries, others)
    assert gmm.batch_shape == (2, 3) and gmm.num_modes == 6 and gmm.num_steps == 40
    assert np.isfinite(gmm.means).all()
    marginal = predictor.predict(enc, None, others)
    np.testing.assert_allclose(marginal.means[0], gmm.means[0], atol=1e-9)


def test_predict_is_world_frame(predictor: Predictor) -> None:
    scene = synthetic_scene(6, seed=4)
    enc = predictor.encode(scene)
    ids = enc.ids[1:]
    ego_frame = predictor.predict_ego_frame(enc, np.zeros((1, 40, 2)), np.array([MARGINAL]), enc.indices_of(ids))
    world = predictor.predict(enc, None, ids)
    frame = enc.frame
    np.testing.assert_allclose(world.means, frame.to_world(ego_frame.means.astype(np.float64)), atol=1e-6)
    expected = TrajectoryGMM(
        *(a.astype(np.float64) for a in (ego_frame.logits, ego_frame.means, ego_frame.log_sigmas, ego_frame.rho))
    )
    expected = expected.transform(frame.world_from_ego, frame.origin_xy)
    np.testing.assert_allclose(world.log_sigmas, expected.log_sigmas, atol=1e-9)
    np.testing.assert_allclose(world.rho, expected.rho, atol=1e-9)


@pytest.mark.parametrize("yaw", [0.0, 0.4, -2.0, np.pi])
def test_rotate_translate_matches_transform(yaw: float) -> None:
    rng = np.random.default_rng(0)
    shape = (3, 2, 4, 5)
    g = TrajectoryGMM(
        rng.normal(size=shape[:-1]),
        rng.normal(size=shape + (2,)) * 20,
        rng.normal(size=shape + (2,)),
        np.tanh(rng.normal(size=shape)) * 0.95,
    )
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    origin = np.array([1234.5, -678.9])
    a, b = g.transform(rot, origin), rotate_translate(g, yaw, origin)
    for x, y in ((a.means, b.means), (a.log_sigmas, b.log_sigmas), (a.rho, b.rho), (a.logits, b.logits)):
        np.testing.assert_allclose(x, y, atol=1e-9)


def test_predict_rejects_bad_ids_and_queries(predictor: Predictor) -> None:
    scene = synthetic_scene(8, seed=5, num_invalid=1)
    enc = predictor.encode(scene)
    invalid = int(enc.invalid_ids[0])
    with pytest.raises(SceneError, match="not valid"):
        predictor.predict(enc, None, [invalid])
    with pytest.raises(SceneError, match="not in the scene"):
        predictor.predict(enc, None, [123456])
    with pytest.raises(SceneError, match="at least one"):
        predictor.predict(enc, None, [])
    with pytest.raises(SceneError, match="queries.xy"):
        predictor.predict(enc, Queries(np.zeros((2, 7, 2)), np.array([-1, -1])), enc.ids[1:2])
    bad = np.zeros((1, 40, 2))
    bad[0, 3, 1] = np.nan
    with pytest.raises(SceneError, match="non-finite"):
        predictor.predict(enc, Queries(bad, np.array([scene.ego_id])), enc.ids[1:2])


def test_scene_beyond_cap_reports_dropped(predictor: Predictor) -> None:
    cap = predictor.feature_config.max_agents
    scene = synthetic_scene(cap + 5, seed=6)
    enc = predictor.encode(scene)
    assert enc.num_agents == cap and len(enc.dropped_ids) == 5
    with pytest.raises(SceneError, match="cap"):
        enc.indices_of(enc.dropped_ids[:1])


def test_scene_with_wrong_dt_is_a_scene_error(predictor: Predictor) -> None:
    scene = synthetic_scene(3, seed=1)
    kwargs = scene.to_arrays()
    kwargs["dt_s"] = 0.1
    with pytest.raises(SceneError, match="dt_s"):
        predictor.encode(Scene(**kwargs))


def test_threads_give_the_same_results_as_serial(predictor: Predictor) -> None:
    import cbp_prio

    scenes = [synthetic_scene(a, seed=s) for s, a in enumerate((3, 9, 17, 24, 12, 5, 20, 8))]

    def one(scene: Scene) -> tuple[list[int], list[float], np.ndarray]:
        sel = cbp_prio.select(scene, 3, predictor=predictor, seed=1)
        return sel.selected_ids.tolist(), list(sel.scores.values()), sel.marginals.means

    serial = [one(s) for s in scenes]
    with ThreadPoolExecutor(max_workers=4) as pool:
        threaded = list(pool.map(one, scenes * 3))
    for i, got in enumerate(threaded):
        want = serial[i % len(scenes)]
        assert got[0] == want[0] and got[1] == want[1]
        np.testing.assert_array_equal(got[2], want[2])


# ---------------------------------------------------------------------- torch-free runtime
def test_select_works_without_torch(tiny_models: Path) -> None:
    code = textwrap.dedent(
        """
        import sys
        sys.modules["torch"] = None
        import cbp_prio
        from cbp_prio.sources.synthetic import synthetic_scene
        scene = synthetic_scene(12, seed=2)
        sel = cbp_prio.select(scene, 4)
        plans = cbp_prio.predict_conditional(scene, sel, sel.marginals.means[:1, 0].repeat(3, 0))
        kl, ids = cbp_prio.influence(scene, sel.marginals.means[:1, 0])
        assert sys.modules["torch"] is None
        assert not any(m.startswith("cbp_prio.model") for m in sys.modules), "model subpackage imported"
        print(len(sel.selected_ids), plans.batch_shape, kl.shape)
        """
    )
    env = dict(os.environ, **{MODELS_ENV_VAR: str(tiny_models)})
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO_ROOT, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["4", "(3,", "4)", "(1,", "11)"]
