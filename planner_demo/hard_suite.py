"""The ``hard`` scenario suite: dense, interactive SUMO families where one agent's reaction decides.

Six families (`HARD_FAMILIES`), each a registered scenario of `planner_demo.scenarios` built from the
same networks as the easy suite (`planner_demo.scenarios.scenario_network`) and seeded per episode:

- ``zipper_merge``: highway on-ramp; the ego merges from the acceleration lane into a dense main
  line while vehicles on the ramp merge too, and the main-line vehicle behind the gap closes it
  (`CloseGap`);
- ``cut_in``: dense highway; an assertive driver in a neighbouring lane cuts into the ego's gap and
  drives slower than the ego (`CutIn`);
- ``unprotected_left``: the ego turns left across a dense oncoming stream (permissive green or a
  priority junction) with background traffic; some drivers ignore foes already in the junction
  (``jmIgnoreJunctionFoeProb``) or with the right of way (``jmIgnoreFoeProb``);
- ``roundabout_entry``: busy roundabout whose entering drivers are impatient (``impatience``,
  short ``jmTimegapMinor``, ``jmIgnoreFoeProb``);
- ``chain_braking``: dense highway; the vehicle two ahead of the ego brakes hard (`BrakeAhead`,
  rank 2) behind a leader with a long reaction time;
- ``dense_urban``: grid network with randomTrips demand several times the easy suite's, a long
  warm-up, 30-80 agents within 100 m of the ego.

Every knob is a field of a frozen dataclass (`FamilyKnobs`, `DriverPopulation`, `DriverClass`) with
its documented default; `HARD_KNOBS` holds the suite's, and `knobs_digest` tags episode folders and
study records with them, so that changing a knob never reuses files or episodes built with another.
A calibration round with other knobs needs no code change: `knobs_from_dict` reads overrides (the
``knobs`` block of a study's report, or any part of it) and `use_knobs` makes them the active knobs
while episodes are built (``python -m planner_demo.experiment --knobs FILE``).

Drivers are sampled per episode (`write_population`): a ``vTypeDistribution`` ``mix`` of ``types``
equally likely vTypes, each *imperfect* with probability ``imperfect_share`` (drawn per episode),
its attributes drawn uniformly from its class's ranges. SUMO's vType attributes (sumo.dlr.de
"Definition of Vehicles, Vehicle Types, and Routes", "Car-Following Models", "Junction Model
Parameters", "Lane-Changing Models"):

- ``actionStepLength`` [s]: how often the driver decides (its reaction time; a multiple of the step);
- ``sigma``: driver imperfection (Krauss: random deceleration, 0 = perfect);
- ``tau`` [s]: desired time headway; ``minGap`` [m]: standstill gap;
- ``accel``, ``decel``, ``emergencyDecel`` [m/s^2];
- ``speedFactor``: the driver's speed over the limit (a normal distribution, mean drawn);
- ``impatience`` (0..1): waiting makes the driver accept gaps that force foes to brake;
- ``jmIgnoreFoeProb`` with ``jmIgnoreFoeSpeed`` [m/s]: chance of ignoring foes with the right of way
  that are slower than that speed; ``jmIgnoreJunctionFoeProb``: chance of ignoring foes already
  inside the junction; ``jmTimegapMinor`` [s]: the gap a driver on a minor road accepts;
- ``lcAssertive`` (>= 1 accepts smaller gaps), ``lcCooperative`` (0..1, willingness to make room),
  ``lcSpeedGain`` (eagerness to change for speed), ``lcImpatience`` (assertiveness grows with waiting).

Careful drivers follow EIDM or IDM, imperfect ones Krauss (whose ``sigma`` is the imperfection).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.io_utils import write_text_atomic
from cbp_prio.sources.sumo.demand import demand_spec
from cbp_prio.sources.sumo.network_map import load_network_map
from planner_demo.scenarios import (
    EGO_ROUTE,
    SUITES,
    BrakeAhead,
    CloseGap,
    CutIn,
    ScenarioFiles,
    ScriptedEvent,
    background_trips,
    episode_dir,
    follow_main,
    left_turn_layout,
    long_route,
    register_scenario,
    roundabout_arms,
    roundabout_path,
    scenario_network,
    write_routes,
)

Range = tuple[float, float]
"""A uniform range (low, high)."""


@dataclass(frozen=True)
class DriverClass:
    """Uniform ranges of SUMO vType attributes for one class of drivers (the module docstring).

    Attributes:
        action_step_s: ``actionStepLength`` [s], rounded to the 0.1 s SUMO step.
        sigma: ``sigma``.
        tau_s: ``tau`` [s].
        min_gap_m: ``minGap`` [m].
        accel_mps2: ``accel``.
        decel_mps2: ``decel``.
        emergency_decel_mps2: ``emergencyDecel``.
        speed_factor: mean of ``speedFactor`` (deviation 0.08).
        impatience: ``impatience``.
        jm_ignore_foe_prob: ``jmIgnoreFoeProb``.
        jm_ignore_foe_speed_mps: ``jmIgnoreFoeSpeed``.
        jm_ignore_junction_foe_prob: ``jmIgnoreJunctionFoeProb``.
        jm_timegap_minor_s: ``jmTimegapMinor``.
        lc_assertive: ``lcAssertive``.
        lc_cooperative: ``lcCooperative``.
        lc_speed_gain: ``lcSpeedGain``.
        lc_impatience: ``lcImpatience``.
    """

    action_step_s: Range = (0.1, 0.3)
    sigma: Range = (0.0, 0.2)
    tau_s: Range = (1.0, 1.8)
    min_gap_m: Range = (2.0, 3.0)
    accel_mps2: Range = (2.0, 3.0)
    decel_mps2: Range = (4.0, 5.5)
    emergency_decel_mps2: Range = (8.0, 9.0)
    speed_factor: Range = (0.9, 1.1)
    impatience: Range = (0.0, 0.3)
    jm_ignore_foe_prob: Range = (0.0, 0.0)
    jm_ignore_foe_speed_mps: Range = (0.0, 0.0)
    jm_ignore_junction_foe_prob: Range = (0.0, 0.0)
    jm_timegap_minor_s: Range = (1.0, 2.0)
    lc_assertive: Range = (1.0, 1.5)
    lc_cooperative: Range = (0.7, 1.0)
    lc_speed_gain: Range = (0.5, 1.5)
    lc_impatience: Range = (0.0, 0.0)


IMPERFECT: Final = DriverClass(
    action_step_s=(0.5, 1.0), sigma=(0.5, 0.9), tau_s=(0.4, 0.9), min_gap_m=(0.5, 1.5), accel_mps2=(2.5, 3.5),
    decel_mps2=(3.0, 4.5), emergency_decel_mps2=(6.0, 8.0), speed_factor=(1.05, 1.3), impatience=(0.5, 1.0),
    jm_ignore_foe_prob=(0.1, 0.5), jm_ignore_foe_speed_mps=(5.0, 13.0), jm_ignore_junction_foe_prob=(0.2, 0.8),
    jm_timegap_minor_s=(0.2, 0.8), lc_assertive=(2.0, 5.0), lc_cooperative=(0.0, 0.2), lc_speed_gain=(2.0, 5.0),
    lc_impatience=(0.5, 1.0),
)
"""Drivers imperfect enough to make collisions possible: late reactions, short headways, dawdling,
forcing in at junctions and in lane changes."""


@dataclass(frozen=True)
class DriverPopulation:
    """The drivers of one episode: careful and imperfect classes mixed.

    Attributes:
        careful: the careful class.
        imperfect: the imperfect class.
        imperfect_share: each vType is imperfect with a probability drawn from this range per episode.
        types: vTypes in the distribution (equally likely).
    """

    careful: DriverClass = DriverClass()
    imperfect: DriverClass = IMPERFECT
    imperfect_share: Range = (0.2, 0.4)
    types: int = 12


_ATTRIBUTES: Final = (
    ("actionStepLength", "action_step_s", ".1f"), ("sigma", "sigma", ".2f"), ("tau", "tau_s", ".2f"),
    ("minGap", "min_gap_m", ".2f"), ("accel", "accel_mps2", ".2f"), ("decel", "decel_mps2", ".2f"),
    ("emergencyDecel", "emergency_decel_mps2", ".2f"), ("impatience", "impatience", ".2f"),
    ("jmIgnoreFoeProb", "jm_ignore_foe_prob", ".3f"), ("jmIgnoreFoeSpeed", "jm_ignore_foe_speed_mps", ".1f"),
    ("jmIgnoreJunctionFoeProb", "jm_ignore_junction_foe_prob", ".3f"),
    ("jmTimegapMinor", "jm_timegap_minor_s", ".2f"), ("lcAssertive", "lc_assertive", ".2f"),
    ("lcCooperative", "lc_cooperative", ".2f"), ("lcSpeedGain", "lc_speed_gain", ".2f"),
    ("lcImpatience", "lc_impatience", ".2f"),
)
"""(SUMO attribute, `DriverClass` field, format) of every sampled attribute."""


def write_population(path: Path, rng: np.random.Generator, population: DriverPopulation) -> list[bool]:
    """Write the ``mix`` vType distribution of one episode's drivers (atomically).

    Args:
        path: destination ``.add.xml``.
        rng: the episode's generator.
        population: the classes and the share of imperfect drivers.

    Returns:
        Per vType whether it is imperfect.
    """
    share = float(rng.uniform(*population.imperfect_share))
    lines = ["<additional>", '  <vTypeDistribution id="mix">']
    imperfect: list[bool] = []
    for i in range(population.types):
        bad = bool(rng.random() < share)
        cls = population.imperfect if bad else population.careful
        model = "Krauss" if bad else ("EIDM" if rng.random() < 0.5 else "IDM")
        values = {name: float(rng.uniform(*getattr(cls, key))) for name, key, _ in _ATTRIBUTES}
        values["actionStepLength"] = max(0.1, round(values["actionStepLength"] * 10) / 10)
        speed = float(rng.uniform(*cls.speed_factor))
        attrs = " ".join(f'{name}="{values[name]:{fmt}}"' for name, _, fmt in _ATTRIBUTES)
        lines.append(
            f'    <vType id="{"imp" if bad else "drv"}{i}" vClass="passenger" probability="{1 / population.types:.4f}" '
            f'carFollowModel="{model}" length="{rng.uniform(4.0, 5.0):.2f}" width="{rng.uniform(1.7, 1.95):.2f}" '
            f'speedFactor="normc({speed:.2f},0.08,0.6,1.6)" {attrs}/>'
        )
        imperfect.append(bad)
    lines += ["  </vTypeDistribution>", "</additional>", ""]
    write_text_atomic(path, "\n".join(lines))
    return imperfect


@dataclass(frozen=True)
class FamilyKnobs:
    """The knobs of one hard family (each family reads the ones it uses; ranges are drawn per episode).

    Attributes:
        population: the drivers.
        flow_vph: main flow per lane (highways), of the oncoming stream (left turn) or per arm pair
            (roundabout) [vehicles/hour].
        side_flow_vph: the on-ramp's flow (zipper merge) [vehicles/hour].
        demand_factor: background randomTrips demand over the easy suite's (left turn, dense urban).
        event_at_s: when the scripted event may start, after the ego's insertion [s].
        event_speed_mps: `BrakeAhead` target speed; `CutIn` / `CloseGap` speed difference [m/s].
        event_slow_down_s: `BrakeAhead` time to reach the target speed [s].
        event_hold_s: how long the scripted driver is held [s].
        event_gap_m: `CutIn` gap range ahead of the ego; `CloseGap` largest gap behind [m].
        depart_before_m: the ego starts this far before the end of its first edge (ramp, roundabout
            arm) [m].
        warmup_s: simulated time before the ego's insertion (None: the loop's) [s].
    """

    population: DriverPopulation = field(default_factory=DriverPopulation)
    flow_vph: Range = (0.0, 0.0)
    side_flow_vph: Range = (0.0, 0.0)
    demand_factor: Range = (1.0, 1.0)
    event_at_s: Range = (0.0, 0.0)
    event_speed_mps: Range = (0.0, 0.0)
    event_slow_down_s: Range = (2.0, 2.0)
    event_hold_s: Range = (4.0, 4.0)
    event_gap_m: Range = (0.0, 0.0)
    depart_before_m: Range = (60.0, 90.0)
    warmup_s: float | None = None


HARD_KNOBS: Final[dict[str, FamilyKnobs]] = {
    "zipper_merge": FamilyKnobs(
        population=DriverPopulation(imperfect_share=(0.3, 0.5)), flow_vph=(1300.0, 1800.0),
        side_flow_vph=(300.0, 600.0), event_at_s=(1.0, 4.0), event_speed_mps=(2.0, 5.0), event_hold_s=(4.0, 6.0),
        event_gap_m=(30.0, 30.0), depart_before_m=(60.0, 110.0),
    ),
    "cut_in": FamilyKnobs(
        population=DriverPopulation(imperfect_share=(0.3, 0.5)), flow_vph=(1400.0, 1900.0),
        event_at_s=(2.0, 6.0), event_speed_mps=(1.0, 4.0), event_hold_s=(5.0, 5.0), event_gap_m=(3.0, 12.0),
    ),
    "unprotected_left": FamilyKnobs(
        population=DriverPopulation(imperfect_share=(0.25, 0.45)), flow_vph=(900.0, 1400.0),
        demand_factor=(1.3, 1.8),
    ),
    "roundabout_entry": FamilyKnobs(
        population=DriverPopulation(imperfect_share=(0.4, 0.6)), flow_vph=(140.0, 220.0),
        depart_before_m=(50.0, 80.0),
    ),
    "chain_braking": FamilyKnobs(
        population=DriverPopulation(imperfect_share=(0.4, 0.6)), flow_vph=(1500.0, 2000.0),
        event_at_s=(4.0, 8.0), event_speed_mps=(0.0, 3.0), event_slow_down_s=(1.5, 3.0), event_hold_s=(3.0, 6.0),
    ),
    "dense_urban": FamilyKnobs(
        population=DriverPopulation(imperfect_share=(0.25, 0.45)), demand_factor=(2.5, 3.5), warmup_s=60.0,
    ),
}
"""The suite's knobs (the first calibration's starting point)."""
HARD_FAMILIES: Final = tuple(HARD_KNOBS)
"""The hard suite's scenario names."""
SUITES["hard"] = HARD_FAMILIES


