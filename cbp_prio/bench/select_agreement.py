"""``cbp-prio select-agreement``: does the fast `select` choose what the full-precision estimator chooses?

Over held-out scenes (every k-th scene of a data folder, so all shards and network kinds take
part) `select(scene, budget, strategy="mi")` runs with the fast default (`SelectionConfig()`: closed-form
variational KL, fused graph) and with the reference (`SelectionConfig.reference()`: stratified
control-variate estimate, 16 samples, all 40 steps). Per scene:

- top-``budget`` overlap: ``|fast ∩ reference| / |reference|`` of the selected ids;
- Spearman rank correlation of the two score vectors over all candidates (scenes with >= 3).

Two controls run on the same scenes so that the numbers can be read: the reference against itself
with another seed (its own sampling noise: no estimator can agree with it better than this on
average), and the ``distance`` strategy against the reference (a ranking that is not MI: the
metric must show it clearly worse). The issue's bar: mean overlap >= 95% and mean Spearman >= 0.98.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat
from cbp_prio.bench.select import load_average, machine_summary

HELP = "agreement of the fast select (fused graph, closed form KL) with the reference MI estimator"

OVERLAP_TARGET: Final = 0.95
SPEARMAN_TARGET: Final = 0.98
DEFAULT_REFERENCE_SAMPLES: Final = 16


def spearman(a: NDArrayFloat, b: NDArrayFloat) -> float:
    """Spearman rank correlation (average ranks for ties).

    Args:
        a: (C,) scores.
        b: (C,) scores, C >= 2.

    Returns:
        The correlation in [-1, 1]; 1.0 when both are constant (nothing to order), 0.0 when only one is.
    """
    ra, rb = _ranks(np.asarray(a, np.float64)), _ranks(np.asarray(b, np.float64))
    sa, sb = ra.std(), rb.std()
    if sa == 0.0 or sb == 0.0:
        return 1.0 if sa == sb else 0.0
    return float(np.mean((ra - ra.mean()) * (rb - rb.mean())) / (sa * sb))


def _ranks(x: NDArrayFloat) -> NDArrayFloat:
    order = np.argsort(x, kind="stable")
    ranks = np.empty(x.size, np.float64)
    ranks[order] = np.arange(x.size, dtype=np.float64)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return np.asarray(sums[inverse] / counts[inverse])


@dataclass(frozen=True)
class Agreement:
    """Agreement of one selection rule with the reference over scenes.

    Attributes:
        name: the rule.
        scenes: scenes compared.
        overlap_mean: mean top-budget overlap.
        overlap_min: worst scene.
        full_overlap_share: share of scenes with the same selected set.
        spearman_mean: mean Spearman of the scores (scenes with >= 3 candidates).
        spearman_min: worst scene.
    """

    name: str
    scenes: int
    overlap_mean: float
    overlap_min: float
    full_overlap_share: float
    spearman_mean: float
    spearman_min: float


def _summary(name: str, overlaps: list[float], rhos: list[float]) -> Agreement:
    ov = np.asarray(overlaps)
    rho = np.asarray(rhos) if rhos else np.ones(1)
    return Agreement(
        name=name,
        scenes=int(ov.size),
        overlap_mean=float(ov.mean()),
        overlap_min=float(ov.min()),
        full_overlap_share=float(np.mean(ov == 1.0)),
        spearman_mean=float(rho.mean()),
        spearman_min=float(rho.min()),
    )


def fused_config(predictor: Any) -> Any:
    """The `SelectionConfig` whose fast path runs a predictor's fused graph (its top modes, KL stride, MI reference).

    Args:
        predictor: `cbp_prio.runtime.Predictor`.

    Returns:
        The default config with the graph's ``top_modes``, ``kl_stride`` and ``mi_reference`` (the
        default config when the predictor has no fused graph).
    """
    from dataclasses import replace

    from cbp_prio.selection import SelectionConfig

    graph = predictor.fused
    if graph is None:
        return SelectionConfig()
    return replace(
        SelectionConfig(), top_modes=graph.top_modes, kl_stride=graph.kl_stride, mi_reference=graph.mi_reference
    )


def _select_with(scene: Any, budget: int, predictor: Any, config: Any) -> Any:
    from cbp_prio.selection import select

    return select(scene, budget, strategy="mi", predictor=predictor, config=config)


def agreement(
    scenes: Iterable[Any],
    predictor: Any,
    budget: int = 8,
    progress: Callable[[int], None] | None = None,
    variants: Mapping[str, Any] | None = None,
    reference_samples: int = DEFAULT_REFERENCE_SAMPLES,
) -> dict[str, Any]:
    """Compare the fast default of `select` (and two controls) with the reference estimator.

    The reference is `SelectionConfig.reference` with the MI reference of the predictor's fast path
    (the same quantity, estimated with ``reference_samples`` samples over all steps and the paper's 6 modes).

    Args:
        scenes: held-out `cbp_prio.Scene`s (scenes with fewer than 2 candidates are skipped).
        predictor: `cbp_prio.runtime.Predictor` (with the fused graph for the fused path).
        budget: agents selected.
        progress: called with 1 after each scene.
        variants: name -> predictor of other fast paths (e.g. fused graphs with fewer query modes or
            a KL stride, `fused_config`), compared with the same reference on the same scenes; their
            graphs must use the predictor's MI reference.
        reference_samples: samples per KL of the reference (16: `SelectionConfig.reference`). With the
            query-mixture reference MI values are small and 16 samples leave the reference's own noise
            (``reference_seed_1``) above the fast path's error; more samples show what the fast path
            agrees with.

    Returns:
        ``{"fast": Agreement, "reference_seed_1": ..., "distance": ..., <variant>: ..., "fused": bool,
        "timings_ms": {...}}`` as JSON-ready dicts; ``timings_ms`` has the median ``total`` of the
        fast, variant and reference calls (wall clock, whatever else the machine runs).

    Raises:
        ValueError: a variant named like a rule, or one with another MI reference, or no usable scene.
    """
    from dataclasses import replace

    from cbp_prio.selection import SelectionConfig, select

    fast_cfg = fused_config(predictor)
    ref_cfg = replace(SelectionConfig.reference(), mi_reference=fast_cfg.mi_reference, num_samples=reference_samples)
    rules: dict[str, Callable[[Any], Any]] = {
        "fast": lambda s: select(s, budget, strategy="mi", predictor=predictor, config=fast_cfg),
        "reference_seed_1": lambda s: select(s, budget, strategy="mi", predictor=predictor, config=ref_cfg, seed=1),
        "distance": lambda s: select(s, budget, predictor=predictor, strategy="distance"),
    }
    for name, other in (variants or {}).items():
        other_cfg = fused_config(other)
        if name in rules:
            raise ValueError(f"agreement: variant name {name!r} is taken")
        if other_cfg.mi_reference != fast_cfg.mi_reference:
            raise ValueError(f"agreement: variant {name!r} uses another MI reference than the predictor's fast path")
        rules[name] = partial(_select_with, budget=budget, predictor=other, config=other_cfg)
    overlaps: dict[str, list[float]] = {k: [] for k in rules}
    rhos: dict[str, list[float]] = {k: [] for k in rules}
    timed = ("fast", *(variants or {}))
    totals: dict[str, list[float]] = {k: [] for k in (*timed, "reference")}
    fused = False
    for scene in scenes:
        ref = select(scene, budget, strategy="mi", predictor=predictor, config=ref_cfg, seed=0)
        ids = sorted(ref.scores)
        if len(ids) >= 2:
            ref_set = set(ref.selected_ids.tolist())
            ref_scores = np.array([ref.scores[i] for i in ids])
            totals["reference"].append(ref.timings_ms["total"])
            for name, rule in rules.items():
                sel = rule(scene)
                overlaps[name].append(len(ref_set & set(sel.selected_ids.tolist())) / len(ref_set))
                if len(ids) >= 3:
                    rhos[name].append(spearman(np.array([sel.scores[i] for i in ids]), ref_scores))
                if name in timed:
                    totals[name].append(sel.timings_ms["total"])
                if name == "fast":
                    fused = fused or sel.timings_ms["fused"] > 0.0
        if progress is not None:
            progress(1)
    if not overlaps["fast"]:
        raise ValueError("agreement: no scene with at least 2 candidates")
    out: dict[str, Any] = {k: vars(_summary(k, overlaps[k], rhos[k])) for k in rules}
    out["variants"] = list(variants or {})
    out["mi_reference"] = fast_cfg.mi_reference
    out["reference_samples"] = reference_samples
    out["fused"] = fused
    out["budget"] = budget
    out["timings_ms"] = {k: float(np.median(v)) for k, v in totals.items()}
    return out


def held_out_scenes(data_dir: str | Path, count: int) -> list[Any]:
    """Every k-th scene of a data folder, k = total // count, so every shard contributes.

    Args:
        data_dir: a generated data folder (``index.json`` + shards).
        count: scenes wanted (fewer if the folder holds fewer).

    Returns:
        The scenes.
    """
    from cbp_prio.sources.shards import iter_scenes, load_index

    total = sum(int(s["num_scenes"]) for s in load_index(data_dir)["shards"])
    step = max(1, total // max(1, count))
    return [s for i, s in enumerate(iter_scenes(data_dir)) if i % step == 0][:count]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    parser.add_argument("--data", default="data/test", help="held-out data folder (default: data/test)")
    parser.add_argument("--scenes", type=int, default=500, help="scenes compared (every k-th of the folder)")
    parser.add_argument("--budget", type=int, default=8)
    parser.add_argument("--models", default=None, help="models folder (default: the shipped model)")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--reference-samples", type=int, default=DEFAULT_REFERENCE_SAMPLES,
                        help="samples per KL of the reference estimator (default 16, the issue's)")
    parser.add_argument("--variants", nargs="*", default=[], metavar="DIR",
                        help="other models folders whose fused graphs (top modes, KL stride) are compared too")
    parser.add_argument("--json", dest="json_out", default=None, help="also write the results here")


def _table(result: Mapping[str, Any]) -> str:
    lines = [
        "| rule vs reference | scenes | top-k overlap mean | min | same set | Spearman mean | min |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in ("fast", *result.get("variants", []), "reference_seed_1", "distance"):
        a = result[name]
        lines.append(
            f"| {name} | {a['scenes']} | {a['overlap_mean']:.4f} | {a['overlap_min']:.3f} | "
            f"{a['full_overlap_share']:.3f} | {a['spearman_mean']:.4f} | {a['spearman_min']:.3f} |"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the comparison and print a table (and optionally write JSON).

    Args:
        args: parsed arguments.

    Returns:
        0 when the fast path meets both targets, 1 otherwise.
    """
    from tqdm import tqdm

    from cbp_prio.io_utils import write_json_atomic
    from cbp_prio.runtime import Predictor

    predictor = (
        Predictor.load(args.models, threads=args.threads) if args.models else Predictor.default(threads=args.threads)
    )
    variants = {}
    for folder in args.variants:
        other = Predictor.load(folder, threads=args.threads)
        cfg = fused_config(other)
        variants[f"{Path(folder).name} (top {cfg.top_modes}, KL stride {cfg.kl_stride})"] = other
    if args.reference_samples < 1:
        raise SystemExit("--reference-samples must be >= 1")
    scenes = held_out_scenes(args.data, args.scenes)
    machine = machine_summary()
    t0 = time.perf_counter()
    with tqdm(total=len(scenes), desc="agreement") as bar:
        result = agreement(scenes, predictor, args.budget, progress=bar.update, variants=variants,
                           reference_samples=args.reference_samples)
    result["data"] = str(args.data)
    result["model_version"] = predictor.model_version
    result["wall_s"] = time.perf_counter() - t0
    machine["loadavg_after"] = load_average()
    result["machine"] = machine
    result["loadavg"] = machine["loadavg_after"]
    print(_table(result))
    for name in result["variants"]:
        v = result[name]
        passed = v["overlap_mean"] >= OVERLAP_TARGET and v["spearman_mean"] >= SPEARMAN_TARGET
        print(f"{name}: {'PASS' if passed else 'FAIL'}; median select total {result['timings_ms'][name]:.2f} ms")
    fast = result["fast"]
    ok = fast["overlap_mean"] >= OVERLAP_TARGET and fast["spearman_mean"] >= SPEARMAN_TARGET
    print(
        f"fast path ({'fused graph' if result['fused'] else 'staged calls'}): "
        f"overlap {fast['overlap_mean']:.4f} (target >= {OVERLAP_TARGET}), "
        f"Spearman {fast['spearman_mean']:.4f} (target >= {SPEARMAN_TARGET}): {'PASS' if ok else 'FAIL'}; "
        f"median select total fast {result['timings_ms']['fast']:.2f} ms, "
        f"reference {result['timings_ms']['reference']:.2f} ms (load {result['loadavg']})"
    )
    if args.json_out:
        write_json_atomic(args.json_out, result)
    return 0 if ok else 1
