"""The cost model of selection: ``select`` + conditionals of the selected agents against predicting everyone.

A planner that scores P candidate plans needs each relevant agent's prediction given each plan. It can
predict every agent (encode the scene once, then one batched conditional call for all A-1 agents and P
plans) or select N agents first and predict only them (``select(scene, N)`` + ``predict_conditional``,
which reuses the selection's encoding). Selection pays where the second is cheaper; `cost_cases` times
both side by side, call by call interleaved on the same scene and plans, and `break_even` reads off the
scene size A at which they cost the same (linear interpolation of the ratio between measured sizes).

``all_agents_ms`` is the cheapest way to predict everyone the runtime offers: features, one encoder run
and one query-head call (`cbp_prio.runtime.Predictor.conditional`) with every kept agent as a row,
mapped to the world frame; no ranking, no marginals.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.scene import Scene


def candidate_plans(scene: Scene, num_plans: int, future_steps: int, seed: int = 0) -> NDArrayFloat:
    """(P, F, 2) world-frame constant-velocity ego plans from the ego's position (speeds ~ N(0, 5 m/s) per axis).

    Args:
        scene: the scene (its ego's current position is the plans' origin).
        num_plans: P.
        future_steps: F, the model's horizon.
        seed: seed of the velocities.

    Returns:
        The plans at the scene's dt.
    """
    rng = np.random.default_rng(seed)
    origin = np.asarray(scene.current_xy[scene.ego_index], dtype=np.float64)
    vel = rng.normal(0.0, 5.0, (num_plans, 1, 2))
    return origin + vel * (np.arange(1, future_steps + 1)[None, :, None] * scene.dt_s)


def _p50_ms(times_s: Sequence[float]) -> float:
    return float(np.median(np.asarray(times_s, dtype=np.float64)) * 1e3)


def cost_cases(
    predictor: Any,
    scenes: Mapping[str, Scene],
    plan_counts: Sequence[int],
    budget: int,
    strategies: Sequence[str],
    repeats: int,
    warmup: int = 3,
) -> list[dict[str, Any]]:
    """Time ``select`` + conditionals of the ``budget`` selected agents against conditionals of every agent.

    Args:
        predictor: a `cbp_prio.runtime.Predictor`.
        scenes: scenes by name.
        plan_counts: the P values timed.
        budget: N, agents selected.
        strategies: ``select`` strategies timed.
        repeats: timed calls of each variant.
        warmup: untimed calls of each.

    Returns:
        One case per (scene, P, strategy): ``scene``, ``agents`` (A), ``agents_kept``, ``plans`` (P),
        ``budget``, ``strategy``, ``select_ms`` (select alone, p50), ``select_and_conditionals_ms`` (select +
        `cbp_prio.predict_conditional`, p50), ``all_agents_ms`` (every kept agent's conditionals, p50),
        ``ratio`` (``select_and_conditionals_ms / all_agents_ms``; < 1: selection pays).

    Raises:
        ValueError: no strategies, no plan counts, or repeats < 1.
    """
    from cbp_prio.selection import predict_conditional, select

    if not strategies or not plan_counts or repeats < 1:
        raise ValueError("cost_cases needs strategies, plan counts and repeats >= 1")
    cases = []
    for name, scene in scenes.items():
        for num_plans in plan_counts:
            plans = candidate_plans(scene, num_plans, predictor.future_steps)
            sel_t: dict[str, list[float]] = {s: [] for s in strategies}
            both_t: dict[str, list[float]] = {s: [] for s in strategies}
            all_t: list[float] = []
            kept = 0
            for i in range(warmup + repeats):
                for s in strategies:
                    t0 = time.perf_counter()
                    sel = select(scene, budget, strategy=s, predictor=predictor)
                    t1 = time.perf_counter()
                    predict_conditional(scene, sel, plans, predictor=predictor)
                    t2 = time.perf_counter()
                    if i >= warmup:
                        sel_t[s].append(t1 - t0)
                        both_t[s].append(t2 - t0)
                t0 = time.perf_counter()
                enc = predictor.encode(scene)
                predictor.to_world(enc, predictor.conditional(
                    enc, 0, enc.frame.to_ego(plans), np.arange(1, enc.num_agents)))
                if i >= warmup:
                    all_t.append(time.perf_counter() - t0)
                kept = enc.num_agents
            all_ms = _p50_ms(all_t)
            for s in strategies:
                both = _p50_ms(both_t[s])
                cases.append({
                    "scene": name, "agents": scene.num_agents, "agents_kept": kept, "plans": num_plans,
                    "budget": budget, "strategy": s, "select_ms": _p50_ms(sel_t[s]),
                    "select_and_conditionals_ms": both, "all_agents_ms": all_ms, "ratio": both / all_ms,
                })
    return cases


def break_even(cases: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The scene size at which selection stops paying, per (strategy, P), from `cost_cases` rows.

    Args:
        cases: rows of `cost_cases` (several ``agents`` per strategy and P).

    Returns:
        Per (strategy, plans): ``agents_break_even`` (A where ``ratio`` crosses 1, linearly interpolated
        between the measured sizes; None where it does not cross in the measured range),
        ``pays_at_all_measured`` (ratio < 1 at every measured A), ``agents_measured``.
    """
    out = []
    keys = sorted({(c["strategy"], c["plans"]) for c in cases})
    for strategy, num_plans in keys:
        rows = sorted((c for c in cases if c["strategy"] == strategy and c["plans"] == num_plans),
                      key=lambda c: c["agents"])
        a = [float(c["agents"]) for c in rows]
        r = [float(c["ratio"]) for c in rows]
        crossing = None
        for k in range(len(rows) - 1):
            if (r[k] - 1.0) * (r[k + 1] - 1.0) <= 0.0 and r[k] != r[k + 1]:
                crossing = a[k] + (1.0 - r[k]) * (a[k + 1] - a[k]) / (r[k + 1] - r[k])
                break
        out.append({"strategy": strategy, "plans": num_plans, "agents_break_even": crossing,
                    "pays_at_all_measured": all(x < 1.0 for x in r), "agents_measured": [int(x) for x in a]})
    return out


def fit_cost_model(cases: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Least-squares linear cost model of `cost_cases` rows (one budget N), in milliseconds.

    - predicting everyone: ``all_agents_ms ≈ base + per_agent · A + per_row · (A − 1) · P``;
    - per strategy: ``select_ms ≈ base + per_agent · A``;
    - the selected agents' conditionals: ``select_and_conditionals_ms − select_ms ≈ base + per_row · N · P``.

    Args:
        cases: rows of `cost_cases` (at least three distinct (A, P) pairs).

    Returns:
        ``{"all_agents": {...}, "select": {strategy: {...}}, "conditionals": {...}}``, each with its
        coefficients [ms] and ``rms_ms``, the root-mean-square residual.
    """
    def lstsq(x: NDArrayFloat, y: NDArrayFloat, names: Sequence[str]) -> dict[str, float]:
        coef, *_ = np.linalg.lstsq(x, y, rcond=None)
        out = {n: float(c) for n, c in zip(names, coef, strict=True)}
        out["rms_ms"] = float(np.sqrt(np.mean((x @ coef - y) ** 2)))
        return out

    first: dict[tuple[int, int], Mapping[str, Any]] = {}
    for c in cases:
        first.setdefault((c["agents"], c["plans"]), c)
    rows = list(first.values())
    a = np.array([r["agents"] for r in rows], dtype=np.float64)
    p = np.array([r["plans"] for r in rows], dtype=np.float64)
    every = lstsq(np.stack([np.ones_like(a), a, (a - 1.0) * p], axis=1),
                  np.array([r["all_agents_ms"] for r in rows]), ("base", "per_agent", "per_row"))
    sel = {}
    for strategy in sorted({c["strategy"] for c in cases}):
        rs = [c for c in cases if c["strategy"] == strategy]
        x = np.array([[1.0, c["agents"]] for c in rs])
        sel[strategy] = lstsq(x, np.array([c["select_ms"] for c in rs]), ("base", "per_agent"))
    x = np.array([[1.0, min(c["budget"], c["agents"] - 1) * c["plans"]] for c in cases])
    cond = lstsq(x, np.array([c["select_and_conditionals_ms"] - c["select_ms"] for c in cases]),
                 ("base", "per_row"))
    return {"all_agents": every, "select": sel, "conditionals": cond}
