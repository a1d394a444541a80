"""Counterfactual SUMO re-simulation: branch a scene's simulation and re-run its 8 s future under interventions.

Branch point. ``libsumo`` ``saveState``/``loadState`` does not restore a simulation faithfully (a
reload diverges from the factual future by tens of metres), so a branch is an ``os.fork()`` of the
process that runs libsumo, taken at the scene's current SUMO step: the child applies the
intervention, simulates the future and sends the tracks back through a pipe; the parent goes on
with the factual simulation. Every scene also gets a branch with no intervention (kind ``NONE``,
branch 0), and it must reproduce the recorded factual future bit for bit, else the run stops
(`BranchPointError`): the check runs on every scene, not only in a test.

Two passes per work unit, both with the generator's SUMO command (`generate.simulate_unit`):
pass 1 is the ordinary generation (scenes cut with their factual futures; the ego must be present
over the whole window, which needs the future); pass 2 re-runs the same deterministic simulation to
each cut step and forks the branches there.

Interventions (`Intervention`), executed by TraCI while every other driver reacts as SUMO models it:

- ego plans (the query is the ego, agent 0): ``BRAKE`` (hard brake to a stop and stay:
  ``setDecel(brake_decel_mps2)`` + ``setSpeed(0)``), ``ACCELERATE`` (``setSpeed(v + accelerate_delta_mps)``,
  capped at the vehicle's maximum speed, with the speed factor raised so that the speed limit does
  not cap it; car following still keeps it from hitting a leader), and a
  third plan: ``LANE_CHANGE_LEFT`` / ``LANE_CHANGE_RIGHT`` (``changeLane`` to an existing neighbour
  lane that the ego may use, left preferred, held for the horizon) or, without a neighbour lane,
  ``STOP_BEFORE_JUNCTION`` (``setStop`` at the end of the ego's current lane when it can stop there
  at ``stop_max_decel_mps2`` and SUMO accepts the stop); a scene where neither is possible (ego on a
  junction, or the stop too close to brake for) has two plans.
- agent plans (the query is scene agent j, a vehicle, ``InterventionConfig.agent_plans`` of them:
  the vehicles nearest the ego, scene agents 1..): ``AGENT_BRAKE``, ``AGENT_ACCELERATE`` and
  ``AGENT_LANE_CHANGE`` (to the neighbour lane j may use, left preferred; none on a junction or
  without one), executed on j exactly as the ego's brake, accelerate and lane change, while the ego
  and every other driver stay SUMO-driven: the branches in which an agent follows an exogenous plan,
  from which the ego's reaction to it (the agent *affects* the ego) is measured and learned.
- ``REMOVE``: agent j is removed from the simulation (the CausalAgents perturbation), for the
  ``max_removals`` agents nearest the ego (scene agents 1..; they are sorted by distance).
- ``PLACEBO_REMOVE`` (a control, agent -1): the farthest probe (below) is removed. It cannot act on
  the scene physically within 8 s, yet SUMO's drivers share random-number streams, so any change of
  who draws random numbers (a removal, a stopped ego) shifts the dawdling of unrelated vehicles by
  up to ~2 m: the displacement of scene agents in this branch measures that noise floor of the labels.

Recorded per branch: every scene agent's future (centre xy, 5 Hz, F = 40 steps, the same conversion
as the scenes: `simulate.centre_and_heading`) with validity (agents leave the network; a removed
agent is invalid throughout), the intervened agent's speed and lane index, and whether a scene agent
collided. Per scene also: the ego's in-lane follower within ``follower_max_gap_m`` at the current
time (``vehicle.getFollower``) and up to ``max_probes`` *probe* vehicles: outside the scene, more
than ``probe_min_distance_m`` from the ego, whose remaining route shares no edge with the ego's
(a diverging route), with their futures in every branch (the label sanity check "a far agent almost
never reacts").

Relabelling under other random draws (``InterventionConfig.reseed_streams``, ``cbp-prio
counterfactuals --reseed-streams``), to measure the ceiling of the labels (`cbp_prio.causal.ceiling`):
the same scenes with the same interventions, re-run under other random draws, labelled again; how
well one labelling predicts the other bounds what any score can reach against them. SUMO has no
TraCI call to re-seed its random-number generators in a running simulation, so the streams are
perturbed instead: every branch, branch 0 included, first removes every probe at the branch point,
then applies its own intervention. The probes are far away on diverging routes, so their removal
cannot act on the scene physically within 8 s, but the draws they would have taken from the shared
streams now go to other vehicles. In this mode branch 0 is the *perturbed factual* (no intervention,
probes removed): it does not reproduce the recorded future, so the bit-for-bit check is skipped (the
labels measure every branch against branch 0, which is the right reference in both modes); the
``PLACEBO_REMOVE`` branch is not run (every branch already removes the probes); the probes are still
listed (``probe_ids``: the vehicles removed) with futures invalid throughout. A scene without probes
is not perturbed (its labels are those of an ordinary run); it is recorded all the same, and the
ceiling skips and counts it. The perturbation reaches only the streams the probes drew from, not
every driver's, so the labellings agree more than two independent draws would: the ceiling measured
this way is an optimistic upper bound on label agreement.

Storage: a counterfactual folder is an ordinary shard folder (``shard-XXXXX.npz`` scenes, readable
by everything that reads shards) plus, per shard, ``cf-XXXXX.npz`` holding one `CounterfactualRecord`
per scene under the scene's key prefix ``s{i:04d}/``; the index record of the shard lists it as
``counterfactual_file`` with ``counterfactual_sha256``. `iter_counterfactuals` and `iter_branches`
read them.
"""

