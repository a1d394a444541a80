"""The fuzz harness (`cbp_prio.bench.fuzz`): hypothesis drives >= 500 random and adversarial scenes through
Scene + select + predict_conditional + influence with the committed tiny model; only SceneError, only finite outputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbp_prio.bench.fuzz import ATTACKS, PLAN_ATTACKS, FuzzReport, Outcome, fuzz_example, gmm_is_finite, run_fuzz
from cbp_prio.cli import main
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.runtime import Predictor

pytestmark = pytest.mark.runtime  # numpy + onnxruntime + hypothesis only: also runs in `make test-runtime`


@pytest.fixture(scope="module")
def predictor(tiny_model_dir: Path) -> Predictor:
    return Predictor.load(tiny_model_dir)


@settings(max_examples=500, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    attack=st.sampled_from(sorted(ATTACKS)),
    plan_attack=st.sampled_from(sorted(PLAN_ATTACKS)),
)
def test_only_scene_errors_and_finite_outputs(predictor: Predictor, seed: int, attack: str, plan_attack: str) -> None:
    outcome = fuzz_example(seed, predictor, attack, plan_attack)
    assert outcome.status in ("ok", "rejected"), outcome
    assert not outcome.warnings, outcome


# (scene attack, expected status, expected kind) for every seed: the attacks do attack, and what must pass passes
FIXED_OUTCOMES: list[tuple[str, str, str]] = [
    ("none", "ok", ""),
    ("junk-where-invalid", "ok", ""),  # NaN/inf/1e300 under a false mask are never read
    ("coincident-agents", "ok", ""),
    ("scene-far-from-origin", "ok", ""),
    ("lane-2e7-m-long", "ok", ""),
    ("many-agents", "ok", ""),
    ("ids-negative", "ok", ""),  # -1 is a valid id, not the MARGINAL marker
    ("velocity-x1e30", "rejected", "scene:history_velocity"),
    ("position-1e8", "rejected", "scene:history_xy"),
    ("masked-array", "rejected", "scene:history_xy"),
    ("ids-uint64-2**63", "rejected", "scene:ids"),
    ("lanes-of-0-points", "rejected", "scene:lane_xy"),
    ("lanes-over-cap", "rejected", "scene:lane_xy"),
    ("ego-invalid-now", "rejected", "scene:ego_index"),
    ("dt-0.1", "rejected", "select:dt_s"),
    ("short-history", "rejected", "select:history_xy"),
]


@pytest.mark.parametrize(("attack", "status", "kind"), FIXED_OUTCOMES, ids=[c[0] for c in FIXED_OUTCOMES])
def test_attack_outcomes_are_the_intended_ones(predictor: Predictor, attack: str, status: str, kind: str) -> None:
    for seed in range(3):
        outcome = fuzz_example(seed, predictor, attack, "plans")
        assert (outcome.status, outcome.kind) == (status, kind), outcome


@pytest.mark.parametrize(
    "plan_attack", ["plans-nan", "plans-1e300", "plans-1e6-m-away", "plans-wrong-steps", "plans-empty"]
)
def test_hostile_plans_are_rejected_by_predict_conditional(predictor: Predictor, plan_attack: str) -> None:
    outcome = fuzz_example(0, predictor, "none", plan_attack)
    assert (outcome.status, outcome.kind) == ("rejected", "conditional:ego_plans"), outcome


def test_gmm_check_flags_overflowing_sigmas() -> None:
    ok = TrajectoryGMM(np.zeros(2), np.zeros((2, 3, 2)), np.zeros((2, 3, 2)), np.zeros((2, 3)))
    assert gmm_is_finite(ok)
    huge = TrajectoryGMM(np.zeros(2), np.zeros((2, 3, 2)), np.full((2, 3, 2), 800.0), np.zeros((2, 3)))
    assert not gmm_is_finite(huge)  # exp(800) overflows: an unusable covariance


def test_report_counts_every_outcome() -> None:
    report = FuzzReport()
    for outcome in [
        Outcome(1, "none+plans", "ok"),
        Outcome(2, "dt-nan+plans", "rejected", "scene:dt_s", "dt_s: ..."),
        Outcome(3, "dt-nan+plans", "rejected", "scene:dt_s", "dt_s: ..."),
        Outcome(4, "none+plans", "error", "select:ValueError", "boom", ("overflow encountered in cast",)),
        Outcome(5, "none+plans", "nonfinite", "predict_conditional"),
    ]:
        report.add(outcome)
    d = report.to_dict()
    assert (d["examples"], d["ok"], d["scene_error_rejections"], d["other_exceptions"], d["nonfinite_outputs"]) == (
        5,
        1,
        2,
        1,
        1,
    )
    assert d["rejections_by_kind"] == {"scene:dt_s": 2}
    assert d["examples_by_attack"] == {"dt-nan": 2, "none": 3}
    assert d["examples_with_runtime_warnings"] == 1
    assert d["first_other_exceptions"][0]["seed"] == 4


def test_run_fuzz_is_deterministic(predictor: Predictor) -> None:
    a, b = run_fuzz(predictor, 25, first_seed=7).to_dict(), run_fuzz(predictor, 25, first_seed=7).to_dict()
    assert a == b
    assert a["examples"] == 25
    assert a["ok"] + a["scene_error_rejections"] + a["other_exceptions"] + a["nonfinite_outputs"] == 25


def test_fuzz_command_writes_the_counts(
    tiny_model_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "fuzz.json"
    assert main(["fuzz", "--examples", "30", "--models", str(tiny_model_dir), "--json", str(out)]) == 0
    counts = json.loads(out.read_text())
    assert counts["examples"] == 30 and counts["other_exceptions"] == 0 and counts["nonfinite_outputs"] == 0
    assert counts["model_version"] == Predictor.load(tiny_model_dir).model_version
    assert "SceneError rejections" in capsys.readouterr().out


def test_a_resumed_run_counts_like_an_uninterrupted_one(predictor: Predictor) -> None:
    whole = run_fuzz(predictor, 40, first_seed=3).to_dict()
    saved: list[dict[str, object]] = []
    first = run_fuzz(predictor, 20, first_seed=3, checkpoint=lambda r: saved.append(r.to_dict()), checkpoint_every=10)
    assert [d["examples"] for d in saved] == [10, 20]
    restored = FuzzReport.from_dict(json.loads(json.dumps(first.to_dict())))
    assert run_fuzz(predictor, 40, first_seed=3, resume_from=restored).to_dict() == whole


def test_fuzz_command_resumes_an_unfinished_json(
    tiny_model_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    predictor = Predictor.load(tiny_model_dir)
    out = tmp_path / "fuzz.json"
    partial = {**run_fuzz(predictor, 12, first_seed=5).to_dict(), "model_version": predictor.model_version}
    out.write_text(json.dumps({**partial, "first_seed": 5, "complete": False}))
    assert main(["fuzz", "--examples", "30", "--seed", "5", "--models", str(tiny_model_dir), "--json", str(out)]) == 0
    assert "resuming" in capsys.readouterr().err
    resumed = json.loads(out.read_text())
    assert resumed.pop("complete") is True
    fresh = {
        **run_fuzz(predictor, 30, first_seed=5).to_dict(),
        "model_version": predictor.model_version,
        "first_seed": 5,
    }
    assert resumed == fresh