_active_knobs: dict[str, FamilyKnobs] = dict(HARD_KNOBS)
"""The knobs episodes are built with now (`use_knobs` swaps them)."""


def active_knobs() -> dict[str, FamilyKnobs]:
    """The knobs episodes are built with now: `HARD_KNOBS` unless inside `use_knobs`.

    Returns:
        Family -> knobs (a copy).
    """
    return dict(_active_knobs)


@contextmanager
def use_knobs(knobs: Mapping[str, FamilyKnobs] | None) -> Iterator[None]:
    """Build episodes with other knobs inside the block (None: `HARD_KNOBS`); restored on exit.

    Args:
        knobs: family -> knobs for every family (`knobs_from_dict` completes partial ones).

    Raises:
        ValueError: a family is missing or unknown.
    """
    global _active_knobs
    chosen = dict(HARD_KNOBS if knobs is None else knobs)
    if set(chosen) != set(HARD_KNOBS):
        raise ValueError(f"knobs: expected the families {sorted(HARD_KNOBS)}, got {sorted(chosen)}")
    before = _active_knobs
    _active_knobs = chosen
    try:
        yield
    finally:
        _active_knobs = before


def _replace_fields(base: Any, changes: Mapping[str, Any], where: str) -> Any:
    """``base`` (a knobs dataclass) with ``changes`` applied, nested dataclasses merged recursively."""
    fields = {f.name: f for f in dataclasses.fields(base)}
    updates: dict[str, Any] = {}
    for name, value in changes.items():
        if name not in fields:
            raise ValueError(f"knobs: {where} has no field {name!r} (fields: {', '.join(fields)})")
        current = getattr(base, name)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, Mapping):
                raise ValueError(f"knobs: {where}.{name} must be an object, got {value!r}")
            updates[name] = _replace_fields(current, value, f"{where}.{name}")
        elif isinstance(current, tuple):
            if not (isinstance(value, (list, tuple)) and len(value) == 2 and all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)) or value[0] > value[1]:
                raise ValueError(f"knobs: {where}.{name} must be a range [low, high] with low <= high, got {value!r}")
            updates[name] = (float(value[0]), float(value[1]))
        elif current is None or isinstance(current, float):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
                raise ValueError(f"knobs: {where}.{name} must be a number, got {value!r}")
            updates[name] = None if value is None else float(value)
        elif isinstance(current, int):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"knobs: {where}.{name} must be a positive integer, got {value!r}")
            updates[name] = value
        else:  # pragma: no cover - every knob is a range, a number or a dataclass
            raise ValueError(f"knobs: {where}.{name} cannot be set")
    return dataclasses.replace(base, **updates)


