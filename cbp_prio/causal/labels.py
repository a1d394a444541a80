"""Causal labels from counterfactual branches, defined once here.

For a scene and its counterfactual branches (`counterfactual.CounterfactualRecord`):

- **displacement** of agent i in a branch: the maximum over future steps valid in both the reference
  and the branch future of ``|xy_reference - xy_branch|`` [m]; NaN when no step is valid in both
  (`max_displacement_m`). The reference is branch 0, the no-intervention re-run: in an ordinary
  folder it equals the recorded factual future on every valid step (checked bit for bit when the
  folder is made), in a folder relabelled with ``--reseed-streams`` it is the perturbed factual, the
  run that the other branches of that folder differ from only by their intervention.
- agent j **reacts to the ego** if any ego intervention (brake, accelerate, lane change / stop before
  junction) displaces j by more than ``reacts_m`` (default 1 m).
- agent j **affects the ego** if removing j displaces the ego by more than ``affects_m`` (default 1 m).
- **either**: reacts or affects.
- agent j **affects the ego by its plan** if one of j's own exogenous plans (agent brake, accelerate,
  lane change, in a folder made with ``--agent-plans``; the ego SUMO-driven) displaces the ego by more
  than ``affects_m``: the second direction of influence measured the way the model is queried for
  it (the ego's conditional given j's future), defined for the agents that have agent plans.

Labels are defined for the agents that have a removal branch (the up to 20 agents nearest the ego,
ego excluded): the *labelled pairs* (ego, j). Both thresholds are CLI options
(`add_threshold_arguments`). Sanity statistics use the ego's in-lane follower within 30 m under the
hard brake (should react in >= 90% of cases) and the probes (vehicles > 150 m away on diverging
routes; should almost never react to any ego plan), and the noise floor is the fraction of labelled
agents that the placebo control (removing a far probe) moves by more than ``reacts_m``. The ceiling
of the labels (how well one labelling predicts another drawn under other random streams) is
`cbp_prio.causal.ceiling`.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from cbp_prio.scene import Scene
from cbp_prio.sources.sumo.counterfactual import (
    AGENT_PLANS,
    EGO_PLANS,
    CounterfactualRecord,
    Intervention,
    iter_counterfactuals,
)

DISTANCE_BANDS_M: Final = (0.0, 10.0, 20.0, 30.0, 50.0, 100.0, float("inf"))
"""Edges of the distance bands (ego to agent at the current time) of the label statistics."""


@dataclass(frozen=True)
class LabelThresholds:
    """Displacement thresholds of the labels.

    Attributes:
        reacts_m: an ego intervention displacing an agent by more than this makes it react [m].
        affects_m: removing an agent displacing the ego by more than this makes it affect the ego [m].
    """

    reacts_m: float = 1.0
    affects_m: float = 1.0

    def __post_init__(self) -> None:
        if not (self.reacts_m > 0 and self.affects_m > 0):
            raise ValueError(f"thresholds must be positive, got {self}")


def add_threshold_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--reacts-threshold-m`` and ``--affects-threshold-m``.

    Args:
        parser: a subcommand parser.
    """
    d = LabelThresholds()
    parser.add_argument("--reacts-threshold-m", type=float, default=d.reacts_m,
                        help="an agent reacts to the ego if an ego plan moves it more than this [m]")
    parser.add_argument("--affects-threshold-m", type=float, default=d.affects_m,
                        help="an agent affects the ego if removing it moves the ego more than this [m]")


def thresholds_from_args(args: argparse.Namespace) -> LabelThresholds:
    """The thresholds given on the command line.

    Args:
        args: parsed options (`add_threshold_arguments`).

    Returns:
        The thresholds.
    """
    return LabelThresholds(reacts_m=args.reacts_threshold_m, affects_m=args.affects_threshold_m)


