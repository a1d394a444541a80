"""``cbp-prio bench-select``: `cbp_prio.select` latency, onnxruntime vs the same weights in torch eager.

Everything is measured side by side in one run (interleaved, same scenes, same thread count), so
the printed ratios hold even on a busy machine where absolute times drift:

- ``select`` p50/p99 at A = 16, 64, 128 agents and budget 4, 8, 16, onnxruntime and torch eager;
- the stage breakdown of ``select`` (encode, ego marginal, conditionals, MI, final) on onnxruntime;
- ``predict_conditional`` with 32 candidate plans vs one plan;
- ``--memory``: RSS after 100 and after 10,000 ``select`` calls;
- ``--lanes N``: instead, ``select`` on realistic maps (`bench_cases`): a synthetic city grid with at
  least N lane pieces within the model's lane radius at each ``--agents``
  (`cbp_prio.sources.synthetic.urban_scene`) and the AV2 fixture scene when found
  (`find_av2_fixture`), every strategy of ``--strategies`` beside the default one, with the stage split
  (features, graph, final) and the load average of each case;
- ``--cost``: instead, the cost model (`cbp_prio.bench.cost`): ``select`` + conditionals of the selected
  agents against conditionals of every agent, per scene size and plan count, with the break-even size.

The torch-eager side is a hook: ``--torch-adapter MODULE`` names a module with
``torch_predictor(checkpoint, reference, threads) -> Predictor`` (the reference is the onnxruntime
predictor of the same models folder), imported only when it runs. The default, `DEFAULT_TORCH_ADAPTER`,
is the repository's ``export/torch_eager.py``: importable from a checkout's root with torch installed
(``python -m cbp_prio.cli bench-select``, or ``PYTHONPATH=.``), not from an installed wheel, which has
neither ``export/`` nor the checkpoint. Where the default adapter, torch or the checkpoint is missing,
the torch-eager columns are skipped with a note and onnxruntime runs alone; an adapter named with
``--torch-adapter`` that cannot run is an error; ``--no-torch`` skips the side without a note. This
module and the runtime it measures never load torch. Scenes come from
`cbp_prio.sources.synthetic.synthetic_scene`, numpy-only straight-road scenes.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import platform
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cbp_prio.scene import Scene
from cbp_prio.sources.synthetic import synthetic_scene

HELP = "time select() on synthetic scenes: onnxruntime vs torch eager, stage profile, plan batching, memory"

DEFAULT_TORCH_ADAPTER = "export.torch_eager"
"""Module of the torch-eager predictor used unless ``--torch-adapter`` names another (repository ``export/``)."""


# ---------------------------------------------------------------------- measurement helpers
def percentiles_ms(times_s: Sequence[float]) -> tuple[float, float]:
    """p50 and p99 [ms] of durations given in seconds."""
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


def bench_scene(num_agents: int) -> Scene:
    """The synthetic scene `bench_select` times at ``num_agents`` agents (seed 1000 + A)."""
    return synthetic_scene(num_agents, seed=1000 + num_agents)


MODEL_STAGES = ("encode", "fused", "ego_marginal", "conditionals", "final")
"""Stages of `Selection.timings_ms` that run graphs (the numpy features are ``features``, not counted)."""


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
        scene = bench_scene(A)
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
                row[f"{name}_p50_ms"], row[f"{name}_p99_ms"] = percentiles_ms(ts)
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
        p1, pn = percentiles_ms(one)[0], percentiles_ms(many)[0]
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
    parser.add_argument(
        "--torch-adapter",
        default=None,
        metavar="MODULE",
        help="module with torch_predictor(checkpoint, reference, threads) for the torch-eager side (default: "
        f"{DEFAULT_TORCH_ADAPTER}, from a checkout's root; skipped with a note where it, torch or the checkpoint "
        "is missing)",
    )
    parser.add_argument("--memory", action="store_true", help="only the RSS check (--calls select calls)")
    parser.add_argument("--calls", type=int, default=10_000, help="select calls of --memory")
    parser.add_argument("--json", dest="json_out", default=None, help="also write the results here")
    parser.add_argument("--lanes", type=int, default=None, metavar="N",
                        help="time realistic maps instead: a synthetic city grid with >= N lane pieces within the "
                        "model's lane radius at each --agents, and the AV2 fixture scene when found")
    parser.add_argument("--strategies", default=None, metavar="S1,S2",
                        help="with --lanes: strategies timed side by side (the default strategy always is)")
    parser.add_argument("--cost", action="store_true",
                        help="instead, the cost model: select + conditionals of the --budgets[0] selected agents "
                        "against conditionals of every agent, for each --cost-plans, on the map scenes "
                        "(--lanes, default 250) at each --agents, with the break-even scene size")
    parser.add_argument("--cost-plans", type=int, nargs="+", default=[8, 32], metavar="P",
                        help="with --cost: the plan counts timed")
    parser.add_argument("--av2", default=None, metavar="DIR",
                        help=f"with --lanes: the AV2 scenario folder (default: {AV2_FIXTURE} under the working "
                        "folder or the repository, skipped when absent)")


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


def torch_side(adapter: str | None, checkpoint: Path) -> tuple[Any, str | None]:
    """The torch-eager adapter's ``torch_predictor``, or why the torch-eager side cannot run.

    Args:
        adapter: the module named by ``--torch-adapter`` (None: `DEFAULT_TORCH_ADAPTER`).
        checkpoint: the torch checkpoint the adapter would load.

    Returns:
        ``(torch_predictor, None)``, or ``(None, reason)`` when the default adapter, torch or the
        checkpoint is missing.

    Raises:
        SystemExit: a module named with ``--torch-adapter`` cannot run (the reason is in the message).
    """
    name = adapter or DEFAULT_TORCH_ADAPTER
    fn, reason = None, None
    if not checkpoint.is_file():
        reason = f"no checkpoint {checkpoint} (pass --checkpoint)"
    else:
        try:
            fn = getattr(importlib.import_module(name), "torch_predictor", None)
            reason = None if fn is not None else f"{name} has no torch_predictor"
        except ImportError as e:
            reason = f"{name} cannot be imported ({e}): it needs torch and, for the default, a checkout's root"
    if reason is not None and adapter is not None:
        raise SystemExit(f"bench-select: --torch-adapter {adapter}: {reason}")
    return fn, reason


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
        "machine": machine_summary(),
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
            ckpt = Path(args.checkpoint) if args.checkpoint else models / CHECKPOINT_FILE
            torch_predictor, skipped = torch_side(args.torch_adapter, ckpt)
            if skipped is not None:
                print(f"note: torch-eager columns skipped: {skipped}; onnxruntime only", file=sys.stderr)
            else:
                predictors["torch"] = torch_predictor(ckpt, ort_pred, threads=args.threads)
        if args.cost:
            return _run_cost_cases(args, ort_pred, result)
        if args.lanes is not None:
            return _run_map_cases(args, predictors, result)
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
    result["machine"]["loadavg_after"] = load_average()
    print(f"load average {result['machine']['loadavg_before']} before, {result['machine']['loadavg_after']} after")
    if args.json_out:
        write_json_atomic(args.json_out, result if args.memory else latency_json(result, args.plans))
    return 0


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (NaN where the platform has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return [math.nan] * 3


def machine_summary() -> dict[str, Any]:
    """What a timing needs beside it: CPU model, logical CPUs, load average now (``loadavg_before``)."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            names = [ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return {"cpu": cpu, "logical_cpus": os.cpu_count(), "loadavg_before": load_average()}