def knobs_from_dict(overrides: Mapping[str, Any]) -> dict[str, FamilyKnobs]:
    """Every family's knobs: `HARD_KNOBS` with the given fields replaced.

    Args:
        overrides: family -> the fields to change, nested like `dataclasses.asdict` of `FamilyKnobs`
            (ranges as ``[low, high]``); the ``knobs`` block of a study's ``planner_experiment.json``
            reproduces its knobs (its ``digest`` entry, if present, must match them).

    Returns:
        Family -> knobs, for every family.

    Raises:
        ValueError: an unknown family or field, a malformed value, or a ``digest`` the knobs do not have.
    """
    knobs = dict(HARD_KNOBS)
    for family, changes in overrides.items():
        if family == "digest":
            continue
        if family not in HARD_KNOBS:
            raise ValueError(f"knobs: unknown family {family!r} (families: {', '.join(HARD_KNOBS)})")
        if not isinstance(changes, Mapping):
            raise ValueError(f"knobs: {family} must be an object, got {changes!r}")
        knobs[family] = _replace_fields(HARD_KNOBS[family], changes, family)
    digest = overrides.get("digest")
    if digest is not None and digest != knobs_digest(knobs):
        raise ValueError(f"knobs: the file's digest {digest} is not that of its knobs ({knobs_digest(knobs)}): "
                         "a knob was edited without removing the digest, or the suite's defaults changed")
    return knobs