def max_displacement_m(factual_xy: NDArrayFloat, factual_valid: NDArrayBool, branch_xy: NDArrayFloat,
                       branch_valid: NDArrayBool) -> NDArrayFloat:
    """Maximum displacement between factual and branch futures over the steps valid in both.

    Args:
        factual_xy: (A, F, 2) factual futures [m].
        factual_valid: (A, F) bool.
        branch_xy: (..., A, F, 2) branch futures [m].
        branch_valid: (..., A, F) bool.

    Returns:
        (..., A) float64 displacement [m]; NaN where no step is valid in both.
    """
    if factual_xy.shape != branch_xy.shape[-3:] or factual_valid.shape != branch_valid.shape[-2:]:
        raise ValueError(f"shapes differ: factual {factual_xy.shape}, branch {branch_xy.shape}")
    both = factual_valid & branch_valid
    d = np.linalg.norm(branch_xy.astype(np.float64) - factual_xy.astype(np.float64), axis=-1)
    d = np.where(both, d, -np.inf).max(axis=-1)
    return np.where(np.isfinite(d), d, np.nan)


@dataclass(frozen=True, eq=False)
class SceneLabels:
    """Labels of one scene. A agents, E ego-plan branches, P probes.

    Attributes:
        labelled: (A,) bool agent has a removal branch (the labelled pairs; the ego never).
        reacts_to_ego: (A,) bool.
        affects_ego: (A,) bool.
        either: (A,) bool.
        reacts_displacement_m: (A,) max displacement over the ego plans [m] (NaN: never comparable).
        affects_displacement_m: (A,) the ego's displacement when the agent is removed [m] (NaN:
            no removal branch).
        plan_kind: (E,) int64 `Intervention` of the ego-plan branches.
        plan_displacement_m: (E, A) displacement of every agent per ego plan [m].
        distance_m: (A,) distance from the ego at the current time [m].
        follower_index: the ego's in-lane follower within 30 m (-1 if none).
        placebo_displacement_m: (A,) displacement in the ``PLACEBO_REMOVE`` control branch [m]
            (NaN without one): the noise floor of the labels.
        probe_reacts: (P,) bool a probe moved more than ``reacts_m`` under some ego plan.
        probe_distance_m: (P,) [m].
        network_kind: network kind of the scene.
        agent_plan_displacement_m: (A,) the ego's largest displacement over the agent's own plans
            (agent brake, accelerate, lane change) [m]; NaN where the agent has none (a folder made
            without ``--agent-plans``: NaN throughout) or no step is comparable.
        affects_by_plan: (A,) bool ``agent_plan_displacement_m`` > ``affects_m``.
    """

    labelled: NDArrayBool
    reacts_to_ego: NDArrayBool
    affects_ego: NDArrayBool
    either: NDArrayBool
    reacts_displacement_m: NDArrayFloat
    affects_displacement_m: NDArrayFloat
    plan_kind: NDArrayInt
    plan_displacement_m: NDArrayFloat
    distance_m: NDArrayFloat
    follower_index: int
    placebo_displacement_m: NDArrayFloat
    probe_reacts: NDArrayBool
    probe_distance_m: NDArrayFloat
    network_kind: str
    agent_plan_displacement_m: NDArrayFloat
    affects_by_plan: NDArrayBool