def latency_json(result: Mapping[str, Any], plans: int) -> dict[str, Any]:
    """The ``--json`` document of a latency run (the layout of ``reports/runtime/bench_select.json``).

    Args:
        result: what `run` measured (``select`` rows, ``plans_<backend>`` dicts).
        plans: P of the batched ``predict_conditional`` case.

    Returns:
        ``{"cases": [{"agents", "budget", "ort_p50_ms", "ort_p99_ms", "torch_p50_ms", "torch_p99_ms",
        "stages_ms"}], "predict_conditional": {"plans_1_ms", "plans_<P>_ms"}, "model_version", "threads",
        "machine": {"cpu", "logical_cpus", "loadavg_before", "loadavg_after"}}``: onnxruntime stage
        medians, torch values None when the torch side did not run, plans timed on the cached encoding.
    """
    cases = []
    for r in result["select"]:
        cases.append(
            {
                "agents": r["A"],
                "budget": r["budget"],
                "ort_p50_ms": r["onnxruntime_p50_ms"],
                "ort_p99_ms": r["onnxruntime_p99_ms"],
                "torch_p50_ms": r.get("torch_p50_ms"),
                "torch_p99_ms": r.get("torch_p99_ms"),
                "stages_ms": r["onnxruntime_stages_ms"],
            }
        )
    pl = result["plans_onnxruntime"]
    return {
        "cases": cases,
        "predict_conditional": {
            "plans_1_ms": pl["cached_one_plan_p50_ms"],
            f"plans_{plans}_ms": pl["cached_many_plans_p50_ms"],
        },
        "model_version": result.get("model_version"),
        "threads": result.get("threads"),
        "machine": result.get("machine"),
    }