from __future__ import annotations

import os
import pickle
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from enum import IntEnum, unique
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.array_types import NDArrayBool, NDArrayFloat, NDArrayInt
from cbp_prio.config import AgentType
from cbp_prio.io_utils import sha256_bytes, write_bytes_atomic
from cbp_prio.scene import Scene, read_npz_arrays
from cbp_prio.sources.shards import (
    ShardError,
    arrays_zip_bytes,
    listed_record,
    load_index,
    read_shard,
    verify_counts,
    verify_file,
)
from cbp_prio.sources.sumo.generate import (
    NETWORK_DIR,
    GenerateConfig,
    Unit,
    UnitResult,
    plan_units,
    run_units,
    simulate_unit,
    summarize,
    write_scene_shard,
)
from cbp_prio.sources.sumo.scenes import CutConfig, SceneStats
from cbp_prio.sources.sumo.simulate import STEPS_PER_FRAME, centre_and_heading

COUNTERFACTUAL_VERSION: Final = "sumo-cf-1"
CF_PATTERN: Final = "cf-{:05d}.npz"
RECORD_FORMAT_VERSION: Final = 1


@unique
class Intervention(IntEnum):
    """What a branch changes (stored as int64 in `CounterfactualRecord.kind`)."""

    NONE = 0
    BRAKE = 1
    ACCELERATE = 2
    LANE_CHANGE_LEFT = 3
    LANE_CHANGE_RIGHT = 4
    STOP_BEFORE_JUNCTION = 5
    REMOVE = 6
    PLACEBO_REMOVE = 7
    # 8 is not reused: folders written with the retired sampled speed-profile plans stored it
    AGENT_BRAKE = 9
    AGENT_ACCELERATE = 10
    AGENT_LANE_CHANGE = 11


EGO_PLANS: Final = frozenset({
    Intervention.BRAKE, Intervention.ACCELERATE, Intervention.LANE_CHANGE_LEFT,
    Intervention.LANE_CHANGE_RIGHT, Intervention.STOP_BEFORE_JUNCTION,
})
"""Interventions on the ego (the query is agent 0)."""

AGENT_PLANS: Final = frozenset({
    Intervention.AGENT_BRAKE, Intervention.AGENT_ACCELERATE, Intervention.AGENT_LANE_CHANGE,
})
"""Interventions on a scene agent j > 0 other than the ego (the query is j; the ego is SUMO-driven)."""


class BranchPointError(RuntimeError):
    """The no-intervention branch did not reproduce the factual future bit for bit."""


@dataclass(frozen=True)
class InterventionConfig:
    """Which branches a scene gets and how the ego plans are executed.

    Attributes:
        max_removals: REMOVE branches for the agents nearest the ego (0 disables removals).
        ego_plans: whether to run the ego plans (brake, accelerate, lane change / stop).
        brake_decel_mps2: deceleration of the hard brake [m/s^2].
        accelerate_delta_mps: the accelerate plan's target speed is the current speed plus this [m/s].
        stop_max_decel_mps2: stop-before-junction only when the ego can stop at the lane end with
            at most this deceleration [m/s^2].
        follower_max_gap_m: the recorded in-lane follower is at most this far behind the ego [m].
        probe_min_distance_m: probes are farther than this from the ego [m].
        max_probes: probes per scene.
        lane_change_hold_s: the ego is held on the target lane this long, then SUMO's own lane
            choice resumes (it may change back when its route needs another lane) [s].
        placebo: add the ``PLACEBO_REMOVE`` control branch (removes the farthest probe).
        reseed_streams: relabel under other random draws: every branch first removes all probes
            (module docstring); no placebo branch, no bit-for-bit check of branch 0.
        agent_plans: the vehicles nearest the ego (scene agents 1..) that get the agent plans
            (brake, accelerate, lane change, executed with the ego plans' settings); 0 disables them.
    """

    max_removals: int = 20
    ego_plans: bool = True
    brake_decel_mps2: float = 6.0
    accelerate_delta_mps: float = 5.0
    stop_max_decel_mps2: float = 4.5
    follower_max_gap_m: float = 30.0
    probe_min_distance_m: float = 150.0
    max_probes: int = 8
    lane_change_hold_s: float = 3.0
    placebo: bool = True
    reseed_streams: bool = False
    agent_plans: int = 0

    def __post_init__(self) -> None:
        if self.agent_plans < 0:
            raise ValueError(f"agent_plans must be >= 0, got {self.agent_plans}")


def _default_base() -> GenerateConfig:
    return GenerateConfig(scenes=100, seed=1000, shard_size=25, cut=CutConfig(egos_per_cut=4))