def scene_labels(scene: Scene, record: CounterfactualRecord,
                 thresholds: LabelThresholds = LabelThresholds()) -> SceneLabels:  # noqa: B008 - frozen
    """Compute the labels of a scene from its branches (displacements against branch 0).

    Args:
        scene: the scene (its current positions give the distances; its future is not used).
        record: its counterfactual record.
        thresholds: label thresholds.

    Returns:
        The labels.
    """
    a = scene.num_agents
    if record.future_xy.shape[1] != a:
        raise ValueError(f"record has {record.future_xy.shape[1]} agents, scene {a}")
    kinds = record.kind
    plan = np.flatnonzero(np.isin(kinds, [int(k) for k in EGO_PLANS]))
    disp = max_displacement_m(record.future_xy[0], record.future_valid[0], record.future_xy,
                              record.future_valid)  # (B, A)
    plan_disp = disp[plan]
    with np.errstate(all="ignore"):
        reacts_disp = np.nanmax(np.where(np.isnan(plan_disp), -np.inf, plan_disp), axis=0) if plan.size else \
            np.full(a, np.nan)
    reacts_disp = np.where(np.isfinite(reacts_disp), reacts_disp, np.nan)
    reacts_disp[scene.ego_index] = np.nan
    affects_disp = np.full(a, np.nan)
    removal = np.flatnonzero(kinds == int(Intervention.REMOVE))
    affects_disp[record.agent[removal]] = disp[removal, scene.ego_index]
    labelled = np.zeros(a, dtype=bool)
    labelled[record.agent[removal]] = True
    labelled[scene.ego_index] = False
    reacts = labelled & (np.nan_to_num(reacts_disp, nan=0.0) > thresholds.reacts_m)
    affects = labelled & (np.nan_to_num(affects_disp, nan=0.0) > thresholds.affects_m)
    agent_plan = np.flatnonzero(np.isin(kinds, [int(k) for k in AGENT_PLANS]))
    agent_plan_disp = np.full(a, np.nan)
    np.fmax.at(agent_plan_disp, record.agent[agent_plan], disp[agent_plan, scene.ego_index])  # NaN-ignoring max
    placebo = np.flatnonzero(kinds == int(Intervention.PLACEBO_REMOVE))
    placebo_disp = disp[placebo[0]] if placebo.size else np.full(a, np.nan)
    # probes: branch 0 is the factual re-run
    p = record.probe_ids.shape[0]
    probe_reacts: NDArrayBool = np.zeros(p, dtype=bool)
    if p and plan.size:
        pd = max_displacement_m(record.probe_xy[0], record.probe_valid[0], record.probe_xy[plan],
                                record.probe_valid[plan])
        probe_reacts = np.asarray((np.nan_to_num(pd, nan=0.0) > thresholds.reacts_m).any(axis=0))
    return SceneLabels(
        labelled=labelled,
        reacts_to_ego=reacts,
        affects_ego=affects,
        either=reacts | affects,
        reacts_displacement_m=reacts_disp,
        affects_displacement_m=affects_disp,
        plan_kind=kinds[plan].copy(),
        plan_displacement_m=plan_disp,
        distance_m=np.linalg.norm(scene.current_xy - scene.current_xy[scene.ego_index], axis=-1).astype(np.float64),
        follower_index=record.follower_index,
        placebo_displacement_m=placebo_disp,
        probe_reacts=probe_reacts,
        probe_distance_m=record.probe_distance_m.astype(np.float64),
        network_kind=record.network_kind,
        agent_plan_displacement_m=agent_plan_disp,
        affects_by_plan=np.nan_to_num(agent_plan_disp, nan=0.0) > thresholds.affects_m,
    )


def iter_labels(data_dir: str | os.PathLike[str], thresholds: LabelThresholds = LabelThresholds(),  # noqa: B008
                index: Mapping[str, Any] | None = None) -> Iterator[tuple[Scene, CounterfactualRecord, SceneLabels]]:
    """Iterate over (scene, record, labels) of a counterfactual folder.

    Args:
        data_dir: the folder.
        thresholds: label thresholds.
        index: a snapshot of the folder's index to read (see `iter_counterfactuals`); None reads it.

    Yields:
        (scene, record, labels).
    """
    for scene, record in iter_counterfactuals(data_dir, index):
        yield scene, record, scene_labels(scene, record, thresholds)


def _frac(num: int, den: int) -> float:
    return num / den if den else float("nan")


