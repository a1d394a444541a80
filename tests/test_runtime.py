"""The onnxruntime `Predictor`: loading checks, task-level calls, goldens, input bounds, torch-free import, threads.

Runs on the committed tiny model (tests/data/tiny_model) and needs only numpy + onnxruntime.
"""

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

import cbp_prio
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.interactivity import DEFAULT_ESTIMATOR, DEFAULT_NUM_SAMPLES, mutual_information
from cbp_prio.runtime import (
    ENCODER_FILE,
    MANIFEST_FILE,
    MARGINAL,
    MAX_DISTANCE_M,
    MODELS_ENV_VAR,
    QUERY_HEAD_FILE,
    ModelFileError,
    ModeQueries,
    Predictor,
    Queries,
    default_models_dir,
    rotate_translate,
)
from cbp_prio.scene import Scene, SceneError, load_scene
from cbp_prio.sources.synthetic import synthetic_scene
from tests.conftest import GOLDEN_DIR, REPO_ROOT

pytestmark = pytest.mark.runtime

GOLDEN_ATOL = 1e-4
"""Graph outputs vs the goldens (float32 across CPUs / onnxruntime builds); `export.tiny_model.GOLDEN_ATOL`."""
GOLDEN_MI_RTOL = 1e-3
GOLDEN_MI_ATOL = 1e-6


@pytest.fixture(scope="session")
def tiny_models(tiny_model_dir: Path) -> Path:
    """The committed tiny model (shared with the other runtime tests)."""
    return tiny_model_dir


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
    assert manifest["format_version"] == 2
    assert predictor.model_version == manifest["model_version"] == "tiny-early"
    assert predictor.feature_config.max_agents == manifest["feature_config"]["max_agents"]
    assert predictor.num_modes == 6 and predictor.hidden == predictor.manifest.hidden == 16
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
    shipped = default_models_dir()
    assert shipped.parts[-2:] == ("cbp_prio", "shipped_model")
    assert (shipped / MANIFEST_FILE).is_file() and (shipped / ENCODER_FILE).is_file()


# ---------------------------------------------------------------------- inference
def test_encode_and_predict_shapes(predictor: Predictor) -> None:
    scene = synthetic_scene(10, seed=3, num_invalid=2)
    enc = predictor.encode(scene)
    assert enc.num_agents == 8 and enc.ego_id == scene.ego_id
    assert enc.agent_emb.shape == (1, 8, 16)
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
    inputs = [t.copy() for t in (g.logits, g.means, g.log_sigmas, g.rho)]
    a, b = g.transform(rot, origin), rotate_translate(g, yaw, origin)
    for x, y in ((a.means, b.means), (a.log_sigmas, b.log_sigmas), (a.rho, b.rho), (a.logits, b.logits)):
        np.testing.assert_allclose(x, y, atol=1e-9)
    # the in-place arithmetic works on copies: the input mixtures are unchanged
    for before, after in zip(inputs, (g.logits, g.means, g.log_sigmas, g.rho), strict=True):
        np.testing.assert_array_equal(before, after)
    g32 = TrajectoryGMM(*(t.astype(np.float32) for t in (g.logits, g.means, g.log_sigmas, g.rho)))
    c = rotate_translate(g32, yaw, origin)  # the runtime's graphs give float32
    assert c.means.dtype == np.float64 and c.rho.dtype == np.float64
    np.testing.assert_allclose(c.means, g32.transform(rot, origin).means, atol=1e-9)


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


