"""``cbp-prio lane-cap``: what the features' lane cap costs in accuracy (onnxruntime only).

`cbp_prio.features.build_features` keeps the ``max_lanes`` lane pieces nearest the ego among those
within ``lane_radius_m`` (64 within 80 m for the shipped model): the work of the features and of the
encoder is bounded by the cap, not by the map. This command measures what the cap costs. Over the first
scenes of a data folder (interleaved across network kinds, `cbp_prio.sources.shards.iter_stratified`), the
marginal of every agent with a valid future step is scored with wADE^6 and minADE^6 against its true
future under the shipped feature config and under variants of it that keep more (or fewer) lane pieces:
``uncapped`` keeps every piece within the radius, ``cap_N`` the nearest N, ``radius_R`` every piece
within R m. The same scenes, agents and graphs serve every variant; only the lane inputs change (the
graphs take any number L of lane pieces).

The JSON records per variant the mean wADE^6 / minADE^6 [m] with their standard errors, the relative
change against the shipped config, and the paired per-agent difference with its standard error; plus how
many scenes had more pieces within the radius than the cap (the scenes where the cap binds) and the
distribution of those counts. The bar: the cap changes marginal wADE^6 by at most 1 % (`TARGET_RELATIVE_CHANGE`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayFloat

HELP: Final = "marginal accuracy of the features' lane cap against keeping more lane pieces"
TARGET_RELATIVE_CHANGE: Final = 0.01
"""The bar: the cap moves marginal wADE^6 by at most this fraction."""
UNCAPPED_LANES: Final = 100_000
"""``max_lanes`` of the ``uncapped`` variant (more than any map has within the radius)."""


def variant_configs(base: Any, caps: list[int], radii: list[float]) -> dict[str, Any]:
    """The feature configs compared: the base (``shipped``), ``uncapped``, ``cap_N`` and ``radius_R``.

    Args:
        base: the models folder's `cbp_prio.features.FeatureConfig`.
        caps: other ``max_lanes`` values.
        radii: other ``lane_radius_m`` values (each uncapped).

    Returns:
        Name -> config, ``shipped`` first.
    """
    out = {"shipped": base, "uncapped": dataclasses.replace(base, max_lanes=UNCAPPED_LANES)}
    for n in caps:
        if n != base.max_lanes:
            out[f"cap_{n}"] = dataclasses.replace(base, max_lanes=int(n))
    for r in radii:
        out[f"radius_{r:g}"] = dataclasses.replace(base, max_lanes=UNCAPPED_LANES, lane_radius_m=float(r))
    return out


def lane_cap_study(data_dir: Path, models_dir: Path | None, max_scenes: int, caps: list[int], radii: list[float],
                   progress: bool = True) -> dict[str, Any]:
    """Score the marginals of every variant (module docstring).

    Args:
        data_dir: a data folder with futures (``cbp-prio generate``, ``convert``).
        models_dir: models folder (None: the shipped model).
        max_scenes: the first scenes (stratified).
        caps: other ``max_lanes`` values.
        radii: other lane radii [m].
        progress: show a progress bar.

    Returns:
        The JSON object.

    Raises:
        ValueError: no scene with a scored agent.
    """
    from itertools import islice

    from tqdm import tqdm

    from cbp_prio import metrics
    from cbp_prio.config import TOP_MODES
    from cbp_prio.features import build_features, near_lane_pieces
    from cbp_prio.runtime import Predictor, check_magnitudes, default_models_dir
    from cbp_prio.sources.shards import iter_stratified

    predictor = Predictor.load(models_dir if models_dir is not None else default_models_dir())
    base = predictor.feature_config
    configs = variant_configs(base, caps, radii)
    wade: dict[str, list[NDArrayFloat]] = {k: [] for k in configs}
    minade: dict[str, list[NDArrayFloat]] = {k: [] for k in configs}
    kept: dict[str, list[int]] = {k: [] for k in configs}
    near: list[int] = []
    scenes = 0
    for scene in tqdm(islice(iter_stratified(data_dir), max_scenes), total=max_scenes, unit="scene",
                      disable=not progress):
        if scene.future_xy is None or scene.future_valid is None:
            raise ValueError(f"{data_dir}: scenes without futures cannot be scored")
        check_magnitudes(scene)
        feats = {k: build_features(scene, c) for k, c in configs.items()}
        rows = np.asarray(feats["shipped"].agent_index, dtype=np.int64)
        scored = rows[scene.future_valid[rows].any(axis=-1)]
        if scored.size == 0:
            continue
        scenes += 1
        near.append(near_lane_pieces(scene, base))
        truth = scene.future_xy[scored].astype(np.float64)
        valid = scene.future_valid[scored]
        for k, f in feats.items():
            enc = predictor.encode(scene, f)
            gmm = Predictor.to_world(enc, predictor.marginal(enc, enc.indices_of(scene.ids[scored])))
            wade[k].append(metrics.weighted_ade(gmm, truth, valid, TOP_MODES))
            minade[k].append(metrics.min_ade(gmm, truth, valid, TOP_MODES))
            kept[k].append(int(np.asarray(f.lane_valid).any(axis=-1).sum()))
    if scenes == 0:
        raise ValueError(f"{data_dir}: no scene with an agent to score")
    near_a = np.asarray(near)
    w0 = np.concatenate(wade["shipped"])
    variants: dict[str, Any] = {}
    for k, c in configs.items():
        w, m = np.concatenate(wade[k]), np.concatenate(minade[k])
        mw, sw = metrics.mean_and_se(w)
        mm, sm = metrics.mean_and_se(m)
        diff_m, diff_se = metrics.mean_and_se(w0 - w)
        variants[k] = {
            "max_lanes": None if c.max_lanes >= UNCAPPED_LANES else int(c.max_lanes), "lane_radius_m": c.lane_radius_m,
            "wade6_m": mw, "wade6_se": sw, "minade6_m": mm, "minade6_se": sm,
            "shipped_minus_this_wade6_m": diff_m, "shipped_minus_this_wade6_se": diff_se,
            "lane_pieces_kept_mean": float(np.mean(kept[k])), "lane_pieces_kept_max": int(np.max(kept[k])),
        }
    ref = variants["uncapped"]["wade6_m"]
    change = (variants["shipped"]["wade6_m"] - ref) / ref
    return {
        "data": str(data_dir), "scenes": scenes, "agents": int(w0.size), "model_version": predictor.model_version,
        "feature_config": {"max_lanes": base.max_lanes, "lane_radius_m": base.lane_radius_m},
        "pieces_within_radius": {"p50": float(np.percentile(near_a, 50)), "p90": float(np.percentile(near_a, 90)),
                                 "max": int(near_a.max()),
                                 "scenes_cap_binds": int((near_a > base.max_lanes).sum())},
        "variants": variants,
        "shipped_vs_uncapped_relative_wade6_change": float(change),
        "target_relative_change": TARGET_RELATIVE_CHANGE,
        "target_met": bool(abs(change) <= TARGET_RELATIVE_CHANGE),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the subcommand's options.

    Args:
        parser: the subcommand parser.
    """
    parser.add_argument("--data", type=Path, required=True, help="data folder with futures (held-out scenes)")
    parser.add_argument("--models", type=Path, default=None, help="models folder (default: the shipped model)")
    parser.add_argument("--max-scenes", type=int, default=600, help="first scenes, interleaved across network kinds")
    parser.add_argument("--caps", type=int, nargs="*", default=[32, 128], help="other max_lanes values")
    parser.add_argument("--radii", type=float, nargs="*", default=[120.0], help="other lane radii [m], uncapped")
    parser.add_argument("--json", type=Path, default=None, help="write the result here")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    """Run the study and print (and optionally write) its JSON.

    Args:
        args: parsed options.

    Returns:
        Exit code.
    """
    from cbp_prio.io_utils import json_safe, write_json_atomic

    if args.max_scenes <= 0:
        raise SystemExit("--max-scenes must be positive")
    if any(n <= 0 for n in args.caps) or any(r <= 0 for r in args.radii):
        raise SystemExit("--caps and --radii must be positive")
    try:
        out = json_safe(lane_cap_study(args.data, args.models, args.max_scenes, list(args.caps), list(args.radii),
                                       progress=not args.no_progress))
    except ValueError as e:
        raise SystemExit(str(e)) from e
    if args.json is not None:
        write_json_atomic(args.json, out)
    print(json.dumps({k: out[k] for k in ("scenes", "agents", "pieces_within_radius",
                                          "shipped_vs_uncapped_relative_wade6_change", "target_met")}, indent=1))
    for k, v in out["variants"].items():
        print(f"  {k:12s} wADE6 {v['wade6_m']:.4f} ± {v['wade6_se']:.4f} m  minADE6 {v['minade6_m']:.4f} m  "
              f"lane pieces kept {v['lane_pieces_kept_mean']:.1f} (max {v['lane_pieces_kept_max']})")
    return 0