@dataclass(frozen=True)
class CounterfactualConfig:
    """Arguments of a counterfactual labelling run.

    Attributes:
        base: the scene generation (scenes, seed, shards, cutting); smaller shards and fewer egos
            per cut frame than ordinary generation, so that a set covers many networks.
        interventions: the branches.
    """

    base: GenerateConfig = field(default_factory=_default_base)
    interventions: InterventionConfig = field(default_factory=InterventionConfig)

    def to_json(self) -> dict[str, Any]:
        """Arguments as a JSON object (stored in the index).

        ``interventions.reseed_streams`` and ``interventions.agent_plans`` are written only when set:
        folders written before the fields existed keep arguments equal to an ordinary run's, so that
        they can still be resumed (a resume compares the stored arguments).

        Returns:
            The dict.
        """
        out = asdict(self)
        if not self.interventions.reseed_streams:
            del out["interventions"]["reseed_streams"]
        if not self.interventions.agent_plans:
            del out["interventions"]["agent_plans"]
        return out


@dataclass(frozen=True, eq=False)
class CounterfactualRecord:
    """The branches of one scene. B branches, A scene agents, F future steps, P probes.

    Attributes:
        kind: (B,) int64 `Intervention`; branch 0 is ``NONE`` (the factual future, re-simulated; in a
            ``reseed_streams`` folder the perturbed factual: no intervention, the probes removed).
        agent: (B,) int64 scene agent intervened on (0 = ego for ego plans, j for agent plans and
            ``REMOVE``, -1 for ``NONE`` and ``PLACEBO_REMOVE``).
        future_xy: (B, A, F, 2) float32 every agent's future centre in the branch [m] (0 where invalid).
        future_valid: (B, A, F) bool agent present (a removed agent is invalid throughout).
        query_speed_mps: (B, F) float32 speed of the intervened agent (the ego for ``NONE`` and
            ``PLACEBO_REMOVE``; NaN where invalid).
        query_lane_index: (B, F) int64 SUMO lane index (0 = rightmost) of that agent, -1 where invalid.
        collision: (B,) bool a scene agent collided in the branch.
        follower_index: scene index of the ego's in-lane follower within ``follower_max_gap_m`` at
            the current time, -1 if none.
        follower_gap_m: its gap [m] (NaN if none).
        probe_ids: (P,) int64 SUMO ids of the probe vehicles (outside the scene, diverging routes).
        probe_distance_m: (P,) float32 their distance from the ego at the current time [m].
        probe_xy: (B, P, F, 2) float32 their futures per branch (0 where invalid).
        probe_valid: (B, P, F) bool (all False in a ``reseed_streams`` folder: the probes are removed).
        network_kind: the kind of network the scene comes from (`networks.NETWORK_KINDS`).
    """

    kind: NDArrayInt
    agent: NDArrayInt
    future_xy: NDArrayFloat
    future_valid: NDArrayBool
    query_speed_mps: NDArrayFloat
    query_lane_index: NDArrayInt
    collision: NDArrayBool
    follower_index: int
    follower_gap_m: float
    probe_ids: NDArrayInt
    probe_distance_m: NDArrayFloat
    probe_xy: NDArrayFloat
    probe_valid: NDArrayBool
    network_kind: str

    def __post_init__(self) -> None:
        b = self.kind.shape[0] if self.kind.ndim == 1 else -1
        if b < 1 or int(self.kind[0]) != Intervention.NONE:
            raise ValueError(f"kind: want (B >= 1,) starting with NONE, got {self.kind!r}")
        if self.future_xy.ndim != 4 or self.future_xy.shape[0] != b or self.future_xy.shape[-1] != 2:
            raise ValueError(f"future_xy: want (B={b}, A, F, 2), got {self.future_xy.shape}")
        a, f = self.future_xy.shape[1:3]
        p = self.probe_ids.shape[0]
        want = {
            "agent": (b,), "future_valid": (b, a, f), "query_speed_mps": (b, f), "query_lane_index": (b, f),
            "collision": (b,), "probe_distance_m": (p,), "probe_xy": (b, p, f, 2), "probe_valid": (b, p, f),
        }
        for name, shape in want.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"{name}: want shape {shape}, got {got}")
        if not -1 <= self.follower_index < a:
            raise ValueError(f"follower_index: {self.follower_index} not in [-1, {a})")

    @property
    def num_branches(self) -> int:
        """B."""
        return int(self.kind.shape[0])

    def to_npz_dict(self, prefix: str = "") -> dict[str, np.ndarray[Any, Any]]:
        """Arrays for storage (inverse: `from_npz_dict`).

        Args:
            prefix: key prefix.

        Returns:
            Name -> array, in a fixed order.
        """
        out: dict[str, np.ndarray[Any, Any]] = {f"{prefix}format_version": np.asarray(RECORD_FORMAT_VERSION)}
        for f in fields(self):
            out[prefix + f.name] = np.asarray(getattr(self, f.name))
        return out

    @classmethod
    def from_npz_dict(cls, data: Any, prefix: str = "") -> CounterfactualRecord:
        """Read a record written by `to_npz_dict`.

        Args:
            data: mapping (or ``np.load`` result).
            prefix: key prefix.

        Returns:
            The record.

        Raises:
            ValueError: missing fields or another format version.
        """
        key = f"{prefix}format_version"
        if key not in data or int(data[key]) != RECORD_FORMAT_VERSION:
            raise ValueError(f"{key}: missing or not {RECORD_FORMAT_VERSION}; not a counterfactual record")
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if prefix + f.name not in data:
                raise ValueError(f"{prefix}{f.name}: missing from the record")
            kw[f.name] = data[prefix + f.name]
        kw["follower_index"] = int(kw["follower_index"])
        kw["follower_gap_m"] = float(kw["follower_gap_m"])
        kw["network_kind"] = str(kw["network_kind"])
        return cls(**kw)


