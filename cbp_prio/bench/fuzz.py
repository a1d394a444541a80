"""``cbp-prio fuzz``: random and adversarial scenes through `Scene`, `select`, `predict_conditional`, `influence`.

Each example is drawn from one seed: a random scene around the origin (1 to 40 agents, 0 to 30
lanes, random validity, types, sizes and motion) and one *attack* from `ATTACKS` applied to it
(NaN/inf/huge values where valid or invalid, wrong shapes and dtypes, masked arrays, out-of-range
ids, huge or degenerate lanes, far or coincident agents, ...), then a random budget and strategy
and random candidate ego plans (sometimes hostile too). The contract checked:

- every failure is a `SceneError` (counted by kind: the stage and the field it names);
- every output is finite: selection scores, the selected agents' marginals, the conditional
  predictions given the plans and the plans' influence (KL) on every agent.

Anything else is counted as an other exception or a non-finite output, with the seed and attack
that reproduce it (`fuzz_example(seed, predictor)`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.config import FeatureConfig
from cbp_prio.gmm import TrajectoryGMM
from cbp_prio.io_utils import write_json_atomic
from cbp_prio.runtime import Predictor
from cbp_prio.scene import MAX_ABS_POSITION_M, MAX_SPEED_MPS, Scene, SceneError
from cbp_prio.selection import available_strategies, influence, predict_conditional, select

HELP: Final = "fuzz Scene, select, predict_conditional, influence with random and adversarial scenes; count failures"

Kwargs = dict[str, Any]
Attack = Callable[[Kwargs, np.random.Generator], None]
_AGENT_FIELDS: Final = ("history_xy", "history_heading", "history_velocity")


def random_scene_kwargs(rng: np.random.Generator, config: FeatureConfig) -> Kwargs:
    """Keyword arrays of a random valid scene around the origin (the model's H and dt).

    Args:
        rng: the random generator.
        config: the model's feature configuration (H, dt, P of the lanes are not tied to it).

    Returns:
        Arguments for ``Scene(**kwargs)`` with every optional field, A in [1, 40], L in [0, 30].
    """
    A = int(rng.integers(1, 41))
    H = config.history_steps
    F = int(rng.integers(1, config.future_steps + 11))
    L = int(rng.integers(0, 31))
    P = int(rng.integers(1, 21))
    start = rng.uniform(-80.0, 80.0, size=(A, 1, 2))
    velocity = rng.normal(0.0, 8.0, size=(A, 1, 2)) * np.ones((1, H, 1))
    t = (np.arange(H) - (H - 1)) * config.dt_s
    history_xy = start + velocity * t[None, :, None]
    heading = np.arctan2(velocity[..., 1], velocity[..., 0]) + rng.normal(0.0, 0.1, size=(A, H))
    valid = rng.random((A, H)) < 0.9
    valid[:, -1] |= rng.random(A) < 0.5
    ego = int(rng.integers(A))
    valid[ego, -1] = True
    tf = np.arange(1, F + 1) * config.dt_s
    future_xy = history_xy[:, -1:, :] + velocity[:, :1, :] * tf[None, :, None]
    lane_start = rng.uniform(-100.0, 100.0, size=(L, 1, 2))
    lane_dir = rng.normal(size=(L, 1, 2))
    lane_xy = lane_start + np.cumsum(lane_dir * rng.uniform(0.5, 10.0, size=(L, P, 1)), axis=1)
    return {
        "ids": rng.permutation(10 * A + 1)[:A].astype(np.int64),
        "types": rng.integers(1, 5, size=A).astype(np.int64),
        "history_xy": history_xy,
        "history_heading": heading,
        "history_velocity": velocity + rng.normal(0.0, 0.5, size=(A, H, 2)),
        "history_valid": valid,
        "size_lw": np.stack([rng.uniform(0.3, 15.0, A), rng.uniform(0.3, 3.0, A)], axis=-1),
        "ego_index": ego,
        "lane_xy": lane_xy,
        "lane_valid": rng.random((L, P)) < 0.95,
        "dt_s": config.dt_s,
        "future_xy": future_xy,
        "future_valid": rng.random((A, F)) < 0.9,
        "lane_tl_state": rng.integers(0, 4, size=L).astype(np.int64),
        "lane_is_intersection": rng.random(L) < 0.3,
        "id_names": np.array([f"agent-{i}" for i in range(A)]),
    }


def _valid_entry(kw: Kwargs, rng: np.random.Generator, name: str) -> tuple[int, ...]:
    """A random (agent/lane, step) index where the matching valid mask holds."""
    mask_name = {"lane_xy": "lane_valid", "future_xy": "future_valid"}.get(name, "history_valid")
    where = np.argwhere(np.asarray(kw[mask_name], dtype=bool))
    if where.size == 0:
        return (0, 0)
    return tuple(int(i) for i in where[rng.integers(len(where))])


def _set_valid(value: float, names: tuple[str, ...]) -> Attack:
    def attack(kw: Kwargs, rng: np.random.Generator) -> None:
        name = names[int(rng.integers(len(names)))]
        if kw[name].size == 0:
            return
        kw[name] = np.array(kw[name], dtype=np.float64)
        kw[name][_valid_entry(kw, rng, name)] = value

    return attack


def _set_invalid(kw: Kwargs, rng: np.random.Generator) -> None:
    """NaN, inf and 1e300 wherever a mask is false: never read, outputs must stay finite."""
    junk = [np.nan, np.inf, -np.inf, 1e300][int(rng.integers(4))]
    for name, mask in [(n, "history_valid") for n in _AGENT_FIELDS] + [
        ("lane_xy", "lane_valid"),
        ("future_xy", "future_valid"),
    ]:
        values = np.array(kw[name], dtype=np.float64)
        values[~np.asarray(kw[mask], dtype=bool)] = junk
        kw[name] = values


def _scale(name: str, factor: float) -> Attack:
    def attack(kw: Kwargs, rng: np.random.Generator) -> None:
        kw[name] = np.asarray(kw[name]) * factor

    return attack


def _shift_all(offset_m: float) -> Attack:
    def attack(kw: Kwargs, rng: np.random.Generator) -> None:
        for name in ("history_xy", "future_xy", "lane_xy"):
            kw[name] = np.asarray(kw[name]) + offset_m

    return attack


def _far_agent(distance_m: float) -> Attack:
    def attack(kw: Kwargs, rng: np.random.Generator) -> None:
        others = [a for a in range(len(kw["ids"])) if a != kw["ego_index"]]
        if others:
            a = others[int(rng.integers(len(others)))]
            kw["history_xy"] = np.array(kw["history_xy"])
            kw["history_xy"][a] += distance_m
            kw["history_valid"] = np.array(kw["history_valid"])
            kw["history_valid"][a, -1] = True

    return attack


def _coincident(kw: Kwargs, rng: np.random.Generator) -> None:
    """Every agent exactly on the ego, standing still, all valid."""
    ego = kw["ego_index"]
    kw["history_xy"] = np.broadcast_to(kw["history_xy"][ego, -1], kw["history_xy"].shape).copy()
    kw["history_velocity"] = np.zeros_like(kw["history_velocity"])
    kw["history_valid"] = np.ones_like(kw["history_valid"])


def _lanes(make: Callable[[np.random.Generator], tuple[np.ndarray, np.ndarray]]) -> Attack:
    def attack(kw: Kwargs, rng: np.random.Generator) -> None:
        xy, valid = make(rng)
        kw["lane_xy"], kw["lane_valid"] = xy, valid
        kw["lane_tl_state"] = np.zeros(xy.shape[0], np.int64)
        kw["lane_is_intersection"] = np.zeros(xy.shape[0], bool)

    return attack


def _replace(name: str, make: Callable[[Kwargs, np.random.Generator], Any]) -> Attack:
    def attack(kw: Kwargs, rng: np.random.Generator) -> None:
        kw[name] = make(kw, rng)

    return attack


def _many_agents(kw: Kwargs, rng: np.random.Generator) -> None:
    """300 agents: more than any model's agent cap (the nearest are kept, the rest dropped)."""
    extra = FeatureConfig(history_steps=kw["history_xy"].shape[1], dt_s=kw["dt_s"])
    big = random_scene_kwargs(rng, extra)
    reps = 300 // big["ids"].shape[0] + 1
    for name in ("types", "history_xy", "history_heading", "history_velocity", "history_valid", "size_lw"):
        kw[name] = np.concatenate([big[name]] * reps)[:300]
    kw["ids"] = np.arange(300, dtype=np.int64)
    kw["ego_index"] = 0
    kw["history_valid"][0, -1] = True
    for name in ("future_xy", "future_valid", "id_names"):
        kw[name] = None


ATTACKS: Final[Mapping[str, Attack]] = {
    "none": lambda kw, rng: None,
    "nan-where-valid": _set_valid(np.nan, (*_AGENT_FIELDS, "lane_xy", "future_xy")),
    "inf-where-valid": _set_valid(np.inf, (*_AGENT_FIELDS, "lane_xy", "future_xy")),
    "huge-where-valid": _set_valid(1e300, ("history_xy", "history_velocity", "lane_xy", "future_xy")),
    "junk-where-invalid": _set_invalid,
    "velocity-x1e30": _scale("history_velocity", 1e30),
    "velocity-at-cap": lambda kw, rng: kw.update(
        history_velocity=np.clip(kw["history_velocity"] * 1e3, -MAX_SPEED_MPS, MAX_SPEED_MPS)
    ),
    "position-1e8": _shift_all(1e8),
    "scene-far-from-origin": _shift_all(0.99 * MAX_ABS_POSITION_M),
    "agent-1e4-m-away": _far_agent(1e4),
    "agent-1e6-m-away": _far_agent(1e6),
    "coincident-agents": _coincident,
    "heading-1e12-rad": _scale("history_heading", 1e12),
    "size-tiny": _replace("size_lw", lambda kw, rng: np.full_like(kw["size_lw"], 1e-9)),
    "size-zero": _replace("size_lw", lambda kw, rng: np.zeros_like(kw["size_lw"])),
    "size-1km": _replace("size_lw", lambda kw, rng: np.full_like(kw["size_lw"], 1e3)),
    "ego-alone-now": lambda kw, rng: kw.update(history_valid=_only_ego_now(kw)),
    "ego-invalid-now": lambda kw, rng: kw.update(history_valid=_without_ego_now(kw)),
    "ego-index-out-of-range": lambda kw, rng: kw.update(ego_index=len(kw["ids"])),
    "ego-index-float": lambda kw, rng: kw.update(ego_index=float(kw["ego_index"])),
    "duplicate-ids": _replace("ids", lambda kw, rng: np.zeros_like(kw["ids"])),
    "ids-uint64-2**63": _replace("ids", lambda kw, rng: kw["ids"].astype(np.uint64) + np.uint64(2**63)),
    "ids-negative": _replace("ids", lambda kw, rng: -1 - kw["ids"]),
    "ids-float": _replace("ids", lambda kw, rng: kw["ids"].astype(np.float64)),
    "types-unknown": _replace("types", lambda kw, rng: kw["types"] + 7),
    "tl-state-unknown": _replace("lane_tl_state", lambda kw, rng: kw["lane_tl_state"] - 3),
    "valid-as-int": _replace("history_valid", lambda kw, rng: kw["history_valid"].astype(np.int64)),
    "float16": _replace("history_xy", lambda kw, rng: kw["history_xy"].astype(np.float16)),
    "float32": lambda kw, rng: kw.update(
        {n: np.asarray(kw[n], np.float32) for n in (*_AGENT_FIELDS, "size_lw", "lane_xy")}
    ),
    "python-lists": _replace("history_xy", lambda kw, rng: kw["history_xy"].tolist()),
    "masked-array": _replace("history_xy", lambda kw, rng: np.ma.masked_invalid(kw["history_xy"])),
    "object-array": _replace("size_lw", lambda kw, rng: kw["size_lw"].astype(object)),
    "shape-mismatch": _replace("history_heading", lambda kw, rng: kw["history_heading"][:, :-1]),
    "transposed-xy": _replace("history_xy", lambda kw, rng: np.swapaxes(kw["history_xy"], 0, 1)),
    "no-history": lambda kw, rng: kw.update({n: kw[n][:, :0] for n in (*_AGENT_FIELDS, "history_valid")}),
    "short-history": lambda kw, rng: kw.update({n: kw[n][:, -2:] for n in (*_AGENT_FIELDS, "history_valid")}),
    "long-history": lambda kw, rng: kw.update(
        {n: np.concatenate([kw[n]] * 3, axis=1) for n in (*_AGENT_FIELDS, "history_valid")}
    ),
    "dt-0.1": lambda kw, rng: kw.update(dt_s=0.1),
    "dt-nan": lambda kw, rng: kw.update(dt_s=float("nan")),
    "dt-negative": lambda kw, rng: kw.update(dt_s=-0.2),
    "future-only-mask": lambda kw, rng: kw.update(future_xy=None),
    "no-future": lambda kw, rng: kw.update(future_xy=None, future_valid=None),
    "id-names-wrong-length": _replace(
        "id_names", lambda kw, rng: kw["id_names"][:-1] if len(kw["id_names"]) > 1 else np.array(["a", "b"])
    ),
    "no-lanes": _lanes(lambda rng: (np.zeros((0, 16, 2)), np.zeros((0, 16), bool))),
    "lanes-of-0-points": _lanes(lambda rng: (np.zeros((3, 0, 2)), np.zeros((3, 0), bool))),
    "lanes-all-invalid": _lanes(lambda rng: (rng.normal(size=(5, 8, 2)), np.zeros((5, 8), bool))),
    "lane-one-point": _lanes(lambda rng: (rng.normal(size=(4, 1, 2)), np.ones((4, 1), bool))),
    "lane-repeated-point": _lanes(lambda rng: (np.ones((2, 20, 2)), np.ones((2, 20), bool))),
    "lane-2e7-m-long": _lanes(
        lambda rng: (np.array([[[-1.0, 0.0], [MAX_ABS_POSITION_M, 0.0]]]), np.ones((1, 2), bool))
    ),
    "lane-through-ego-sparse": _lanes(lambda rng: (np.array([[[-1e6, 1.0], [1e6, 1.0]]]), np.ones((1, 2), bool))),
    "lanes-5000": _lanes(lambda rng: (rng.uniform(-90, 90, size=(5000, 4, 2)), np.ones((5000, 4), bool))),
    "lanes-over-cap": _lanes(lambda rng: (np.zeros((60_000, 1, 2)), np.ones((60_000, 1), bool))),
    "lane-points-1e-9-apart": _lanes(
        lambda rng: (np.cumsum(np.full((3, 50, 2), 1e-9), axis=1), np.ones((3, 50), bool))
    ),
    "many-agents": _many_agents,
}
"""Attack name -> in-place edit of the scene's keyword arrays."""


def _only_ego_now(kw: Kwargs) -> np.ndarray:
    valid = np.array(kw["history_valid"], dtype=bool)
    valid[:, -1] = False
    valid[kw["ego_index"], -1] = True
    return valid


def _without_ego_now(kw: Kwargs) -> np.ndarray:
    valid = np.array(kw["history_valid"], dtype=bool)
    valid[kw["ego_index"], -1] = False
    return valid


PLAN_ATTACKS: Final[Mapping[str, Callable[[np.ndarray, np.random.Generator], Any]]] = {
    "plans": lambda plans, rng: plans,
    "plans-nan": lambda plans, rng: np.where(rng.random(plans.shape) < 0.05, np.nan, plans),
    "plans-1e300": lambda plans, rng: plans * 1e300,
    "plans-1e6-m-away": lambda plans, rng: plans + 1e6,
    "plans-wrong-steps": lambda plans, rng: plans[:, :-1],
    "plans-empty": lambda plans, rng: plans[:0],
    "plans-int": lambda plans, rng: plans.astype(np.int64),
}
"""Plan attack name -> hostile version of (P, F, 2) world-frame ego plans."""


@dataclass(frozen=True)
class Outcome:
    """What one fuzz example did.

    Attributes:
        seed: the example's seed (reproduce with `fuzz_example`).
        attack: the scene attack (`ATTACKS` key) and plan attack (`PLAN_ATTACKS` key), "scene+plan".
        status: ``"ok"``, ``"rejected"`` (a SceneError), ``"error"`` (any other exception) or
            ``"nonfinite"`` (an output with NaN or inf).
        kind: for rejections the stage and field (``"scene:history_xy"``); for errors the
            exception type; for non-finite outputs the output's name.
        message: the exception message (empty when ok).
        warnings: distinct RuntimeWarning messages numpy or onnxruntime emitted (overflow, invalid value, ...).
    """

    seed: int
    attack: str
    status: str
    kind: str = ""
    message: str = ""
    warnings: tuple[str, ...] = ()


def gmm_is_finite(gmm: TrajectoryGMM) -> bool:
    """Whether every number of a mixture is usable: finite fields and finite, positive sigmas.

    Args:
        gmm: any batch of mixtures.

    Returns:
        True when logits, means, log-sigmas, rho and ``exp(log_sigmas)`` are all finite and the
        sigmas positive.
    """
    fields_ok = all(
        bool(np.isfinite(np.asarray(getattr(gmm, n))).all()) for n in ("logits", "means", "log_sigmas", "rho")
    )
    with np.errstate(over="ignore", under="ignore"):
        sigmas = np.exp(np.asarray(gmm.log_sigmas, dtype=np.float64))
    return fields_ok and bool(np.isfinite(sigmas).all() and (sigmas > 0).all())


def _error_kind(stage: str, err: SceneError) -> str:
    head = str(err).split(":", 1)[0].strip()
    return f"{stage}:{head if head.isidentifier() else 'other'}"


def fuzz_example(seed: int, predictor: Predictor, attack: str | None = None, plan_attack: str | None = None) -> Outcome:
    """Run one random/adversarial example through Scene, select, predict_conditional and influence.

    Args:
        seed: the example's seed (scene, budget, strategy, plans and, unless given, the attacks
            all follow from it).
        predictor: the model.
        attack: a key of `ATTACKS` (None: drawn from the seed, "none" 15 % of the time).
        plan_attack: a key of `PLAN_ATTACKS` (None: drawn from the seed, "plans" 70 % of the time).

    Returns:
        The outcome, with the RuntimeWarnings raised on the way; never raises for a bad input
        (that is what is being measured).
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        outcome = _run_example(seed, predictor, attack, plan_attack)
    found = tuple(sorted({str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)}))
    return dataclasses.replace(outcome, warnings=found) if found else outcome


def _draw(rng: np.random.Generator, names: list[str], first_share: float) -> str:
    return names[0] if rng.random() < first_share else names[int(rng.integers(len(names)))]


def _run_example(seed: int, predictor: Predictor, attack: str | None, plan_attack: str | None) -> Outcome:
    rng = np.random.default_rng(seed)
    config = predictor.manifest.feature_config
    kw = random_scene_kwargs(rng, config)
    drawn, plan_drawn = _draw(rng, list(ATTACKS), 0.15), _draw(rng, list(PLAN_ATTACKS), 0.7)
    attack = drawn if attack is None else attack
    plan_attack = plan_drawn if plan_attack is None else plan_attack
    label = f"{attack}+{plan_attack}"
    stage = "scene"
    try:
        ATTACKS[attack](kw, rng)
        scene = Scene(**kw)
        stage = "select"
        budget = int(rng.integers(0, 12))
        strategies = available_strategies(predictor)
        strategy = strategies[int(rng.integers(len(strategies)))]
        sel = select(scene, budget, strategy=strategy, predictor=predictor, seed=seed)
        if not all(np.isfinite(v) for v in sel.scores.values()):
            return Outcome(seed, label, "nonfinite", "selection.scores")
        if not gmm_is_finite(sel.marginals):
            return Outcome(seed, label, "nonfinite", "selection.marginals")
        stage = "conditional"
        num_plans = int(rng.integers(1, 5))
        ego_now = scene.current_xy[scene.ego_index]
        steps = np.arange(1, predictor.future_steps + 1)[None, :, None] * scene.dt_s
        plans = ego_now + rng.normal(0.0, 10.0, size=(num_plans, 1, 2)) * steps
        hostile_plans = PLAN_ATTACKS[plan_attack](plans, rng)
        cond = predict_conditional(scene, sel, hostile_plans, predictor=predictor)
        if not gmm_is_finite(cond):
            return Outcome(seed, label, "nonfinite", "predict_conditional")
        stage = "influence"
        kl, _ = influence(scene, hostile_plans, predictor=predictor, seed=seed)
        if not np.isfinite(kl).all():
            return Outcome(seed, label, "nonfinite", "influence")
    except SceneError as err:
        return Outcome(seed, label, "rejected", _error_kind(stage, err), str(err))
    except Exception as err:  # noqa: BLE001  (counting every other exception is the point)
        return Outcome(seed, label, "error", f"{stage}:{type(err).__name__}", str(err)[:500])
    return Outcome(seed, label, "ok")


@dataclass
class FuzzReport:
    """Counts of a fuzz run.

    Attributes:
        examples: examples run.
        ok: examples whose every stage passed with finite outputs.
        rejections: SceneError count by kind (stage:field).
        errors: other exceptions (the first 20 outcomes).
        nonfinite: non-finite outputs (the first 20 outcomes).
        num_errors: count of other exceptions.
        num_nonfinite: count of non-finite outputs.
        attacks: examples per scene attack.
        num_warned: examples that raised at least one RuntimeWarning.
        warned: examples that raised a RuntimeWarning, by warning message.
        warned_examples: (attack, seed) of the first example per warning message.
    """

    examples: int = 0
    ok: int = 0
    rejections: Counter[str] = field(default_factory=Counter)
    errors: list[Outcome] = field(default_factory=list)
    nonfinite: list[Outcome] = field(default_factory=list)
    num_errors: int = 0
    num_nonfinite: int = 0
    attacks: Counter[str] = field(default_factory=Counter)
    num_warned: int = 0
    warned: Counter[str] = field(default_factory=Counter)
    warned_examples: dict[str, str] = field(default_factory=dict)

    def add(self, outcome: Outcome) -> None:
        """Count one outcome.

        Args:
            outcome: from `fuzz_example`.
        """
        self.examples += 1
        self.attacks[outcome.attack.split("+", 1)[0]] += 1
        self.num_warned += bool(outcome.warnings)
        for message in outcome.warnings:
            self.warned[message] += 1
            self.warned_examples.setdefault(message, f"{outcome.attack} seed {outcome.seed}")
        if outcome.status == "ok":
            self.ok += 1
        elif outcome.status == "rejected":
            self.rejections[outcome.kind] += 1
        elif outcome.status == "error":
            self.num_errors += 1
            if len(self.errors) < 20:
                self.errors.append(outcome)
        else:
            self.num_nonfinite += 1
            if len(self.nonfinite) < 20:
                self.nonfinite.append(outcome)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready counts (rejections sorted by count).

        Returns:
            The report as plain types.
        """
        return {
            "examples": self.examples,
            "ok": self.ok,
            "scene_error_rejections": sum(self.rejections.values()),
            "other_exceptions": self.num_errors,
            "nonfinite_outputs": self.num_nonfinite,
            "rejections_by_kind": dict(self.rejections.most_common()),
            "examples_with_runtime_warnings": self.num_warned,
            "runtime_warnings_by_message": dict(self.warned.most_common()),
            "first_example_per_warning": self.warned_examples,
            "examples_by_attack": dict(sorted(self.attacks.items())),
            "first_other_exceptions": [vars(o) for o in self.errors],
            "first_nonfinite_outputs": [vars(o) for o in self.nonfinite],
        }

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> FuzzReport:
        """Inverse of `to_dict` (to resume a run from its checkpoint).

        Args:
            d: a `to_dict` result (as read back from JSON).

        Returns:
            The report.
        """

        def outcomes(rows: list[dict[str, Any]]) -> list[Outcome]:
            return [Outcome(**{**row, "warnings": tuple(row.get("warnings", ()))}) for row in rows]

        return FuzzReport(
            examples=int(d["examples"]),
            ok=int(d["ok"]),
            rejections=Counter(d["rejections_by_kind"]),
            errors=outcomes(d["first_other_exceptions"]),
            nonfinite=outcomes(d["first_nonfinite_outputs"]),
            num_errors=int(d["other_exceptions"]),
            num_nonfinite=int(d["nonfinite_outputs"]),
            attacks=Counter(d["examples_by_attack"]),
            num_warned=int(d["examples_with_runtime_warnings"]),
            warned=Counter(d["runtime_warnings_by_message"]),
            warned_examples=dict(d["first_example_per_warning"]),
        )


def run_fuzz(
    predictor: Predictor,
    examples: int,
    first_seed: int = 0,
    progress: bool = False,
    resume_from: FuzzReport | None = None,
    checkpoint: Callable[[FuzzReport], None] | None = None,
    checkpoint_every: int = 500,
) -> FuzzReport:
    """Run ``examples`` fuzz examples with consecutive seeds.

    Args:
        predictor: the model.
        examples: how many examples in all.
        first_seed: seed of the first example (example i uses ``first_seed + i``).
        progress: show a progress bar on stderr (tqdm when installed).
        resume_from: counts of the first ``resume_from.examples`` examples of the same run; only
            the rest are run.
        checkpoint: called with the counts so far every ``checkpoint_every`` examples.
        checkpoint_every: examples between checkpoints.

    Returns:
        The counts.
    """
    report = FuzzReport() if resume_from is None else resume_from
    seeds: Any = range(first_seed + report.examples, first_seed + examples)
    if progress:
        try:
            from tqdm import tqdm

            seeds = tqdm(seeds, desc="fuzz", unit="scene", file=sys.stderr, initial=report.examples, total=examples)
        except ImportError:
            pass
    for seed in seeds:
        report.add(fuzz_example(seed, predictor))
        if checkpoint is not None and report.examples % checkpoint_every == 0:
            checkpoint(report)
    return report


def _resumable(path: Path | None, model_version: str, first_seed: int, examples: int) -> FuzzReport | None:
    """The counts of an unfinished run of the same model and seed at ``path`` (None: start afresh)."""
    if path is None or not path.is_file():
        return None
    try:
        saved = json.loads(path.read_text())
        same = saved.get("model_version") == model_version and saved.get("first_seed") == first_seed
        if not same or saved.get("complete", True) or int(saved["examples"]) > examples:
            return None
        return FuzzReport.from_dict(saved)
    except (ValueError, KeyError, TypeError, AttributeError):
        return None  # an unreadable checkpoint is ignored: the run starts afresh and overwrites it


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument("--examples", type=int, default=10_000, help="examples to run (default 10000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first example (example i: seed + i)")
    parser.add_argument("--models", default=None, help="models folder (default: the shipped model)")
    parser.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="OUT",
        help="write the counts as JSON to OUT (atomically, also every 500 examples; an unfinished OUT of the same "
        "model and seed is resumed)",
    )


