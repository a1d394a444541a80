"""The fused select graph (export/select_graph.py + cbp_prio/fast_select.py): same answers as the staged path.

The fused graph must select what the staged path (encoder + three query-head calls + the numpy
variational KL) selects, with the same scores and marginals up to float32 rounding; a tampered or
missing graph file is refused; the closed-form KL in torch equals the numpy estimator exactly in
float64. Needs torch (the graph is exported from a tiny random model per fusion).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import cbp_prio  # noqa: E402
from cbp_prio.errors import ModelFileError  # noqa: E402
from cbp_prio.fast_select import SELECT_FILE, FusedSelect  # noqa: E402
from cbp_prio.gmm import TrajectoryGMM  # noqa: E402
from cbp_prio.interactivity import kl_matrix, kl_step_indices, mutual_information, query_mixture  # noqa: E402
from cbp_prio.runtime import Predictor  # noqa: E402
from cbp_prio.selection import SelectionConfig  # noqa: E402
from cbp_prio.sources.synthetic import synthetic_scene  # noqa: E402
from export.select_graph import variational_kl, variational_kl_to_mixture  # noqa: E402
from export.testing import SelectGraphOptions, cached_tiny_models  # noqa: E402
from export.tiny_model import TINY_MAX_AGENTS  # noqa: E402


@pytest.fixture(scope="module", params=["late", "early"])
def fused_models(request: pytest.FixtureRequest) -> Path:
    """A tiny model per fusion with its fused graph (default options, verified when built; read-only)."""
    return cached_tiny_models(request.param, SelectGraphOptions())


@pytest.fixture(scope="module")
def predictor(fused_models: Path) -> Predictor:
    return Predictor.load(fused_models)


STRIDED = SelectionConfig(top_modes=3, kl_stride=8)


@pytest.fixture(scope="module")
def strided_models() -> Path:
    """A tiny late-fusion folder whose fused graph uses 3 ego modes and every 8th step in the KL (read-only)."""
    return cached_tiny_models("late", SelectGraphOptions(top_modes=STRIDED.top_modes, kl_stride=STRIDED.kl_stride))


SCENES = {
    "2_agents": (2, 0),
    "3_agents": (3, 0),
    "12_agents_2_invalid": (12, 2),
    "cap_plus_5": (TINY_MAX_AGENTS + 5, 1),
}


@pytest.fixture(scope="module")
def staged(fused_models: Path, tmp_path_factory: pytest.TempPathFactory) -> Predictor:
    """The same model without its fused graph: `select`'s fast estimator on the staged calls."""
    return _without_graph(fused_models, tmp_path_factory.mktemp("graphless") / "models")


@pytest.mark.parametrize("strategy", ["mi", "hybrid"])
@pytest.mark.parametrize("budget", [0, 1, 4, 50])
@pytest.mark.parametrize("scene_key", list(SCENES), ids=list(SCENES))
def test_fused_select_equals_the_staged_path(
    predictor: Predictor, staged: Predictor, scene_key: str, budget: int, strategy: str
) -> None:
    agents, invalid = SCENES[scene_key]
    scene = synthetic_scene(agents, seed=agents, num_invalid=invalid)
    fused = cbp_prio.select(scene, budget, strategy=strategy, predictor=predictor)
    by_calls = cbp_prio.select(scene, budget, strategy=strategy, predictor=staged)
    assert fused.timings_ms["fused"] > 0.0 and by_calls.timings_ms["fused"] == 0.0
    assert fused.timings_ms["conditionals"] == 0.0 and by_calls.timings_ms["conditionals"] > 0.0
    assert fused.selected_ids.tolist() == by_calls.selected_ids.tolist()
    assert fused.context_ids.tolist() == by_calls.context_ids.tolist()
    assert set(fused.scores) == set(by_calls.scores)
    for i, s in by_calls.scores.items():
        assert fused.scores[i] == pytest.approx(s, rel=2e-3, abs=5e-4), i
    np.testing.assert_allclose(fused.marginals.means, by_calls.marginals.means, atol=1e-4)
    np.testing.assert_allclose(fused.marginals.log_sigmas, by_calls.marginals.log_sigmas, atol=1e-4)