@dataclass(frozen=True)
class Branch:
    """One branch of one scene, for training and evaluation.

    Attributes:
        kind: the intervention.
        agent: scene agent intervened on (0 = ego for ego plans, j for agent plans and removals;
            -1 for ``NONE``).
        query_future_xy: (F, 2) float32 the intervened agent's future in the branch (the ego or
            agent plan as executed; zeros for a removed agent).
        query_future_valid: (F,) bool.
        future_xy: (A, F, 2) float32 every agent's counterfactual future.
        future_valid: (A, F) bool.
    """

    kind: Intervention
    agent: int
    query_future_xy: NDArrayFloat
    query_future_valid: NDArrayBool
    future_xy: NDArrayFloat
    future_valid: NDArrayBool


def cf_name(index: int) -> str:
    """File name of the counterfactual extension of shard ``index``.

    Args:
        index: shard number.

    Returns:
        ``cf-{index:05d}.npz``.
    """
    return CF_PATTERN.format(index)


# ---------------------------------------------------------------------------------------------
# branching (runs inside the process that owns the libsumo simulation)


@dataclass(frozen=True)
class _Plan:
    kind: Intervention
    agent: int  # scene agent index (-1 for NONE)
    lane_step: int = 0  # AGENT_LANE_CHANGE: +1 to the left neighbour lane, -1 to the right one


def _branch_child(traci: Any, plan: _Plan, vids: list[str], lengths: NDArrayFloat, probes: list[str],
                  probe_lengths: NDArrayFloat, cfg: InterventionConfig, future_frames: int) -> dict[str, Any]:
    """In the forked child: apply the plan, simulate the future, return the tracks."""
    from libsumo import constants as tc

    tracked = vids + probes
    variables = [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_LANE_INDEX]
    removed = {Intervention.REMOVE: vids[plan.agent] if plan.agent >= 0 else None,
               Intervention.PLACEBO_REMOVE: probes[-1] if probes else None}.get(plan.kind)
    perturb = probes if cfg.reseed_streams else []
    for v in tracked:
        if v != removed and v not in perturb:  # a subscription to a removed vehicle fails the next step
            traci.vehicle.subscribe(v, variables)
    for v in perturb:  # before the plan: the streams these vehicles drew from go to others
        traci.vehicle.remove(v)
    ego = vids[0]
    actor = vids[plan.agent] if plan.kind in AGENT_PLANS else ego  # who follows the plan
    if plan.kind in (Intervention.BRAKE, Intervention.AGENT_BRAKE):
        traci.vehicle.setDecel(actor, cfg.brake_decel_mps2)
        traci.vehicle.setSpeed(actor, 0.0)
    elif plan.kind in (Intervention.ACCELERATE, Intervention.AGENT_ACCELERATE):
        target = min(traci.vehicle.getMaxSpeed(actor), traci.vehicle.getSpeed(actor) + cfg.accelerate_delta_mps)
        # SUMO caps a commanded speed at speed limit x speed factor: raise the factor to allow the target
        limit = traci.lane.getMaxSpeed(traci.vehicle.getLaneID(actor))
        traci.vehicle.setSpeedFactor(actor, max(traci.vehicle.getSpeedFactor(actor), target / limit))
        traci.vehicle.setSpeed(actor, target)
    elif plan.kind in (Intervention.LANE_CHANGE_LEFT, Intervention.LANE_CHANGE_RIGHT, Intervention.AGENT_LANE_CHANGE):
        step = {Intervention.LANE_CHANGE_LEFT: 1, Intervention.LANE_CHANGE_RIGHT: -1}.get(plan.kind, plan.lane_step)
        traci.vehicle.changeLane(actor, traci.vehicle.getLaneIndex(actor) + step, cfg.lane_change_hold_s)
    elif plan.kind == Intervention.STOP_BEFORE_JUNCTION:
        lane = traci.vehicle.getLaneID(ego)
        try:
            traci.vehicle.setStop(ego, traci.vehicle.getRoadID(ego), pos=traci.lane.getLength(lane) - 0.5,
                                  laneIndex=traci.vehicle.getLaneIndex(ego), duration=1e5)
        except traci.TraCIException:  # SUMO finds the stop too close to brake for: the plan is not feasible
            return {"applied": False}
    elif removed is not None:
        traci.vehicle.remove(removed)
    n, f = len(tracked), future_frames
    raw = np.full((f, n, 5), np.nan)
    present = np.zeros((f, n), dtype=bool)
    pos = {v: i for i, v in enumerate(tracked)}
    ids = set(tracked)
    collided = False
    for k in range(f * STEPS_PER_FRAME):
        traci.simulationStep()
        if not collided and ids.intersection(traci.simulation.getCollidingVehiclesIDList()):
            collided = True
        if (k + 1) % STEPS_PER_FRAME:
            continue
        t = (k + 1) // STEPS_PER_FRAME - 1
        for v, r in traci.vehicle.getAllSubscriptionResults().items():
            i = pos.get(v)
            if i is None:
                continue
            p = r[tc.VAR_POSITION]
            raw[t, i] = (p[0], p[1], r[tc.VAR_ANGLE], r[tc.VAR_SPEED], r[tc.VAR_LANE_INDEX])
            present[t, i] = True
    length = np.concatenate([lengths, probe_lengths])
    xy, _ = centre_and_heading(raw[..., :2], raw[..., 2], length)
    xy = np.where(present[..., None], xy, 0.0).astype(np.float32).transpose(1, 0, 2)
    q = 0 if plan.agent < 0 else plan.agent
    return {
        "applied": True,
        "xy": xy,  # (n, F, 2)
        "valid": present.T.copy(),
        "query_speed": raw[:, q, 3].astype(np.float32),
        "query_lane": np.where(present[:, q], np.nan_to_num(raw[:, q, 4], nan=-1.0), -1).astype(np.int64),
        "collision": collided,
    }