def run(args: argparse.Namespace) -> int:
    """Fuzz and print the counts.

    Args:
        args: parsed arguments.

    Returns:
        0 when there were no other exceptions and no non-finite outputs, else 1.
    """
    if args.examples < 1:
        print("error: --examples must be >= 1", file=sys.stderr)
        return 2
    predictor = Predictor.load(args.models) if args.models else Predictor.default()

    def counts_of(report: FuzzReport, complete: bool) -> dict[str, Any]:
        return {
            **report.to_dict(),
            "model_version": predictor.model_version,
            "first_seed": args.seed,
            "complete": complete,
        }

    resume = _resumable(args.json, predictor.model_version, args.seed, args.examples)
    if resume is not None:
        print(f"resuming {args.json} after {resume.examples} examples", file=sys.stderr)

    def save(report: FuzzReport) -> None:
        write_json_atomic(args.json, counts_of(report, False))

    report = run_fuzz(
        predictor,
        args.examples,
        args.seed,
        progress=True,
        resume_from=resume,
        checkpoint=None if args.json is None else save,
    )
    if args.json is not None:
        write_json_atomic(args.json, counts_of(report, True))
    print(f"model {predictor.model_version}: {report.examples} examples, {report.ok} fully passed")
    print(f"SceneError rejections: {sum(report.rejections.values())}")
    for kind, n in report.rejections.most_common():
        print(f"  {n:6d}  {kind}")
    print(f"other exceptions: {report.num_errors}")
    for o in report.errors[:5]:
        print(f"  seed {o.seed} {o.attack}: {o.kind}: {o.message[:200]}")
    print(f"non-finite outputs: {report.num_nonfinite}")
    for o in report.nonfinite[:5]:
        print(f"  seed {o.seed} {o.attack}: {o.kind}")
    print(f"examples with a RuntimeWarning: {report.num_warned}")
    for message, n in report.warned.most_common():
        print(f"  {n:6d}  {message} (first: {report.warned_examples[message]})")
    return 0 if report.num_errors == 0 and report.num_nonfinite == 0 else 1