def test_fused_encoding_is_reused_by_predict_conditional(predictor: Predictor) -> None:
    scene = synthetic_scene(10, seed=4)
    sel = cbp_prio.select(scene, 3, predictor=predictor)
    assert sel.timings_ms["fused"] > 0.0 and sel.encoded is not None
    ego = scene.current_xy[scene.ego_index]
    plans = ego + np.linspace(2.0, 9.0, 5)[:, None, None] * (np.arange(1, 41)[None, :, None] * 0.2) * [1.0, 0.0]
    cached = cbp_prio.predict_conditional(scene, sel, plans, predictor=predictor)
    np.testing.assert_allclose(sel.encoded.agent_emb, predictor.encode(scene).agent_emb, atol=1e-5)
    fresh = cbp_prio.predict_conditional(synthetic_scene(10, seed=4), sel, plans, predictor=predictor)
    np.testing.assert_allclose(cached.means, fresh.means, atol=1e-4)


def test_folder_without_the_graph_runs_the_same_estimator_staged(staged: Predictor) -> None:
    """The staged fast path is the default estimator: variational KL to the query mixture at the default stride."""
    assert staged.fused is None
    scene = synthetic_scene(9, seed=2)
    cfg = SelectionConfig()
    sel = cbp_prio.select(scene, 4, predictor=staged)
    assert sel.timings_ms["fused"] == 0.0
    enc = staged.encode(scene)
    queries = staged.mode_queries(enc, 0, cfg.top_modes, marginal=staged.marginal(enc)[0])
    cand = np.arange(1, enc.num_agents, dtype=np.int64)
    cond = staged.conditional_and_marginal(enc, 0, queries.xy, cand).conditional
    steps = kl_step_indices(cond.num_steps, cfg.kl_stride)
    want = mutual_information(queries.weights, cond.at_steps(steps), query_mixture(queries.weights, cond).at_steps(
        steps), estimator="variational")
    got = np.array([sel.scores[int(i)] for i in enc.ids[cand]])
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


def test_reference_config_runs_the_sampled_estimator(predictor: Predictor) -> None:
    scene = synthetic_scene(9, seed=2)
    ref = cbp_prio.select(scene, 4, predictor=predictor, config=SelectionConfig.reference())
    other_seed = cbp_prio.select(scene, 4, predictor=predictor, config=SelectionConfig.reference(), seed=5)
    assert ref.timings_ms["fused"] == 0.0 and ref.timings_ms["mi"] > 0.0
    assert dict(ref.scores) != dict(other_seed.scores)  # sampled: the seed matters; the fast path has no seed


@pytest.mark.parametrize("damage", ["flip_byte", "missing"])
def test_damaged_graph_is_refused(fused_models: Path, tmp_path: Path, damage: str) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(fused_models, bad)
    path = bad / SELECT_FILE
    if damage == "missing":
        path.unlink()
    else:
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match=SELECT_FILE):
        Predictor.load(bad)
    with pytest.raises(ModelFileError, match=SELECT_FILE):
        FusedSelect.load(bad)


def test_fused_run_rejects_bad_slots(predictor: Predictor) -> None:
    assert predictor.fused is not None
    enc = predictor.encode(synthetic_scene(5, seed=1))
    for slots in (0, 5):
        with pytest.raises(ValueError, match="slots"):
            predictor.fused.run(enc.inputs, slots)


def test_strided_graph_equals_the_staged_strided_estimate(strided_models: Path, tmp_path: Path) -> None:
    pred = Predictor.load(strided_models)
    assert pred.fused is not None and (pred.fused.top_modes, pred.fused.kl_stride) == (3, 8)
    staged_pred = _without_graph(strided_models, tmp_path / "plain")  # the staged fast path, same stride
    for agents in (3, 12, TINY_MAX_AGENTS + 5):
        scene = synthetic_scene(agents, seed=agents + 1, num_invalid=1)
        fused = cbp_prio.select(scene, 4, predictor=pred, config=STRIDED)
        staged = cbp_prio.select(scene, 4, predictor=staged_pred, config=STRIDED)
        full = cbp_prio.select(scene, 4, predictor=staged_pred, config=SelectionConfig(top_modes=3, kl_stride=1))
        assert fused.timings_ms["fused"] > 0.0 and staged.timings_ms["fused"] == 0.0
        assert fused.selected_ids.tolist() == staged.selected_ids.tolist()
        for i, v in staged.scores.items():
            assert fused.scores[i] == pytest.approx(v, rel=2e-3, abs=5e-4), i
            assert v <= full.scores[i] * (1.0 + 1e-3) + 1e-5  # a subset of the steps: a lower bound
        assert dict(staged.scores) != dict(full.scores)