def _fork_branch(traci: Any, plan: _Plan, *args: Any) -> dict[str, Any]:
    """Fork, run `_branch_child` in the child, return its result in the parent."""
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: never returns
        code = 0
        try:
            os.close(read_fd)
            payload = pickle.dumps(("ok", _branch_child(traci, plan, *args)))
        except BaseException as e:  # noqa: BLE001 - reported to the parent
            payload, code = pickle.dumps(("error", f"{type(e).__name__}: {e}")), 1
        try:
            view = memoryview(payload)
            while view:
                view = view[os.write(write_fd, view):]
        finally:
            os._exit(code)
    os.close(write_fd)
    chunks = []
    with os.fdopen(read_fd, "rb") as fh:
        while block := fh.read(1 << 20):
            chunks.append(block)
    _, status = os.waitpid(pid, 0)
    if not chunks:
        raise RuntimeError(f"branch {plan} child died (wait status {status}) without a result")
    tag, value = pickle.loads(b"".join(chunks))
    if tag != "ok":
        raise RuntimeError(f"branch {plan} failed in the child: {value}")
    result: dict[str, Any] = value
    return result


def _lane_change_step(traci: Any, vid: str) -> int | None:
    """+1 (left) or -1 (right): a neighbour lane the vehicle may use, left first; None on a junction or without one."""
    road = traci.vehicle.getRoadID(vid)
    if road.startswith(":"):
        return None
    idx = traci.vehicle.getLaneIndex(vid)
    vclass = traci.vehicle.getVehicleClass(vid)
    for step in (1, -1):
        j = idx + step
        if 0 <= j < traci.edge.getLaneNumber(road):
            lane = f"{road}_{j}"
            allowed, disallowed = traci.lane.getAllowed(lane), traci.lane.getDisallowed(lane)
            if (not allowed or vclass in allowed) and vclass not in disallowed:
                return step
    return None


def _third_plan(traci: Any, ego: str, cfg: InterventionConfig) -> Intervention | None:
    """Lane change to a usable neighbour lane (left first), else stop before the junction, else None."""
    if traci.vehicle.getRoadID(ego).startswith(":"):
        return None
    step = _lane_change_step(traci, ego)
    if step is not None:
        return Intervention.LANE_CHANGE_LEFT if step == 1 else Intervention.LANE_CHANGE_RIGHT
    lane = traci.vehicle.getLaneID(ego)
    to_end = traci.lane.getLength(lane) - 0.5 - traci.vehicle.getLanePosition(ego)
    speed = traci.vehicle.getSpeed(ego)
    if to_end > 1.0 and speed**2 / (2 * to_end) <= cfg.stop_max_decel_mps2:
        return Intervention.STOP_BEFORE_JUNCTION
    return None


def _probes(traci: Any, ego: str, scene_vids: set[str], cfg: InterventionConfig) -> tuple[list[str], list[float]]:
    """Vehicles far from the ego whose remaining routes share no edge with the ego's."""
    ex, ey = traci.vehicle.getPosition(ego)
    ego_route = traci.vehicle.getRoute(ego)[traci.vehicle.getRouteIndex(ego):]
    ego_edges = set(ego_route)
    cands = []
    for v in traci.vehicle.getIDList():
        if v in scene_vids:
            continue
        x, y = traci.vehicle.getPosition(v)
        d = float(np.hypot(x - ex, y - ey))
        if d > cfg.probe_min_distance_m:
            cands.append((d, v))
    cands.sort()
    out: list[str] = []
    dist: list[float] = []
    for d, v in cands:
        if len(out) >= cfg.max_probes:
            break
        route = traci.vehicle.getRoute(v)[traci.vehicle.getRouteIndex(v):]
        if ego_edges.isdisjoint(route):
            out.append(v)
            dist.append(d)
    return out, dist