def read_knobs_file(path: Path) -> tuple[dict[str, FamilyKnobs], str]:
    """The knobs of a ``--knobs`` file (`knobs_from_dict` of its JSON) and its overrides as canonical JSON.

    Args:
        path: the file.

    Returns:
        Family -> knobs for every family, and the file's overrides as sorted-key JSON text (what worker
        processes receive and give to `knobs_from_dict` again).

    Raises:
        ValueError: the file cannot be read, is not JSON, or `knobs_from_dict` refuses it (the message names
            the file).
    """
    try:
        text = json.dumps(json.loads(Path(path).read_text()), sort_keys=True)
        return knobs_from_dict(json.loads(text)), text
    except (OSError, ValueError) as e:  # JSONDecodeError is a ValueError
        raise ValueError(f"--knobs {path}: {e}") from e


def knobs_digest(knobs: Mapping[str, FamilyKnobs] | None = None) -> str:
    """A short tag of the knobs (episode folders and study records carry it).

    Args:
        knobs: knobs per family (None: the active ones, `active_knobs`).

    Returns:
        8 hex digits of the SHA-256 of their JSON.
    """
    knobs = _active_knobs if knobs is None else knobs
    text = json.dumps({k: dataclasses.asdict(v) for k, v in sorted(knobs.items())}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:8]