def label_stats(data_dir: str | os.PathLike[str], thresholds: LabelThresholds = LabelThresholds(),  # noqa: B008
                max_scenes: int | None = None, index: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Label statistics of a counterfactual folder (fractions by distance band and network kind, sanity).

    Args:
        data_dir: the folder.
        thresholds: label thresholds.
        max_scenes: read at most this many scenes.
        index: a snapshot of the folder's index (see `iter_counterfactuals`): the statistics and the
            labelling rate come from exactly its shards and runs; None reads the index once.

    Returns:
        JSON-ready dict: ``scenes``, ``pairs``, ``reacts_to_ego_fraction``, ``affects_ego_fraction``,
        ``either_fraction``, ``by_distance_band``, ``by_network_kind``, ``by_ego_plan`` (fraction of
        labelled agents each plan moves), ``sanity`` (``follower_brake_react_fraction``,
        ``far_probe_react_fraction`` (over the probes present in branch 0: none in a folder made
        with ``--reseed-streams``, which removes them), ``placebo_moved_fraction``, each with its count),
        ``thresholds``, ``rate_scenes_per_min``, ``agent_plan_agents`` (agents with agent plans, 0
        in a folder made without ``--agent-plans``) and ``affects_by_plan_fraction`` (of them, those
        whose plans move the ego by more than ``affects_m``).
    """
    from cbp_prio.sources.shards import load_index
    from cbp_prio.sources.sumo.generate import run_rate

    counts: dict[str, dict[str, list[int]]] = {"band": {}, "kind": {}}
    tot = [0, 0, 0, 0]  # pairs, reacts, affects, either
    plan_moved: dict[str, list[int]] = {}
    follower = [0, 0]
    probes = [0, 0]
    placebo = [0, 0]
    by_plan = [0, 0]  # agents with agent plans, of them affecting the ego by their plan
    scenes = 0
    edges = np.asarray(DISTANCE_BANDS_M)
    index = load_index(data_dir) if index is None else index
    for _, record, lab in iter_labels(data_dir, thresholds, index):
        if max_scenes is not None and scenes >= max_scenes:
            break
        scenes += 1
        m = lab.labelled
        band = np.searchsorted(edges, lab.distance_m, side="right") - 1
        for i in np.flatnonzero(m):
            lo, hi = edges[band[i]], edges[band[i] + 1]
            for group, key in (("band", f"{lo:g}-{hi:g} m"), ("kind", lab.network_kind)):
                c = counts[group].setdefault(key, [0, 0, 0, 0])
                c[0] += 1
                c[1] += int(lab.reacts_to_ego[i])
                c[2] += int(lab.affects_ego[i])
                c[3] += int(lab.either[i])
        tot[0] += int(m.sum())
        tot[1] += int(lab.reacts_to_ego.sum())
        tot[2] += int(lab.affects_ego.sum())
        tot[3] += int(lab.either.sum())
        for e, kind in enumerate(lab.plan_kind):
            c2 = plan_moved.setdefault(Intervention(int(kind)).name.lower(), [0, 0])
            c2[0] += int(m.sum())
            c2[1] += int((m & (np.nan_to_num(lab.plan_displacement_m[e], nan=0.0) > thresholds.reacts_m)).sum())
        brake = np.flatnonzero(lab.plan_kind == int(Intervention.BRAKE))
        if lab.follower_index >= 0 and brake.size:
            follower[0] += 1
            d = lab.plan_displacement_m[brake[0], lab.follower_index]
            follower[1] += int(np.nan_to_num(d, nan=0.0) > thresholds.reacts_m)
        pl = lab.placebo_displacement_m[m]
        placebo[0] += int(np.isfinite(pl).sum())
        placebo[1] += int((np.nan_to_num(pl, nan=0.0) > thresholds.reacts_m).sum())
        with_plans = np.isfinite(lab.agent_plan_displacement_m)
        by_plan[0] += int(with_plans.sum())
        by_plan[1] += int(lab.affects_by_plan[with_plans].sum())
        present = record.probe_valid[0].any(axis=-1)
        probes[0] += int(present.sum())
        probes[1] += int(lab.probe_reacts[present].sum())

    def table(group: dict[str, list[int]]) -> dict[str, dict[str, float]]:
        return {k: {"pairs": c[0], "reacts_to_ego": _frac(c[1], c[0]), "affects_ego": _frac(c[2], c[0]),
                    "either": _frac(c[3], c[0])} for k, c in group.items()}

    bands = dict(sorted(counts["band"].items(), key=lambda kv: float(kv[0].split("-")[0])))
    return {
        "scenes": scenes,
        "pairs": tot[0],
        "reacts_to_ego_fraction": _frac(tot[1], tot[0]),
        "affects_ego_fraction": _frac(tot[2], tot[0]),
        "either_fraction": _frac(tot[3], tot[0]),
        "by_distance_band": table(bands),
        "by_network_kind": table(dict(sorted(counts["kind"].items()))),
        "by_ego_plan": {
            k: {"pairs": c[0], "moved_fraction": _frac(c[1], c[0])} for k, c in sorted(plan_moved.items())
        },
        "sanity": {
            "follower_brake_react_fraction": _frac(follower[1], follower[0]),
            "follower_cases": follower[0],
            "far_probe_react_fraction": _frac(probes[1], probes[0]),
            "far_probe_cases": probes[0],
            "placebo_moved_fraction": _frac(placebo[1], placebo[0]),
            "placebo_cases": placebo[0],
        },
        "thresholds": {"reacts_m": thresholds.reacts_m, "affects_m": thresholds.affects_m},
        "rate_scenes_per_min": run_rate(dict(index)),
        "agent_plan_agents": by_plan[0],
        "affects_by_plan_fraction": _frac(by_plan[1], by_plan[0]),
    }


def format_label_stats(stats: dict[str, Any]) -> str:
    """Human-readable label statistics.

    Args:
        stats: `label_stats` output.

    Returns:
        Multi-line text.
    """
    lines = [
        f"labels over {stats['scenes']} scenes, {stats['pairs']} labelled (ego, agent) pairs "
        f"(thresholds: reacts {stats['thresholds']['reacts_m']:g} m, affects {stats['thresholds']['affects_m']:g} m)",
    ]
    if not stats["pairs"]:
        lines.append("  no labelled pairs: the labels need REMOVE branches (this folder was made with --removals 0); "
                     "the ego-plan branches and the sanity checks below are still there")
    else:
        lines.append(f"  reacts to ego {stats['reacts_to_ego_fraction']:.3f}, affects ego "
                     f"{stats['affects_ego_fraction']:.3f}, either {stats['either_fraction']:.3f}")
    for title, key in (("distance band", "by_distance_band"), ("network kind", "by_network_kind")):
        if not stats[key]:
            continue
        lines.append(f"  by {title}:")
        for k, v in stats[key].items():
            lines.append(f"    {k:>12}: pairs {v['pairs']:6d}  reacts {v['reacts_to_ego']:.3f}  "
                         f"affects {v['affects_ego']:.3f}  either {v['either']:.3f}")
    if stats["pairs"]:
        lines.append("  agents moved per ego plan: " + ", ".join(
            f"{k} {v['moved_fraction']:.3f}" for k, v in stats["by_ego_plan"].items()))
    s = stats["sanity"]
    probes = (f"react in {s['far_probe_react_fraction']:.3f} of {s['far_probe_cases']} (want ~0)"
              if s["far_probe_cases"] else "are not in branch 0 (a --reseed-streams folder removes them)")
    lines.append(f"  sanity: in-lane follower within 30 m reacts to a hard brake in "
                 f"{s['follower_brake_react_fraction']:.3f} of {s['follower_cases']} cases (want >= 0.9); "
                 f"far probes (> 150 m, diverging route) {probes}")
    if s["placebo_cases"]:
        lines.append(f"  noise floor: removing a far probe (placebo) moves {s['placebo_moved_fraction']:.3f} of "
                     f"{s['placebo_cases']} labelled agents by more than the reacts threshold")
    if stats.get("agent_plan_agents"):
        lines.append(f"  agent plans: {stats['affects_by_plan_fraction']:.3f} of {stats['agent_plan_agents']} agents "
                     f"move the ego by more than the affects threshold with one of their plans")
    ceiling = stats.get("ceiling")
    if ceiling is not None:
        auc, se = ceiling["ceiling_auroc"], ceiling["ceiling_auroc_se"]
        lines.append(f"  ceiling (AUROC of these displacements against the labels of {ceiling['second_dir']}, "
                     f"{ceiling['scenes']} scenes): " + ", ".join(f"{k} {auc[k]:.3f} ± {se[k]:.3f}" for k in auc))
    lines.append(f"  labelling rate of the run that made the folder: {stats['rate_scenes_per_min']:.1f} scenes/min")
    return "\n".join(lines)