def _vehicle_length(traci: Any, vid: str) -> float:
    # the value the recorder uses (vehicle type length), so positions are reproduced bit for bit
    return float(traci.vehicletype.getLength(traci.vehicle.getTypeID(vid)))


def _agent_plans(traci: Any, scene: Scene, vids: list[str], cfg: InterventionConfig) -> list[_Plan]:
    """Brake, accelerate and (where a neighbour lane allows it) lane change of the nearest vehicles."""
    vehicles = [j for j in range(1, len(vids)) if int(scene.types[j]) == AgentType.VEHICLE][: cfg.agent_plans]
    out = []
    for j in vehicles:
        out += [_Plan(Intervention.AGENT_BRAKE, j), _Plan(Intervention.AGENT_ACCELERATE, j)]
        step = _lane_change_step(traci, vids[j])
        if step is not None:
            out.append(_Plan(Intervention.AGENT_LANE_CHANGE, j, step))
    return out


def branch_scene(traci: Any, scene: Scene, cfg: InterventionConfig, network_kind: str) -> CounterfactualRecord:
    """Fork every branch of a scene from the running simulation (at the scene's current step).

    Args:
        traci: the libsumo module, its simulation at the scene's current step.
        scene: the scene (its ids are SUMO vehicle ids; ``future_xy`` is the factual future).
        cfg: which branches.
        network_kind: stored in the record.

    Returns:
        The scene's record.

    Raises:
        BranchPointError: the no-intervention branch differs from ``scene.future_xy`` (not checked
            with ``cfg.reseed_streams``: branch 0 is then the perturbed factual).
        RuntimeError: a scene agent is not in the simulation, or a branch failed.
    """
    assert scene.future_xy is not None and scene.future_valid is not None
    f = scene.future_xy.shape[1]
    vids = [str(int(i)) for i in scene.ids]
    present = set(traci.vehicle.getIDList())
    missing = [v for v in vids if v not in present]
    if missing:
        raise RuntimeError(f"scene agents {missing[:5]} are not in the simulation at the branch step")
    ego = vids[0]
    lengths = np.asarray([_vehicle_length(traci, v) for v in vids])
    follower, gap = traci.vehicle.getFollower(ego, cfg.follower_max_gap_m)
    follower_index = vids.index(follower) if follower in vids and 0 <= gap <= cfg.follower_max_gap_m else -1
    probes, probe_dist = _probes(traci, ego, set(vids), cfg)
    probe_lengths = np.asarray([_vehicle_length(traci, v) for v in probes], dtype=np.float64)
    plans = [_Plan(Intervention.NONE, -1)]
    if cfg.ego_plans:
        plans += [_Plan(Intervention.BRAKE, 0), _Plan(Intervention.ACCELERATE, 0)]
        third = _third_plan(traci, ego, cfg)
        if third is not None:
            plans.append(_Plan(third, 0))
    plans += [_Plan(Intervention.REMOVE, j) for j in range(1, min(len(vids), cfg.max_removals + 1))]
    plans += _agent_plans(traci, scene, vids, cfg)
    if probes and cfg.placebo and not cfg.reseed_streams:
        plans.append(_Plan(Intervention.PLACEBO_REMOVE, -1))
    results = [_fork_branch(traci, p, vids, lengths, probes, probe_lengths, cfg, f) for p in plans]
    plans = [p for p, r in zip(plans, results, strict=True) if r["applied"]]  # infeasible plans are dropped
    results = [r for r in results if r["applied"]]
    a = len(vids)
    xy = np.stack([r["xy"] for r in results])
    valid = np.stack([r["valid"] for r in results])
    if not cfg.reseed_streams and not (np.array_equal(valid[0, :a], scene.future_valid)
            and np.array_equal(xy[0, :a], np.where(scene.future_valid[..., None], scene.future_xy, 0.0))):
        err = float(np.abs(xy[0, :a] - scene.future_xy).max())
        raise BranchPointError(f"no-intervention branch differs from the factual future (max {err:.3g} m)")
    return CounterfactualRecord(
        kind=np.asarray([p.kind for p in plans], dtype=np.int64),
        agent=np.asarray([p.agent for p in plans], dtype=np.int64),
        future_xy=xy[:, :a],
        future_valid=valid[:, :a],
        query_speed_mps=np.stack([r["query_speed"] for r in results]),
        query_lane_index=np.stack([r["query_lane"] for r in results]),
        collision=np.asarray([r["collision"] for r in results], dtype=bool),
        follower_index=follower_index,
        follower_gap_m=float(gap) if follower_index >= 0 else float("nan"),
        probe_ids=np.asarray([int(v) for v in probes], dtype=np.int64),
        probe_distance_m=np.asarray(probe_dist, dtype=np.float32),
        probe_xy=xy[:, a:],
        probe_valid=valid[:, a:],
        network_kind=network_kind,
    )