# ---------------------------------------------------------------------- cases on realistic maps
AV2_FIXTURE = Path("..") / "shared" / "fixtures" / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
"""The Argoverse 2 fixture scenario, relative to the repository root or the working folder (beside the repo)."""
GRAPH_STAGES = ("encode", "fused", "ego_marginal", "conditionals")
"""Stages of `Selection.timings_ms` summed into a map case's ``stages_ms["graph"]`` (the graph runs before
the final marginal)."""


def find_av2_fixture(given: str | os.PathLike[str] | None = None) -> Path | None:
    """The AV2 scenario folder of the map cases.

    Args:
        given: a folder named on the command line (``--av2``), used as is.

    Returns:
        ``given``, else `AV2_FIXTURE` under the working folder or the repository root (the folder above
        the ``cbp_prio`` package) where it holds a scenario, else None.
    """
    if given is not None:
        return Path(given)
    repo = Path(__file__).resolve().parents[2]
    for base in (Path.cwd(), repo):
        folder = base / AV2_FIXTURE
        if any(folder.glob("scenario_*.parquet")):
            return folder
    return None


def map_scenes(
    agents: Sequence[int], lanes: int, config: Any, av2_dir: Path | None = None
) -> tuple[dict[str, Scene], list[str]]:
    """The scenes of the map cases: the synthetic city grid at each A, and the AV2 scenario when given.

    Args:
        agents: scene sizes A of the city-grid scenes.
        lanes: lane pieces each city-grid scene has within the model's lane radius, at least.
        config: the model's `cbp_prio.config.FeatureConfig`.
        av2_dir: an AV2 scenario folder (`find_av2_fixture`), or None.

    Returns:
        Scenes by name (``urban-A<A>``, ``av2``) and notes on scenes that could not be loaded.
    """
    from cbp_prio.sources.synthetic import urban_scene

    scenes = {f"urban-A{A}": urban_scene(A, min_lane_pieces=lanes, seed=2000 + A, config=config) for A in agents}
    notes = []
    if av2_dir is not None:
        try:
            from cbp_prio.sources.av2 import load_scenario

            scenes["av2"] = load_scenario(av2_dir, config)
        except (ImportError, OSError, ValueError) as e:
            notes.append(f"AV2 scenario {av2_dir} skipped: {e}")
    return scenes, notes


def busy_note(machine: Mapping[str, Any]) -> str | None:
    """A warning when other work competed for the CPUs during a run (1-min load >= half the logical CPUs).

    Args:
        machine: `machine_summary` with ``loadavg_after`` added.

    Returns:
        The note, or None on a quiet machine (or where the platform has no load average).
    """
    cpus = machine.get("logical_cpus") or 1
    load = max(machine.get("loadavg_before", [0.0])[0], machine.get("loadavg_after", [0.0])[0])
    if not load >= 0.5 * cpus:  # NaN where there is no load average: no note
        return None
    return (f"measured on a busy machine (1-min load average up to {load:.2f} on {cpus} logical CPUs): absolute "
            "times are inflated and noisy; compare the ratios of one run")


def _prefix(backend: str) -> str:
    return "ort" if backend == "onnxruntime" else backend