def _setup(name: str, kind: str, seed: int, workdir: Path, salt: int) -> tuple[Path, Any, np.random.Generator,
                                                                              Path, FamilyKnobs, Path]:
    """Network, generator, episode folder, knobs and the written driver population of one episode."""
    knobs = _active_knobs[name]
    net_file, net = scenario_network(kind, seed, workdir)
    rng = np.random.default_rng([seed, salt])
    d = episode_dir(workdir, f"{name}-{knobs_digest()}", seed)
    add = d / "vtypes.add.xml"
    write_population(add, rng, knobs.population)
    return net_file, net, rng, d, knobs, add


def _u(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _main_line_flow(net: Any, d: Path, rng: np.random.Generator, k: FamilyKnobs) -> tuple[list[str], int]:
    """The ego's route along a highway's main line with a flow of ``flow_vph`` per lane on it."""
    main = follow_main(net, "m0")
    lanes = int(net.getEdge("m0").getLaneNumber())
    flows = [("main", "main", _u(rng, k.flow_vph) * lanes, 0.0)]
    write_routes(d / "ego.rou.xml", {EGO_ROUTE: main, "main": main}, flows)
    return main, lanes


def _main_line_files(
    name: str, seed: int, net_file: Path, d: Path, add: Path, main: list[str], lanes: int, rng: np.random.Generator,
    k: FamilyKnobs, event: ScriptedEvent,
) -> ScenarioFiles:
    """The files of a main-line family: the ego on a random lane 20-60 m into the first edge, one event."""
    return ScenarioFiles(
        name=name, seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml",), additional_files=(add,),
        ego_route=tuple(main), ego_depart_lane=int(rng.integers(0, lanes)), ego_depart_pos_m=float(rng.uniform(20, 60)),
        events=(event,), warmup_s=k.warmup_s,
    )


def _dense_trips(net_file: Path, d: Path, seed: int, rng: np.random.Generator, kind: str, k: FamilyKnobs) -> Path:
    """Background randomTrips ``demand_factor`` times the easy suite's demand of the network kind."""
    trips = d / "background.trips.xml"
    spec = demand_spec(rng, kind, load_network_map(net_file).total_lane_km)
    denser = dataclasses.replace(spec, period_s=spec.period_s / _u(rng, k.demand_factor))
    background_trips(net_file, trips, seed, denser)
    return trips


@register_scenario("zipper_merge")
def zipper_merge(seed: int, workdir: Path) -> ScenarioFiles:
    """Dense on-ramp merge into a closing gap (the module docstring).

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net, rng, d, k, add = _setup("zipper_merge", "highway", seed, workdir, 701)
    ramp = net.getEdge("ramp0")
    after = [e.getID() for e in ramp.getOutgoing()][0]
    ego_route = ["ramp0", *follow_main(net, after)]
    main = follow_main(net, "m0")
    lanes = net.getEdge("m0").getLaneNumber()
    routes = {EGO_ROUTE: ego_route, "main": main, "ramp": ego_route}
    flows = [("main", "main", _u(rng, k.flow_vph) * lanes, 0.0), ("ramp", "ramp", _u(rng, k.side_flow_vph), 0.0)]
    write_routes(d / "ego.rou.xml", routes, flows)
    event = CloseGap(at_s=_u(rng, k.event_at_s), side="left", max_gap_m=_u(rng, k.event_gap_m),
                     speed_delta_mps=_u(rng, k.event_speed_mps), hold_s=_u(rng, k.event_hold_s))
    return ScenarioFiles(
        name="zipper_merge", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml",),
        additional_files=(add,), ego_route=tuple(ego_route), ego_depart_lane=0,
        ego_depart_pos_m=max(0.0, ramp.getLength() - _u(rng, k.depart_before_m)), events=(event,),
        warmup_s=k.warmup_s,
    )


@register_scenario("cut_in")
def cut_in(seed: int, workdir: Path) -> ScenarioFiles:
    """Dense highway with an assertive cut-in into the ego's gap.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net, rng, d, k, add = _setup("cut_in", "highway", seed, workdir, 702)
    main, lanes = _main_line_flow(net, d, rng, k)
    gap = sorted((_u(rng, k.event_gap_m), _u(rng, k.event_gap_m)))
    event = CutIn(at_s=_u(rng, k.event_at_s), min_gap_m=gap[0], max_gap_m=max(gap[1], gap[0] + 3.0),
                  speed_delta_mps=_u(rng, k.event_speed_mps), hold_s=_u(rng, k.event_hold_s))
    return _main_line_files("cut_in", seed, net_file, d, add, main, lanes, rng, k, event)


@register_scenario("unprotected_left")
def unprotected_left(seed: int, workdir: Path) -> ScenarioFiles:
    """Left turn across a dense oncoming stream, some drivers not yielding.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net, rng, d, k, add = _setup("unprotected_left", "grid", seed, workdir, 703)
    lay = left_turn_layout(net, rng, seed)
    routes = {EGO_ROUTE: list(lay.ego_edges), "oncoming": list(lay.oncoming_edges)}
    write_routes(d / "ego.rou.xml", routes, [("oncoming", "oncoming", _u(rng, k.flow_vph), 0.0)])
    trips = _dense_trips(net_file, d, seed, rng, "grid", k)
    return ScenarioFiles(
        name="unprotected_left", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml", trips),
        additional_files=(add,), ego_route=lay.ego_edges, ego_depart_lane=0, ego_depart_pos_m=lay.depart_pos_m,
        warmup_s=k.warmup_s,
    )


@register_scenario("roundabout_entry")
def roundabout_entry(seed: int, workdir: Path) -> ScenarioFiles:
    """Busy roundabout with impatient entering drivers.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net, rng, d, k, add = _setup("roundabout_entry", "roundabout", seed, workdir, 704)
    n = roundabout_arms(net)
    ego_in = int(rng.integers(0, n))
    ego_out = (ego_in + max(1, n // 2)) % n
    routes = {EGO_ROUTE: roundabout_path(net, ego_in, ego_out)}
    flows = []
    for i in range(n):
        for j in range(n):
            if i != j:
                routes[f"r{i}_{j}"] = roundabout_path(net, i, j)
                flows.append((f"r{i}_{j}", f"r{i}_{j}", _u(rng, k.flow_vph), 0.0))
    write_routes(d / "ego.rou.xml", routes, flows)
    first = net.getEdge(f"in{ego_in}")
    return ScenarioFiles(
        name="roundabout_entry", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml",),
        additional_files=(add,), ego_route=tuple(routes[EGO_ROUTE]), ego_depart_lane=0,
        ego_depart_pos_m=max(0.0, first.getLength() - _u(rng, k.depart_before_m)), warmup_s=k.warmup_s,
    )


@register_scenario("chain_braking")
def chain_braking(seed: int, workdir: Path) -> ScenarioFiles:
    """Dense highway; the vehicle two ahead of the ego brakes hard.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net, rng, d, k, add = _setup("chain_braking", "highway", seed, workdir, 705)
    main, lanes = _main_line_flow(net, d, rng, k)
    event = BrakeAhead(at_s=_u(rng, k.event_at_s), rank=2, speed_mps=_u(rng, k.event_speed_mps),
                       slow_down_s=_u(rng, k.event_slow_down_s), hold_s=_u(rng, k.event_hold_s), hard=True)
    return _main_line_files("chain_braking", seed, net_file, d, add, main, lanes, rng, k, event)


@register_scenario("dense_urban")
def dense_urban(seed: int, workdir: Path) -> ScenarioFiles:
    """Grid network with dense randomTrips demand and a long warm-up.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net, rng, d, k, add = _setup("dense_urban", "grid", seed, workdir, 706)
    route = long_route(net, rng, min_length_m=500.0)
    write_routes(d / "ego.rou.xml", {EGO_ROUTE: route}, [])
    trips = _dense_trips(net_file, d, seed, rng, "grid", k)
    return ScenarioFiles(
        name="dense_urban", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml", trips),
        additional_files=(add,), ego_route=tuple(route), ego_depart_lane=0, ego_depart_pos_m=5.0, warmup_s=k.warmup_s,
    )