def branch_unit_scenes(cmd: Sequence[str], pairs: Sequence[tuple[Scene, SceneStats]], cfg: InterventionConfig,
                       network_kind: str) -> list[CounterfactualRecord]:
    """Pass 2: re-run a unit's simulation and branch every scene at its cut step.

    Args:
        cmd: the SUMO command of pass 1 (`generate.simulate_unit`).
        pairs: its (scene, stats) pairs (``stats.cut_frame`` says where to branch).
        cfg: which branches.
        network_kind: stored in the records.

    Returns:
        One record per scene, in the order of ``pairs``.
    """
    import libsumo as traci

    order = sorted(range(len(pairs)), key=lambda i: pairs[i][1].cut_frame)
    if pairs and pairs[order[0]][1].cut_frame < 0:
        raise ValueError("scene stats lack the cut frame")
    records: dict[int, CounterfactualRecord] = {}
    traci.start(list(cmd))
    try:
        step = 0
        for i in order:
            target = pairs[i][1].cut_frame * STEPS_PER_FRAME
            while step < target:
                traci.simulationStep()
                step += 1
            records[i] = branch_scene(traci, pairs[i][0], cfg, network_kind)
    finally:
        traci.close()
    return [records[i] for i in range(len(pairs))]


# ---------------------------------------------------------------------------------------------
# the run: units, shards, index


def record_bytes(records: Sequence[CounterfactualRecord]) -> bytes:
    """Serialise the records of a shard (deterministic bytes; scene i under prefix ``s{i:04d}/``).

    Args:
        records: one per scene of the shard, in shard order.

    Returns:
        The ``.npz`` content.
    """
    members: dict[str, np.ndarray[Any, Any]] = {}
    for i, rec in enumerate(records):
        members.update(rec.to_npz_dict(prefix=f"s{i:04d}/"))
    return arrays_zip_bytes(members)


def read_records(path: str | os.PathLike[str], record: Mapping[str, Any] | None = None) -> list[CounterfactualRecord]:
    """Read the records of a ``cf-XXXXX.npz`` file, checked against its shard's index record.

    Args:
        path: the file.
        record: the index record of its shard; None looks it up in the folder's index (a file the
            index does not list is read unchecked).

    Returns:
        Records in scene order.

    Raises:
        ShardError: missing or corrupt file (message names it).
        DataFolderError: its sha256, record count or branches per scene differ from the index record.
    """
    p = Path(path)
    if record is None:
        found = listed_record(p)
        record = found[0] if found is not None and found[1] == "counterfactual_" else None
    if record is not None:
        verify_file(p, record, "counterfactual_")
    try:
        data = read_npz_arrays(p)
        prefixes = sorted({k.split("/", 1)[0] for k in data})
        records = [CounterfactualRecord.from_npz_dict(data, prefix=f"{pre}/") for pre in prefixes]
    except FileNotFoundError as e:
        raise ShardError(f"{p}: counterfactual file is missing") from e
    except ValueError as e:  # SceneError is a ValueError
        raise ShardError(f"{p}: corrupt counterfactual file ({type(e).__name__}: {e})") from e
    if record is not None:
        verify_counts(p, record, "records", [r.num_branches for r in records], "num_scenes", "branches_per_scene")
    return records


def run_counterfactual_unit(unit: Unit, cfg: CounterfactualConfig, out_dir: Path,
                            skip: frozenset[int]) -> UnitResult:
    """Simulate a unit, branch its scenes and write scene + counterfactual shards (except ``skip``).

    Args:
        unit: the unit.
        cfg: run arguments.
        out_dir: data folder.
        skip: shard numbers already complete.

    Returns:
        Index entries of the shards written.
    """
    t0 = time.perf_counter()
    pairs, facts, cmd = simulate_unit(unit, cfg.base, out_dir / NETWORK_DIR)
    wanted = [i for i, (k, n) in enumerate(unit.shards) if k not in skip]
    starts = np.cumsum([0] + [n for _, n in unit.shards])
    branch_pairs = [pairs[j] for i in wanted for j in range(starts[i], starts[i + 1])]
    recs = iter(branch_unit_scenes(cmd, branch_pairs, cfg.interventions, str(facts["network_kind"])))
    records = []
    for i in wanted:
        k, n = unit.shards[i]
        chunk = list(pairs[starts[i]: starts[i + 1]])
        cf = [next(recs) for _ in range(n)]
        data = record_bytes(cf)
        write_bytes_atomic(out_dir / cf_name(k), data)
        rec = write_scene_shard(out_dir, unit, k, chunk, facts)
        rec.update({"counterfactual_file": cf_name(k), "counterfactual_sha256": sha256_bytes(data),
                    "branches_per_scene": [r.num_branches for r in cf]})
        records.append(rec)
    return UnitResult(unit=unit.index, records=records, seconds=time.perf_counter() - t0,
                      sim_time_s=float(facts["sim_time_s"]))


def _cf_worker(job: tuple[Unit, CounterfactualConfig, Path, frozenset[int]]) -> UnitResult:
    return run_counterfactual_unit(*job)


def _summarize_cf(records: list[dict[str, Any]]) -> dict[str, Any]:
    out = summarize(records)
    branches = [b for r in records for b in r.get("branches_per_scene", [])]
    out["mean_branches_per_scene"] = float(np.mean(branches)) if branches else 0.0
    return out


