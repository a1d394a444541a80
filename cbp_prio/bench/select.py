"""``cbp-prio bench-select``: `cbp_prio.select` latency, onnxruntime vs the same weights in torch eager.

Everything is measured side by side in one run (interleaved, same scenes, same thread count), so
the printed ratios hold even on a busy machine where absolute times drift:

- ``select`` p50/p99 at A = 16, 64, 128 agents and budget 4, 8, 16, onnxruntime and torch eager;
- the stage breakdown of ``select`` (encode, ego marginal, conditionals, MI, final) on onnxruntime;
- ``predict_conditional`` with 32 candidate plans vs one plan;
- ``--memory``: RSS after 100 and after 10,000 ``select`` calls.

torch is imported only for the torch-eager side (``--no-torch`` skips it); the runtime measured on
the onnxruntime side never imports it. Scenes come from `synthetic_scene`, a numpy-only generator of
straight-road scenes also used by the export's verification and the tests.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cbp_prio.config import FeatureConfig
from cbp_prio.scene import Scene

HELP = "benchmark select(): onnxruntime vs torch eager, stage profile, plan batching, memory"

_LANE_SPACING_M = 3.5
_LANE_POINTS = 20
_LANE_LENGTH_M = 180.0


def synthetic_scene(
    num_agents: int,
    num_lanes: int | None = None,
    seed: int = 0,
    config: FeatureConfig | None = None,
    num_invalid: int = 0,
    radius_m: float = 70.0,
) -> Scene:
    """A random straight-road scene: parallel and crossing lanes, agents driving along them.

    The ego drives along +x at the origin (it is not at index 0, to exercise id mapping); other
    agents are spread over the lanes within ``radius_m`` with constant-velocity histories, about 10%
    pedestrians walking off-lane. Some agents miss early history steps.

    Args:
        num_agents: A, agents including the ego (>= 1).
        num_lanes: L lane polylines (default: 8); 0 gives a scene without map.
        seed: random seed.
        config: supplies H, F and dt (default `FeatureConfig()`).
        num_invalid: agents (not the ego) that are not observed at the current step.
        radius_m: agents are placed within this distance of the ego along the lanes.

    Returns:
        The scene, with a constant-velocity ground-truth future of F steps.
    """
    config = FeatureConfig() if config is None else config
    rng = np.random.default_rng(seed)
    A = int(num_agents)
    L = 8 if num_lanes is None else int(num_lanes)
    H, F, dt = config.history_steps, config.future_steps, config.dt_s
    half = (L + 1) // 2
    lanes = []
    for k in range(L):
        s = np.linspace(-_LANE_LENGTH_M / 2, _LANE_LENGTH_M / 2, _LANE_POINTS)
        if k < half:  # parallel to the ego's lane, alternating sides
            off = _LANE_SPACING_M * ((k + 1) // 2) * (1 if k % 2 else -1)
            lanes.append(np.stack([s, np.full_like(s, off)], axis=-1))
        else:  # crossing road ahead of the ego
            off = 25.0 + _LANE_SPACING_M * (k - half)
            lanes.append(np.stack([np.full_like(s, off), s], axis=-1))
    lane_xy = np.stack(lanes) if lanes else np.zeros((0, _LANE_POINTS, 2))

    ego = A // 2
    pos = np.zeros((A, 2))
    heading = np.zeros(A)
    speed = rng.uniform(0.0, 14.0, A)
    types = np.ones(A, dtype=np.int64)
    for i in range(A):
        if i == ego:
            speed[i] = rng.uniform(6.0, 12.0)
            continue
        u = rng.uniform(-radius_m, radius_m)
        if L and rng.random() < 0.9:
            lane = lanes[int(rng.integers(L))]
            horizontal = lane[0, 1] == lane[-1, 1]
            direction = 1.0 if rng.random() < 0.8 else -1.0
            if horizontal:
                pos[i] = (u, lane[0, 1])
                heading[i] = 0.0 if direction > 0 else np.pi
            else:
                pos[i] = (lane[0, 0], u)
                heading[i] = np.pi / 2 if direction > 0 else -np.pi / 2
        else:
            pos[i] = rng.uniform(-radius_m, radius_m, 2)
            heading[i] = rng.uniform(-np.pi, np.pi)
            types[i] = 2
            speed[i] = rng.uniform(0.0, 2.0)
    vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    t_hist = (np.arange(H) - (H - 1)) * dt
    t_fut = np.arange(1, F + 1) * dt
    history_xy = pos[:, None] + vel[:, None] * t_hist[None, :, None] + rng.normal(0.0, 0.05, (A, H, 2))
    history_xy[:, -1] = pos
    history_valid = np.ones((A, H), dtype=bool)
    late = rng.random(A) < 0.15
    late[ego] = False
    history_valid[late, : max(1, H // 2)] = False
    others = np.array([i for i in range(A) if i != ego], dtype=np.int64)
    invalid = rng.choice(others, size=min(int(num_invalid), others.size), replace=False) if others.size else others
    history_valid[invalid, -1] = False
    history = {
        "xy": history_xy,
        "heading": np.repeat(heading[:, None], H, axis=1),
        "velocity": np.repeat(vel[:, None], H, axis=1),
    }
    for v in history.values():
        v[~history_valid] = np.nan
    size = np.where((types == 2)[:, None], [[0.6, 0.6]], [[4.6, 1.9]]) * rng.uniform(0.9, 1.1, (A, 1))
    future_xy = pos[:, None] + vel[:, None] * t_fut[None, :, None]
    return Scene(
        ids=(np.arange(A, dtype=np.int64) * 7 + 3),
        types=types,
        history_xy=history["xy"],
        history_heading=history["heading"],
        history_velocity=history["velocity"],
        history_valid=history_valid,
        size_lw=size,
        ego_index=ego,
        lane_xy=lane_xy,
        lane_valid=np.ones(lane_xy.shape[:2], dtype=bool),
        dt_s=float(dt),
        future_xy=future_xy,
        future_valid=np.ones((A, F), dtype=bool),
    )


# ---------------------------------------------------------------------- torch eager side
class _TorchGraph:
    """A torch callable behind the `cbp_prio.runtime.GraphSession` interface."""

    def __init__(self, fn: Callable[..., Any], input_names: Sequence[str]) -> None:
        self._fn = fn
        self._inputs = tuple(input_names)

    def run(self, output_names: Sequence[str] | None, input_feed: Mapping[str, Any]) -> list[Any]:
        import torch

        with torch.inference_mode():
            out = self._fn(*(torch.from_numpy(np.ascontiguousarray(input_feed[k])) for k in self._inputs))
        outs = out if isinstance(out, tuple) else (out,)
        return [o.numpy() for o in outs]


def torch_predictor(checkpoint: str | os.PathLike[str], manifest: Mapping[str, Any]) -> Any:
    """A `cbp_prio.runtime.Predictor` running the checkpoint's weights in torch eager mode.

    Args:
        checkpoint: ``model.pt`` the graphs were exported from.
        manifest: the models folder's manifest (feature config, K, D).

    Returns:
        The predictor (same features, same selection code; only the graphs run in torch).
    """
    from cbp_prio.features import ENCODER_INPUTS
    from cbp_prio.model.train import load_model
    from cbp_prio.runtime import QUERY_HEAD_INPUTS, Predictor

    model, _, _ = load_model(checkpoint)

    def head(*args: Any) -> tuple[Any, ...]:
        refined, _ = model.query_head(*args, with_first=False)  # type: ignore[misc]
        return refined.logits, refined.means, refined.log_sigmas, refined.rho

    return Predictor(
        dict(manifest, model_version=str(manifest.get("model_version", "")) + "+torch"),
        _TorchGraph(model.encode, ENCODER_INPUTS),
        _TorchGraph(head, QUERY_HEAD_INPUTS),
    )


# ---------------------------------------------------------------------- measurement helpers
def _percentiles(times_s: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(times_s) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def rss_mb() -> float:
    """Resident set size of this process [MB] (Linux ``/proc``; peak RSS elsewhere).

    Returns:
        The RSS in MiB.
    """
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


MODEL_STAGES = ("encode", "ego_marginal", "conditionals", "final")
"""Stages of `Selection.timings_ms` that run graphs (``encode`` also builds the numpy features)."""


def bench_select(
    predictors: Mapping[str, Any],
    agents: Sequence[int],
    budgets: Sequence[int],
    repeats: int,
    strategy: str = "mi",
    warmup: int = 5,
) -> list[dict[str, Any]]:
    """``select`` latency per (A, budget) for each predictor, interleaved call by call.

    Args:
        predictors: name -> predictor (e.g. ``{"onnxruntime": ..., "torch": ...}``).
        agents: scene sizes A.
        budgets: budgets.
        repeats: timed calls per predictor and case.
        strategy: selection strategy.
        warmup: untimed calls per predictor and case.

    Returns:
        One row per case: A, budget, ``<name>_p50_ms``, ``<name>_p99_ms``, ``<name>_model_p50_ms``
        (median of the graph stages `MODEL_STAGES`) and ``<name>_stages_ms`` (median per stage).
    """
    from cbp_prio.selection import select

    rows = []
    for A in agents:
        scene = synthetic_scene(A, seed=1000 + A)
        for budget in budgets:
            times: dict[str, list[float]] = {k: [] for k in predictors}
            stages: dict[str, list[Mapping[str, float]]] = {k: [] for k in predictors}
            for _ in range(warmup):
                for p in predictors.values():
                    select(scene, budget, strategy=strategy, predictor=p)
            for _ in range(repeats):
                for name, p in predictors.items():
                    t0 = time.perf_counter()
                    sel = select(scene, budget, strategy=strategy, predictor=p)
                    times[name].append(time.perf_counter() - t0)
                    stages[name].append(sel.timings_ms)
            row: dict[str, Any] = {"A": A, "budget": budget}
            for name, ts in times.items():
                row[f"{name}_p50_ms"], row[f"{name}_p99_ms"] = _percentiles(ts)
                st = stages[name]
                row[f"{name}_stages_ms"] = {k: float(np.median([s[k] for s in st])) for k in st[0]}
                row[f"{name}_model_p50_ms"] = float(np.median([sum(s[k] for k in MODEL_STAGES) for s in st]))
            rows.append(row)
    return rows


def bench_plans(
    predictor: Any, num_plans: int, repeats: int, num_agents: int = 64, budget: int = 8
) -> dict[str, float]:
    """``predict_conditional`` with ``num_plans`` plans vs one plan, interleaved.

    Measured twice: reusing the encoding of the `select` call on the same scene object (the planner
    loop: select, then predict_conditional), and on a copy of the scene (encoder runs again).

    Args:
        predictor: the predictor.
        num_plans: P of the batched call.
        repeats: timed calls of each.
        num_agents: A of the scene.
        budget: agents selected.

    Returns:
        p50 [ms] of one plan and of ``num_plans`` plans, and their ratio, for both variants
        (keys ``cached_*`` and ``fresh_*``).
    """
    from cbp_prio.selection import predict_conditional, select

    scene = synthetic_scene(num_agents, seed=7)
    copy = Scene(**scene.to_arrays())
    sel = select(scene, budget, predictor=predictor)
    F = predictor.future_steps
    origin = scene.current_xy[scene.ego_index]
    rng = np.random.default_rng(0)
    vel = rng.normal(0.0, 5.0, (num_plans, 1, 2))
    plans = origin + vel * (np.arange(1, F + 1)[None, :, None] * scene.dt_s)
    out: dict[str, float] = {"plans": num_plans}
    for variant, sc in (("cached", scene), ("fresh", copy)):
        one: list[float] = []
        many: list[float] = []
        for i in range(repeats + 3):
            t0 = time.perf_counter()
            predict_conditional(sc, sel, plans[:1], predictor=predictor)
            t1 = time.perf_counter()
            predict_conditional(sc, sel, plans, predictor=predictor)
            t2 = time.perf_counter()
            if i >= 3:
                one.append(t1 - t0)
                many.append(t2 - t1)
        p1, pn = _percentiles(one)[0], _percentiles(many)[0]
        out.update({f"{variant}_one_plan_p50_ms": p1, f"{variant}_many_plans_p50_ms": pn, f"{variant}_ratio": pn / p1})
    return out


def bench_memory(predictor: Any, calls: int, num_agents: int = 64, budget: int = 8) -> dict[str, float]:
    """RSS after 100 ``select`` calls and after ``calls`` calls (several scenes, round robin).

    Args:
        predictor: the predictor.
        calls: total calls (>= 100).
        num_agents: A of the scenes.
        budget: budget.

    Returns:
        ``rss_100_mb``, ``rss_end_mb``, ``growth_mb`` and ``calls``.
    """
    from cbp_prio.selection import select

    scenes = [synthetic_scene(num_agents, seed=s) for s in range(8)]
    try:
        from tqdm import tqdm

        bar: Any = tqdm(total=calls, desc="memory", smoothing=0.05)
    except ImportError:
        bar = None
    rss_100 = 0.0
    for i in range(calls):
        select(scenes[i % len(scenes)], budget, predictor=predictor, seed=i)
        if i + 1 == 100:
            rss_100 = rss_mb()
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    end = rss_mb()
    return {"calls": calls, "rss_100_mb": rss_100, "rss_end_mb": end, "growth_mb": end - rss_100}


# ---------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument("--models", default=None, help="models folder (default: the shipped models/)")
    parser.add_argument("--checkpoint", default=None, help="torch checkpoint (default: <models>/model.pt)")
    parser.add_argument("--agents", type=int, nargs="+", default=[16, 64, 128])
    parser.add_argument("--budgets", type=int, nargs="+", default=[4, 8, 16])
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per case and backend")
    parser.add_argument("--threads", type=int, default=1, help="threads of onnxruntime and torch")
    parser.add_argument("--strategy", default="mi")
    parser.add_argument("--plans", type=int, default=32, help="plans of the batched predict_conditional case")
    parser.add_argument("--no-torch", action="store_true", help="skip the torch-eager side")
    parser.add_argument("--memory", action="store_true", help="only the RSS check (--calls select calls)")
    parser.add_argument("--calls", type=int, default=10_000, help="select calls of --memory")
    parser.add_argument("--json", dest="json_out", default=None, help="also write the results here")


def _table(rows: Sequence[Mapping[str, Any]], names: Sequence[str]) -> str:
    cols = ["A", "budget"]
    for n in names:
        cols += [f"{n} p50 ms", f"{n} p99 ms"]
    if len(names) > 1:
        cols += [f"{names[1]}/{names[0]} p50", f"graph stages {names[0]} / {names[1]} ms", "graph-stage ratio"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = [str(r["A"]), str(r["budget"])]
        for n in names:
            cells += [f"{r[f'{n}_p50_ms']:.2f}", f"{r[f'{n}_p99_ms']:.2f}"]
        if len(names) > 1:
            a, b = names[0], names[1]
            cells.append(f"{r[f'{b}_p50_ms'] / r[f'{a}_p50_ms']:.2f}x")
            cells.append(f"{r[f'{a}_model_p50_ms']:.2f} / {r[f'{b}_model_p50_ms']:.2f}")
            cells.append(f"{r[f'{b}_model_p50_ms'] / r[f'{a}_model_p50_ms']:.2f}x")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print markdown tables (and optionally write JSON).

    Args:
        args: parsed arguments.

    Returns:
        Exit code.
    """
    from cbp_prio.io_utils import write_json_atomic
    from cbp_prio.runtime import CHECKPOINT_FILE, Predictor, default_models_dir

    models = Path(args.models) if args.models else default_models_dir()
    ort_pred = Predictor.load(models, threads=args.threads)
    result: dict[str, Any] = {
        "models": str(models),
        "model_version": ort_pred.model_version,
        "threads": args.threads,
        "strategy": args.strategy,
    }
    if args.memory:
        result["memory"] = bench_memory(ort_pred, max(100, args.calls))
        m = result["memory"]
        print(
            f"RSS after 100 calls {m['rss_100_mb']:.1f} MB, "
            f"after {m['calls']} calls {m['rss_end_mb']:.1f} MB "
            f"(growth {m['growth_mb']:+.1f} MB)"
        )
    else:
        predictors: dict[str, Any] = {"onnxruntime": ort_pred}
        if not args.no_torch:
            import torch

            torch.set_num_threads(max(1, args.threads))
            ckpt = Path(args.checkpoint) if args.checkpoint else models / CHECKPOINT_FILE
            predictors["torch"] = torch_predictor(ckpt, ort_pred.manifest)
        rows = bench_select(predictors, args.agents, args.budgets, args.repeats, strategy=args.strategy)
        result["select"] = rows
        print(
            f"select(strategy={args.strategy!r}), {args.threads} thread(s), {args.repeats} calls per cell, "
            f"model {ort_pred.model_version}"
        )
        print(_table(rows, list(predictors)))
        for name in predictors:
            print(f"\n{name} stage medians (ms):")
            keys = list(rows[0][f"{name}_stages_ms"])
            print("| A | budget | " + " | ".join(keys) + " |")
            print("|" + "---|" * (len(keys) + 2))
            for r in rows:
                st = r[f"{name}_stages_ms"]
                print(f"| {r['A']} | {r['budget']} | " + " | ".join(f"{st[k]:.2f}" for k in keys) + " |")
        for name, p in predictors.items():
            pl = bench_plans(p, args.plans, args.repeats)
            result[f"plans_{name}"] = pl
            for v in ("cached", "fresh"):
                print(
                    f"predict_conditional [{name}, {v} encoding]: 1 plan {pl[f'{v}_one_plan_p50_ms']:.2f} ms, "
                    f"{args.plans} plans {pl[f'{v}_many_plans_p50_ms']:.2f} ms p50 -> {pl[f'{v}_ratio']:.2f}x"
                )
    if args.json_out:
        write_json_atomic(args.json_out, result)
    return 0
