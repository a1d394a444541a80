"""``python -m export.width_latency``: would a narrower network make `select` fast? ``select`` latency by width.

Builds the given checkpoint's architecture with random weights at other ``hidden`` widths (every MLP,
attention block and decoder of the encoder and the query head, and the agent embedding), exports each
with `export.onnx_export.export_model` (fused select graph included, no verification: the weights are
random) into a temporary folder, and times `cbp_prio.select` (budget 8, one onnxruntime thread) on
the same synthetic scenes for the checkpoint's own exported folder and every width, interleaved call
by call so that load and frequency drift affect all alike. A random-weight export at the checkpoint's
own width is the control: it must time like the trained model, else the weights' values matter and
the widths are not comparable. Pin it to one core (``taskset -c 1``) and run it alone; the load
average before and after is in the JSON.

Needs torch (the ``train`` extra).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any


def width_latency(
    models: str | Path,
    widths: Sequence[int],
    agents: Sequence[int] = (64, 128),
    budget: int = 8,
    repeats: int = 200,
    warmup: int = 20,
    seed: int = 0,
) -> dict[str, Any]:
    """Median and p99 ``select`` latency of a models folder and of random-weight exports at other widths.

    Args:
        models: a models folder with ``model.pt`` and its exported graphs (e.g. the shipped model).
        widths: ``hidden`` widths to build with random weights (include the folder's own as the control).
        agents: scene sizes A.
        budget: ``select`` budget.
        repeats: timed calls per model and size (after ``warmup``).
        warmup: untimed calls per model and size first.
        seed: torch seed of the random weights.

    Returns:
        ``{"models", "model_version", "hidden", "parameters": {name: n}, "cases": {A: {name: {"p50_ms",
        "p99_ms"}}}, "loadavg_before", "loadavg_after"}``; names are ``"trained"`` and ``"random_h<W>"``.

    Raises:
        ValueError: no widths, a width not positive or not divisible by the attention heads, or
            ``repeats`` < 1.
    """
    import torch

    import cbp_prio
    from cbp_prio.bench.select import load_average, percentiles_ms
    from cbp_prio.model.checkpoint import load_model
    from cbp_prio.model.network import CBPModel
    from cbp_prio.runtime import Predictor
    from cbp_prio.sources.synthetic import synthetic_scene
    from export.onnx_export import export_model

    trained, config, _ = load_model(models)
    heads = config.model.heads
    if not widths or any(w <= 0 or w % heads for w in widths):
        raise ValueError(f"widths must be positive multiples of the {heads} attention heads, got {list(widths)}")
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    predictors = {"trained": Predictor.load(models, threads=1)}
    parameters = {"trained": sum(p.numel() for p in trained.parameters())}
    with tempfile.TemporaryDirectory() as tmp:
        for w in widths:
            torch.manual_seed(seed)
            cfg = replace(config, model=replace(config.model, hidden=int(w)))
            model = CBPModel(cfg.model, cfg.features)
            folder = Path(tmp) / f"h{w}"
            folder.mkdir()
            torch.save({"config": cfg.to_dict(), "model": model.state_dict(), "meta": {"random_weights": True}},
                       folder / "model.pt")
            export_model(folder / "model.pt", folder / "models", verify=False)
            predictors[f"random_h{w}"] = Predictor.load(folder / "models", threads=1)
            parameters[f"random_h{w}"] = sum(p.numel() for p in model.parameters())
        before = load_average()
        cases: dict[str, dict[str, dict[str, float]]] = {}
        for a in agents:
            scene = synthetic_scene(int(a), seed=1000 + int(a))
            times: dict[str, list[float]] = {n: [] for n in predictors}
            for r in range(warmup + repeats):
                for name, pred in predictors.items():
                    t0 = time.perf_counter()
                    cbp_prio.select(scene, budget, predictor=pred)
                    dt = time.perf_counter() - t0
                    if r >= warmup:
                        times[name].append(dt)
            cases[str(a)] = {}
            for name, t in times.items():
                p50, p99 = percentiles_ms(t)
                cases[str(a)][name] = {"p50_ms": p50, "p99_ms": p99}
    return {
        "models": str(models),
        "model_version": predictors["trained"].model_version,
        "hidden": config.model.hidden,
        "parameters": parameters,
        "budget": budget,
        "repeats": repeats,
        "cases": cases,
        "loadavg_before": before,
        "loadavg_after": load_average(),
    }


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = argparse.ArgumentParser(prog="python -m export.width_latency", description=__doc__.splitlines()[0])
    p.add_argument("--models", default="cbp_prio/shipped_model", help="models folder with model.pt and its graphs")
    p.add_argument("--widths", type=int, nargs="+", default=[96, 64, 48], help="hidden widths (random weights)")
    p.add_argument("--agents", type=int, nargs="+", default=[64, 128])
    p.add_argument("--budget", type=int, default=8)
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--json", type=Path, default=None, help="also write the result here")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run `width_latency` and print a table (and the JSON with ``--json``).

    Args:
        argv: arguments without the program name.

    Returns:
        Exit code.
    """
    args = build_parser().parse_args(argv)
    res = width_latency(args.models, args.widths, args.agents, args.budget, args.repeats)
    names = list(res["parameters"])
    print(f"select p50 / p99 ms, budget {res['budget']}, one thread, interleaved; load {res['loadavg_before']} -> "
          f"{res['loadavg_after']}")
    print(f"{'model':14s} {'params':>8s} " + " ".join(f"{'A=' + a:>16s}" for a in res["cases"]))
    for n in names:
        cells = " ".join(f"{c[n]['p50_ms']:7.2f} / {c[n]['p99_ms']:6.2f}" for c in res["cases"].values())
        print(f"{n:14s} {res['parameters'][n]:8d} {cells}")
    if args.json is not None:
        from cbp_prio.io_utils import write_json_atomic

        write_json_atomic(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