def test_graph_of_another_stride_is_not_used(strided_models: Path) -> None:
    """The default config (6 modes, stride 4) must not take the other graph's scores: staged path."""
    pred = Predictor.load(strided_models)
    scene = synthetic_scene(9, seed=2)
    sel = cbp_prio.select(scene, 4, predictor=pred)
    assert sel.timings_ms["fused"] == 0.0 and sel.timings_ms["conditionals"] > 0.0
    with pytest.raises(ValueError, match="kl_stride"):
        SelectionConfig(kl_stride=0)


def test_agreement_compares_variants_with_the_same_reference(predictor: Predictor, strided_models: Path) -> None:
    from cbp_prio.bench.select_agreement import agreement

    scenes = [synthetic_scene(a, seed=a) for a in (4, 9, 12)]
    out = agreement(scenes, predictor, budget=3, variants={"strided": Predictor.load(strided_models)})
    assert out["variants"] == ["strided"] and out["fused"]
    for name in ("fast", "strided", "reference_seed_1", "distance"):
        assert out[name]["scenes"] == 3 and 0.0 <= out[name]["overlap_mean"] <= 1.0
    assert set(out["timings_ms"]) == {"fast", "strided", "reference"}
    with pytest.raises(ValueError, match="taken"):
        agreement(scenes, predictor, budget=3, variants={"fast": predictor})