# ---------------------------------------------------------------------- goldens
def _golden() -> dict[str, np.ndarray]:
    with np.load(GOLDEN_DIR / "outputs.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("index", [0, 1, 2], ids=["10_agents_2_invalid", "6_agents", "30_agents_beyond_cap"])
def test_outputs_match_the_goldens(predictor: Predictor, index: int) -> None:
    """The committed tiny model reproduces its golden outputs (graphs, mode queries, MI) within stated tolerances."""
    gold = {k.split("/", 1)[1]: v for k, v in _golden().items() if k.startswith(f"{index}/")}
    scene = load_scene(GOLDEN_DIR / f"scene_{index}.npz")
    enc = predictor.encode(scene)
    np.testing.assert_allclose(enc.agent_emb, gold["agent_emb"], atol=GOLDEN_ATOL)
    n = gold["marginal_logits"].shape[0]
    marginal = predictor.marginal(enc, np.arange(n))
    modes = predictor.mode_queries(enc, marginal=marginal[0])
    cond = predictor.conditional(enc, 0, modes.xy, np.arange(1, n))
    np.testing.assert_allclose(modes.weights, gold["mode_weights"], atol=GOLDEN_ATOL)
    for name, g in (("marginal", marginal), ("cond", cond)):
        for f in ("logits", "means", "log_sigmas", "rho"):
            np.testing.assert_allclose(getattr(g, f), gold[f"{name}_{f}"], atol=GOLDEN_ATOL, err_msg=f"{name}_{f}")
    # the reference MI (seeded stratified estimator, the goldens' select scores) from the task-level calls
    cand = np.arange(1, enc.num_agents)
    queries = predictor.mode_queries(enc, marginal=predictor.marginal(enc)[0])
    out = predictor.conditional_and_marginal(enc, 0, queries.xy, cand)
    rng = np.random.default_rng(0)
    mi = mutual_information(queries.weights, out.conditional, out.marginal, DEFAULT_NUM_SAMPLES, rng, DEFAULT_ESTIMATOR)
    by_id = dict(zip(enc.ids[cand].tolist(), mi.tolist(), strict=True))
    got = np.array([by_id[int(i)] for i in gold["score_ids"]])
    np.testing.assert_allclose(got, gold["scores"], rtol=GOLDEN_MI_RTOL, atol=GOLDEN_MI_ATOL)
    sel = cbp_prio.select(scene, 4, predictor=predictor)
    assert sel.selected_ids.tolist() == gold["select_ids"].tolist()


# ---------------------------------------------------------------------- task-level calls
def test_task_calls_equal_the_raw_query_head_call(predictor: Predictor) -> None:
    scene = synthetic_scene(9, seed=21)
    enc = predictor.encode(scene)
    F, A = predictor.future_steps, enc.num_agents
    idx = np.array([3, 1, 5])
    raw = predictor.predict_ego_frame(enc, np.zeros((1, F, 2)), np.array([MARGINAL]), idx)[0]
    np.testing.assert_array_equal(predictor.marginal(enc, idx).means, raw.means)
    assert predictor.marginal(enc).batch_shape == (A,)
    modes = predictor.mode_queries(enc, k=6)
    top = predictor.marginal(enc)[0].top_k(6)
    np.testing.assert_array_equal(modes.xy, top.means.astype(np.float64))
    np.testing.assert_allclose(modes.weights.sum(), 1.0, atol=1e-12)
    assert np.all(np.diff(modes.weights) <= 0) and modes.agent_index == 0
    both = predictor.conditional_and_marginal(enc, 0, modes.xy, idx)
    raw2 = predictor.predict_ego_frame(
        enc, np.concatenate([np.zeros((1, F, 2)), modes.xy]), np.array([MARGINAL] + [0] * 6), idx
    )
    assert both.conditional.batch_shape == (6, 3) and both.marginal.batch_shape == (3,)
    np.testing.assert_array_equal(both.marginal.means, raw2[0].means)
    np.testing.assert_array_equal(both.conditional.means, raw2[1:].means)
    # separate conditional call: same rows up to float32 batching noise; the query matters
    cond = predictor.conditional(enc, 0, modes.xy, idx)
    np.testing.assert_allclose(cond.means, both.conditional.means, atol=1e-4)
    assert np.abs(cond.means - both.marginal.means[None]).max() > 1e-3
    # modes of another agent, from a marginal already predicted
    other = ModeQueries.of(predictor.marginal(enc, [2])[0], 2, k=3)
    assert other.xy.shape == (3, F, 2) and other.agent_index == 2


def test_task_calls_reject_bad_arguments(predictor: Predictor) -> None:
    enc = predictor.encode(synthetic_scene(6, seed=22))
    F = predictor.future_steps
    with pytest.raises(SceneError, match="query_index"):
        predictor.conditional(enc, 99, np.zeros((1, F, 2)), [1])
    with pytest.raises(SceneError, match="query_xy_ego"):
        predictor.conditional(enc, 0, np.zeros((1, F - 1, 2)), [1])
    with pytest.raises(SceneError, match=r"\[0, 6\)"):
        predictor.marginal(enc, [6])
    with pytest.raises(SceneError, match="N >= 1"):
        predictor.marginal(enc, [])


# ---------------------------------------------------------------------- huge finite inputs
def test_huge_velocities_are_a_scene_error_naming_the_field() -> None:
    kwargs = synthetic_scene(5, seed=23).to_arrays()
    kwargs["history_velocity"] = np.asarray(kwargs["history_velocity"]) * 1e30
    with pytest.raises(SceneError, match="history_velocity"):
        Scene(**kwargs)


def test_agent_far_from_the_ego_is_a_scene_error(predictor: Predictor) -> None:
    scene = synthetic_scene(5, seed=24)
    kwargs = {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in scene.to_arrays().items()}
    other = (scene.ego_index + 1) % scene.num_agents
    kwargs["history_xy"][other] += 5 * MAX_DISTANCE_M
    far = Scene(**kwargs)
    with pytest.raises(SceneError, match=rf"history_xy: agent id {int(scene.ids[other])} .* from the ego"):
        cbp_prio.select(far, 2, predictor=predictor)


@pytest.mark.parametrize("value", [1e300, 1e30, MAX_DISTANCE_M * 2])
def test_plans_far_away_are_a_scene_error_naming_the_argument(predictor: Predictor, value: float) -> None:
    scene = synthetic_scene(8, seed=25)
    sel = cbp_prio.select(scene, 3, predictor=predictor)
    plans = np.repeat(sel.marginals.means[:1, 0].astype(np.float64), 2, axis=0)
    plans[1, 7] = value
    with pytest.raises(SceneError, match="ego_plans: query 1 step 7"):
        cbp_prio.predict_conditional(scene, sel, plans, predictor=predictor)
    with pytest.raises(SceneError, match="ego_plans: query 1 step 7"):
        cbp_prio.influence(scene, plans, predictor=predictor)
    enc = predictor.encode(scene)
    with pytest.raises(SceneError, match="queries.xy: query 1 step 7"):
        predictor.predict(enc, Queries.for_agent(scene.ego_id, plans), enc.ids[1:3])
    with pytest.raises(SceneError, match="query_xy_ego"):
        predictor.conditional(enc, 0, plans - enc.frame.origin_xy, [1])
    ok = plans.copy()
    ok[1, 7] = ok[1, 6]
    assert np.isfinite(cbp_prio.predict_conditional(scene, sel, ok, predictor=predictor).means).all()


def test_far_plans_are_refused_even_when_nothing_is_predicted(predictor: Predictor) -> None:
    """Budget 0 / ego alone: no graph runs, but plans 1e6 m away are still a named error (found by the fuzz)."""
    scene = synthetic_scene(6, seed=28)
    sel = cbp_prio.select(scene, 0, predictor=predictor)
    plans = np.repeat(scene.current_xy[scene.ego_index][None, None], predictor.future_steps, axis=1) + 1e6
    with pytest.raises(SceneError, match="ego_plans: query 0 step 0 lies more than"):
        cbp_prio.predict_conditional(scene, sel, plans, predictor=predictor)
    with pytest.raises(SceneError, match="ego_plans: query 0 step 0 lies more than"):
        cbp_prio.influence(scene, plans, predictor=predictor, agent_ids=np.zeros(0, np.int64))


def test_mode_queries_beyond_the_bound_name_the_scene() -> None:
    F = 40
    far = TrajectoryGMM(np.zeros(2), np.full((2, F, 2), 2 * MAX_DISTANCE_M), np.zeros((2, F, 2)), np.zeros((2, F)))
    with pytest.raises(SceneError, match="scene: the model's predicted modes of agent index 3 reach"):
        ModeQueries.of(far, 3)


# ---------------------------------------------------------------------- ids vs the MARGINAL marker
def test_uint64_ids_beyond_int64_are_refused() -> None:
    kwargs = synthetic_scene(3, seed=26).to_arrays()
    kwargs["ids"] = np.array([2**64 - 1, 2**63, 5], dtype=np.uint64)
    with pytest.raises(SceneError, match="ids"):
        Scene(**kwargs)


def test_agent_id_minus_one_is_an_agent_not_the_marginal_marker(predictor: Predictor) -> None:
    scene = synthetic_scene(6, seed=27)
    kwargs = scene.to_arrays()
    ids = np.array(kwargs["ids"])
    ids[scene.ego_index] = MARGINAL  # the ego's real id is -1
    scene = Scene(**dict(kwargs, ids=ids))
    enc = predictor.encode(scene)
    assert enc.ego_id == MARGINAL
    sel = cbp_prio.select(scene, 2, predictor=predictor)
    plans = np.repeat(sel.marginals.means[:1, 0].astype(np.float64), 3, axis=0) + np.arange(3)[:, None, None]
    cond = predictor.predict(enc, Queries.for_agent(MARGINAL, plans), sel.selected_ids)
    marg = predictor.predict(enc, Queries.marginal(predictor.future_steps, 3), sel.selected_ids)
    assert np.abs(cond.means - marg.means).max() > 1e-3  # conditioned on agent -1, not read as marginal
    via_plans = cbp_prio.predict_conditional(scene, sel, plans, predictor=predictor)
    np.testing.assert_allclose(via_plans.means, cond.means, atol=1e-6)
    with pytest.raises(SceneError, match="is_marginal"):
        predictor.predict(enc, Queries(plans, np.full(3, MARGINAL), np.zeros(2, bool)), sel.selected_ids)