def bench_cases(
    predictors: Mapping[str, Any],
    scenes: Mapping[str, Scene],
    budgets: Sequence[int],
    strategies: Sequence[str],
    repeats: int,
    warmup: int = 3,
) -> list[dict[str, Any]]:
    """``select`` latency per (scene, budget, strategy), strategies and backends interleaved call by call.

    Args:
        predictors: backend name -> predictor (``onnxruntime`` first: its stages are the case's).
        scenes: scenes by name (`map_scenes`).
        budgets: budgets.
        strategies: strategies timed side by side.
        repeats: timed calls per backend, strategy and case.
        warmup: untimed calls of each.

    Returns:
        One case per (scene, budget, strategy): ``scene``, ``agents`` (A of the scene), ``agents_kept``,
        ``lanes`` (lane pieces within the lane radius, `cbp_prio.features.near_lane_pieces`),
        ``lanes_kept``, ``budget``, ``strategy``, ``<backend>_p50_ms`` / ``_p99_ms`` (``ort`` for
        onnxruntime), ``stages_ms`` (onnxruntime medians: ``features``, ``graph`` = `GRAPH_STAGES`,
        ``final``, ``total``), ``timings_ms`` (median of every `Selection.timings_ms` key) and
        ``loadavg`` (`load_average` when the case ended).
    """
    from cbp_prio.features import near_lane_pieces
    from cbp_prio.selection import select

    first = next(iter(predictors.values()))
    cases = []
    for name, scene in scenes.items():
        feats = first.features(scene)
        shape = {
            "scene": name,
            "agents": scene.num_agents,
            "agents_kept": feats.num_agents,
            "lanes": near_lane_pieces(scene, first.feature_config),
            "lanes_kept": int(feats.lane_points.shape[0]),
        }
        for budget in budgets:
            runs = [(s, b, p) for s in strategies for b, p in predictors.items()]
            times: dict[tuple[str, str], list[float]] = {(s, b): [] for s, b, _ in runs}
            stages: dict[str, list[Mapping[str, float]]] = {s: [] for s in strategies}
            for i in range(warmup + repeats):
                for strategy, backend, p in runs:
                    t0 = time.perf_counter()
                    sel = select(scene, budget, strategy=strategy, predictor=p)
                    elapsed = time.perf_counter() - t0
                    if i >= warmup:
                        times[(strategy, backend)].append(elapsed)
                        if p is first:
                            stages[strategy].append(sel.timings_ms)
            for strategy in strategies:
                st = stages[strategy]
                case: dict[str, Any] = {**shape, "budget": budget, "strategy": strategy}
                for backend in predictors:
                    p50, p99 = percentiles_ms(times[(strategy, backend)])
                    case[f"{_prefix(backend)}_p50_ms"], case[f"{_prefix(backend)}_p99_ms"] = p50, p99
                case["stages_ms"] = {
                    "features": float(np.median([s["features"] for s in st])),
                    "graph": float(np.median([sum(s[k] for k in GRAPH_STAGES) for s in st])),
                    "final": float(np.median([s["final"] for s in st])),
                    "total": float(np.median([s["total"] for s in st])),
                }
                case["timings_ms"] = {k: float(np.median([s[k] for s in st])) for k in st[0]}
                case["loadavg"] = load_average()
                cases.append(case)
    return cases


def _strategies(args: argparse.Namespace, predictor: Any) -> list[str]:
    """The predictor's default strategy, ``--strategy`` and ``--strategies`` (comma-separated), each once, in that
    order."""
    from cbp_prio.selection import STRATEGIES, default_strategy

    named = [s.strip() for s in (args.strategies or "").split(",") if s.strip()]
    out = list(dict.fromkeys([default_strategy(predictor), args.strategy, *named]))
    unknown = [s for s in out if s not in STRATEGIES]
    if unknown:
        raise SystemExit(f"bench-select: unknown strategies {unknown}; known: {sorted(STRATEGIES)}")
    return out


def _end_of_run(result: dict[str, Any], notes: list[str]) -> None:
    """Record and print the load average after a run; add the busy-machine note to ``notes`` where it applies."""
    result["machine"]["loadavg_after"] = load_average()
    print(f"load average {result['machine']['loadavg_before']} before, {result['machine']['loadavg_after']} after")
    busy = busy_note(result["machine"])
    if busy is not None:
        notes.append(busy)
        print(f"note: {busy}")