def test_agreement_command_records_the_machine_and_its_load(
    fused_models: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`cbp-prio select-agreement --json`: the CPU and the load before/after as numbers beside the timings, also
    where the platform has no /proc (the load average is read through `os.getloadavg`)."""
    import json

    from cbp_prio.bench import select_agreement
    from cbp_prio.cli import main

    scenes = [synthetic_scene(a, seed=a) for a in (4, 9)]
    monkeypatch.setattr(select_agreement, "held_out_scenes", lambda data, count: scenes[:count])
    out = tmp_path / "agreement.json"
    rc = main(["select-agreement", "--data", str(tmp_path), "--scenes", "2", "--budget", "3",
               "--models", str(fused_models), "--reference-samples", "2", "--json", str(out)])
    result = json.loads(out.read_text())
    assert rc in (0, 1) and result["fast"]["scenes"] == 2
    machine = result["machine"]
    assert machine["logical_cpus"] >= 1 and isinstance(machine["cpu"], str)
    assert all(isinstance(x, float) for x in machine["loadavg_before"] + machine["loadavg_after"])
    assert result["loadavg"] == machine["loadavg_after"]


def _random_gmm(rng: np.random.Generator, batch: tuple[int, ...], K: int = 4, F: int = 7) -> TrajectoryGMM:
    return TrajectoryGMM(
        rng.normal(0.0, 1.0, batch + (K,)),
        rng.normal(0.0, 3.0, batch + (K, F, 2)),
        rng.normal(0.0, 0.5, batch + (K, F, 2)),
        rng.uniform(-0.9, 0.9, batch + (K, F)),
    )


def test_variational_kl_equals_the_numpy_estimator() -> None:
    rng = np.random.default_rng(0)
    p, q = _random_gmm(rng, (3, 5)), _random_gmm(rng, (5,))
    want = kl_matrix(p, q, estimator="variational")

    def t(g: TrajectoryGMM) -> tuple[object, ...]:
        return tuple(torch.from_numpy(np.asarray(a, np.float64)) for a in (g.logits, g.means, g.log_sigmas, g.rho))

    got = variational_kl(t(p), t(q)).numpy()  # type: ignore[arg-type]
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    assert np.all(np.abs(got) > 1e-3)  # a non-trivial comparison (not all zeros)


def test_variational_kl_to_the_query_mixture_equals_the_numpy_estimator() -> None:
    rng = np.random.default_rng(4)
    p = _random_gmm(rng, (4, 5))
    p = TrajectoryGMM(p.logits, p.means * 0.1, p.log_sigmas * 0.1 + 1.0, p.rho * 0.1)  # overlapping: MI < H(w)
    w = rng.dirichlet(np.ones(4))
    want = kl_matrix(p, query_mixture(w, p), estimator="variational")
    args = tuple(torch.from_numpy(np.asarray(a, np.float64)) for a in (p.logits, p.means, p.log_sigmas, p.rho))
    got = variational_kl_to_mixture(args, torch.from_numpy(w)).numpy()  # type: ignore[arg-type]
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    mi = w @ got
    assert np.all(mi > 1e-3) and np.all(mi < -(w * np.log(w)).sum() - 1e-3)  # strictly between 0 and H(w)


MIXTURE = SelectionConfig(mi_reference="query_mixture", kl_stride=2)


@pytest.fixture(scope="module")
def mixture_models() -> Path:
    """A tiny early-fusion folder whose fused graph compares the conditionals with their query mixture."""
    options = SelectGraphOptions(top_modes=MIXTURE.top_modes, kl_stride=MIXTURE.kl_stride, mi_reference="query_mixture")
    return cached_tiny_models("early", options)


def _without_graph(folder: Path, out: Path) -> Predictor:
    """The folder's model without its fused graph: `select` runs the staged fast path."""
    shutil.copytree(folder, out)
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["graphs"]["select"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    return Predictor.load(out)


def test_mixture_graph_equals_the_staged_mixture_estimate(mixture_models: Path, tmp_path: Path) -> None:
    pred = Predictor.load(mixture_models)
    assert pred.fused is not None and pred.fused.mi_reference == "query_mixture"
    staged_pred = _without_graph(mixture_models, tmp_path / "plain")
    for agents in (4, 12, TINY_MAX_AGENTS + 5):
        scene = synthetic_scene(agents, seed=agents + 7, num_invalid=1)
        fused = cbp_prio.select(scene, 4, predictor=pred, config=MIXTURE)
        staged = cbp_prio.select(scene, 4, predictor=staged_pred, config=MIXTURE)
        assert fused.timings_ms["fused"] > 0.0 and staged.timings_ms["fused"] == 0.0
        assert fused.selected_ids.tolist() == staged.selected_ids.tolist()
        for i, v in staged.scores.items():
            assert fused.scores[i] == pytest.approx(v, rel=2e-3, abs=5e-4), i
            assert v >= -1e-4  # the exact MI of the discrete query and the target: not negative
        np.testing.assert_allclose(fused.marginals.means, staged.marginals.means, atol=1e-4)
    paper = replace(MIXTURE, mi_reference="marginal")
    other = cbp_prio.select(synthetic_scene(9, seed=2), 4, predictor=pred, config=paper)
    assert other.timings_ms["fused"] == 0.0  # a graph of another reference is not used


def test_bench_json_has_the_documented_layout(predictor: Predictor) -> None:
    from cbp_prio.bench.select import bench_plans, bench_select, latency_json

    rows = bench_select({"onnxruntime": predictor}, [6], [2], repeats=2, warmup=1)
    assert rows[0]["onnxruntime_stages_ms"]["fused"] > 0.0
    doc = latency_json({"select": rows, "plans_onnxruntime": bench_plans(predictor, 4, 2, num_agents=6, budget=2)}, 4)
    assert set(doc) == {"cases", "predict_conditional", "model_version", "threads", "machine"}
    assert set(doc["cases"][0]) == {
        "agents",
        "budget",
        "ort_p50_ms",
        "ort_p99_ms",
        "torch_p50_ms",
        "torch_p99_ms",
        "stages_ms",
    }
    assert doc["cases"][0]["torch_p50_ms"] is None and doc["cases"][0]["ort_p50_ms"] > 0
    assert set(doc["predict_conditional"]) == {"plans_1_ms", "plans_4_ms"}