def base_index(cfg: CounterfactualConfig) -> dict[str, Any]:
    """The index fields that define a counterfactual folder.

    Args:
        cfg: run arguments.

    Returns:
        The fields (``generator_version``, ``arguments``, descriptions).
    """
    from cbp_prio.sources.sumo.generate import _base_index

    index = _base_index(cfg.base)
    index["generator_version"] = COUNTERFACTUAL_VERSION
    index["arguments"] = cfg.to_json()
    # without agent plans, the listing of the folders made before they existed (the index stays as it was)
    listed = [k for k in Intervention if cfg.interventions.agent_plans or k not in AGENT_PLANS]
    index["counterfactual"] = {
        "record_format_version": RECORD_FORMAT_VERSION,
        "file_pattern": CF_PATTERN,
        "interventions": {k.name: int(k) for k in listed},
        "definitions": "see cbp_prio/sources/sumo/counterfactual.py module docstring",
    }
    return index


def generate_counterfactuals(
    out_dir: Path,
    cfg: CounterfactualConfig,
    workers: int = 1,
    progress: bool = True,
    executor: str = "local",
    ray_address: str | None = None,
) -> dict[str, Any]:
    """Generate (or resume) a counterfactual folder.

    Args:
        out_dir: data folder.
        cfg: run arguments.
        workers: processes / Ray CPUs (every unit runs in its own process: it forks).
        progress: show a progress bar.
        executor: ``"local"`` or ``"ray"``.
        ray_address: Ray cluster address (None: a local instance).

    Returns:
        The final index.
    """
    return run_units(out_dir, base_index(cfg), plan_units(cfg.base), cfg, _cf_worker, _summarize_cf,
                     workers=workers, progress=progress, executor=executor, ray_address=ray_address, isolate=True,
                     command="cbp-prio counterfactuals")


# ---------------------------------------------------------------------------------------------
# reading


def index_has_agent_plans(index: Mapping[str, Any]) -> bool:
    """Whether a counterfactual folder's index says it was made with ``--agent-plans``.

    Args:
        index: the folder's index (`load_index`).

    Returns:
        Whether its arguments ask for agent plans.
    """
    args = index.get("arguments")
    return bool(isinstance(args, dict) and (args.get("interventions") or {}).get("agent_plans"))


def iter_counterfactuals(
    data_dir: str | os.PathLike[str], index: Mapping[str, Any] | None = None
) -> Iterator[tuple[Scene, CounterfactualRecord]]:
    """Iterate over (scene, record) pairs of a counterfactual folder, in index order.

    Args:
        data_dir: the folder.
        index: a snapshot of its index (`load_index`) to read; None reads the index once when the
            iteration starts. Pass one snapshot to every pass over a folder that a generator may
            still be writing, so that all passes see the same shards.

    Yields:
        (scene with its factual future, its counterfactual record).

    Raises:
        ShardError: not a counterfactual folder, or a missing/corrupt/mismatched file.
        DataFolderError: a shard or counterfactual file differs from its index record.
    """
    index = load_index(data_dir) if index is None else index
    for rec in index["shards"]:
        path = Path(data_dir) / rec["file"]
        if "counterfactual_file" not in rec:
            raise ShardError(f"{path}: no counterfactual_file in its index record; not a counterfactual folder")
        scenes = read_shard(path, rec)
        cfs = read_records(Path(data_dir) / rec["counterfactual_file"], rec)
        if len(cfs) != len(scenes):
            raise ShardError(f"{path}: {len(scenes)} scenes but {len(cfs)} counterfactual records")
        for scene, cf in zip(scenes, cfs, strict=True):
            if cf.future_xy.shape[1] != scene.num_agents:
                raise ShardError(f"{path}: a record has {cf.future_xy.shape[1]} agents, its scene {scene.num_agents}")
            yield scene, cf


def record_branches(record: CounterfactualRecord) -> list[Branch]:
    """The branches of a record (branch 0, the factual re-run, included).

    Args:
        record: a scene's record.

    Returns:
        One `Branch` per branch.
    """
    out = []
    for b in range(record.num_branches):
        q = max(int(record.agent[b]), 0)
        out.append(Branch(
            kind=Intervention(int(record.kind[b])),
            agent=int(record.agent[b]),
            query_future_xy=record.future_xy[b, q],
            query_future_valid=record.future_valid[b, q],
            future_xy=record.future_xy[b],
            future_valid=record.future_valid[b],
        ))
    return out


def iter_branches(
    data_dir: str | os.PathLike[str], kinds: frozenset[Intervention] = EGO_PLANS
) -> Iterator[tuple[Scene, Branch]]:
    """Iterate over (scene, branch) pairs, e.g. ego plans as interventional training samples.

    A training sample: the scene's history (``scene``, unchanged), the branch's ego future as the
    query (``branch.query_future_xy``, agent 0), the others' counterfactual futures as targets
    (``branch.future_xy[1:]`` with ``branch.future_valid[1:]``).

    Args:
        data_dir: a counterfactual folder.
        kinds: the interventions wanted (default: the ego plans).

    Yields:
        (scene, branch).
    """
    for scene, record in iter_counterfactuals(data_dir):
        for br in record_branches(record):
            if br.kind in kinds:
                yield scene, br