def _run_map_cases(args: argparse.Namespace, predictors: Mapping[str, Any], result: dict[str, Any]) -> int:
    """`run` with ``--lanes``: the map cases, printed as a table and written as ``{"cases": [...], ...}``."""
    from cbp_prio.io_utils import write_json_atomic

    first = next(iter(predictors.values()))
    strategies = _strategies(args, first)
    av2 = find_av2_fixture(args.av2)
    scenes, notes = map_scenes(args.agents, args.lanes, first.feature_config, av2)
    if av2 is None:
        notes.append(f"no AV2 scenario (looked for {AV2_FIXTURE} under the working folder and the repo; pass --av2)")
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    cases = bench_cases(predictors, scenes, args.budgets, strategies, args.repeats)
    base = {(c["scene"], c["budget"]): c["ort_p50_ms"] for c in cases if c["strategy"] == strategies[0]}
    print(
        f"select on realistic maps, {args.threads} thread(s), {args.repeats} calls per cell, strategies and backends "
        f"interleaved, model {first.model_version}; ratio: p50 / {strategies[0]!r} p50 in the same run"
    )
    cols = ["scene", "agents", "lanes", "kept", "budget", "strategy", "ort p50 ms", "ort p99 ms", "ratio",
            "features ms", "graph ms", "final ms"] + [f"{_prefix(b)} p50 ms" for b in list(predictors)[1:]]
    print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols))
    for c in cases:
        st = c["stages_ms"]
        cells = [c["scene"], str(c["agents"]), str(c["lanes"]), f"{c['agents_kept']} / {c['lanes_kept']}",
                 str(c["budget"]), c["strategy"], f"{c['ort_p50_ms']:.2f}", f"{c['ort_p99_ms']:.2f}",
                 f"{c['ort_p50_ms'] / base[(c['scene'], c['budget'])]:.2f}x", f"{st['features']:.2f}",
                 f"{st['graph']:.2f}", f"{st['final']:.2f}"]
        cells += [f"{c[f'{_prefix(b)}_p50_ms']:.2f}" for b in list(predictors)[1:]]
        print("| " + " | ".join(cells) + " |")
    _end_of_run(result, notes)
    if args.json_out:
        doc = {
            "cases": cases,
            "strategies": strategies,
            "repeats": args.repeats,
            "notes": notes,
            **{k: result.get(k) for k in ("model_version", "threads", "machine")},
        }
        write_json_atomic(args.json_out, doc)
    return 0


def _run_cost_cases(args: argparse.Namespace, predictor: Any, result: dict[str, Any]) -> int:
    """`run` with ``--cost``: `cbp_prio.bench.cost.cost_cases` on the map scenes, a table, the break-even points."""
    from cbp_prio.bench.cost import break_even, cost_cases, fit_cost_model
    from cbp_prio.io_utils import write_json_atomic

    strategies = _strategies(args, predictor)
    av2 = find_av2_fixture(args.av2)
    lanes = 250 if args.lanes is None else args.lanes
    scenes, notes = map_scenes(args.agents, lanes, predictor.feature_config, av2)
    budget = args.budgets[0]
    cases = cost_cases(predictor, scenes, args.cost_plans, budget, strategies, args.repeats)
    urban = [c for c in cases if c["scene"] != "av2"]
    even = break_even(urban)
    model = fit_cost_model(urban)
    print(f"cost model, onnxruntime, {args.threads} thread(s), {args.repeats} calls per cell interleaved, budget "
          f"{budget}, model {predictor.model_version}; all agents = encode + one conditional call for every agent")
    cols = ["scene", "agents", "plans", "strategy", "select ms", "select + conditionals ms", "all agents ms", "ratio"]
    print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols))
    for c in cases:
        print(f"| {c['scene']} | {c['agents']} | {c['plans']} | {c['strategy']} | {c['select_ms']:.2f} | "
              f"{c['select_and_conditionals_ms']:.2f} | {c['all_agents_ms']:.2f} | {c['ratio']:.2f} |")
    for b in even:
        where = ("pays at every measured A" if b["pays_at_all_measured"] else
                 f"break-even at A = {b['agents_break_even']:.1f}" if b["agents_break_even"] is not None else
                 "does not pay at any measured A")
        print(f"{b['strategy']}, {b['plans']} plans: {where} (measured A = {b['agents_measured']})")
    ev, co = model["all_agents"], model["conditionals"]
    print(f"fit [ms]: everyone ≈ {ev['base']:.2f} + {ev['per_agent']:.3f}·A + {ev['per_row']:.4f}·(A−1)·P "
          f"(rms {ev['rms_ms']:.2f}); conditionals of the selected ≈ {co['base']:.2f} + {co['per_row']:.4f}·N·P "
          f"(rms {co['rms_ms']:.2f}); select ≈ " + ", ".join(
              f"{s} {m['base']:.2f} + {m['per_agent']:.3f}·A (rms {m['rms_ms']:.2f})"
              for s, m in model["select"].items()))
    _end_of_run(result, notes)
    if args.json_out:
        write_json_atomic(args.json_out, {
            "cases": cases, "break_even": even, "cost_model_ms": model, "budget": budget, "strategies": strategies,
            "lanes": lanes,
            "repeats": args.repeats, "notes": notes,
            **{k: result.get(k) for k in ("model_version", "threads", "machine")}})
    return 0
