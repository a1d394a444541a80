"""Closed-loop scenarios: a network from the scene generator's builders, demand, and an ego route.

Each scenario is a registered builder (`SCENARIOS`) taking a seed and a work folder and returning
`ScenarioFiles`. Networks come from ``cbp_prio.sources.sumo.networks.build_network`` (the network
seed is the ``seed % NETWORK_POOL``-th seed of the wanted network kind, so a handful of networks are
built and cached per scenario); drivers from its ``write_vtypes`` (the heterogeneous ``mix``):

- ``merge``: highway network; the ego starts on the first on-ramp and must merge from the
  acceleration lane (which ends) into dense main-line traffic;
- ``left_turn``: grid network; the ego turns left at a four-arm junction with an oncoming flow;
- ``roundabout``: roundabout network; the ego enters from one arm and leaves about half-way round,
  with flows between every pair of arms;
- ``car_following``: highway network, dense main-line flows; the ego's leader brakes to 2 m/s for
  6 s a few seconds after the ego enters (`ScenarioFiles.leader_brake_at_s`);
- ``random``: random network, randomTrips background demand, a long random ego route.

These five are the ``easy`` suite (`EASY_SCENARIOS`); `planner_demo.hard_suite` registers the
``hard`` suite's families (`SUITES`). A scenario may script what its drivers do
(`ScenarioFiles.events`): `BrakeAhead` (a vehicle ahead of the ego brakes), `CutIn` (a vehicle in a
neighbouring lane changes into the ego's lane in front of it), `CloseGap` (the vehicle behind the
ego in the neighbouring lane speeds up); `planner_demo.closed_loop` runs them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np

from cbp_prio.io_utils import write_text_atomic
from cbp_prio.sources.sumo.demand import demand_spec, write_trips, write_vtypes
from cbp_prio.sources.sumo.network_map import load_network_map
from cbp_prio.sources.sumo.networks import build_network, network_spec

NETWORK_POOL: Final = 4
"""Networks per scenario (the episode seed picks one)."""
EGO_TYPE: Final = "ego_type"
EGO_ROUTE: Final = "ego_route"
EASY_SCENARIOS: Final = ("merge", "left_turn", "roundabout", "car_following", "random")
"""The first study's scenarios, the ``easy`` suite."""


@dataclass(frozen=True)
class BrakeAhead:
    """A vehicle ahead of the ego (``rank`` 1: its leader, 2: the leader's leader) brakes.

    From ``at_s`` on (seconds after the ego's insertion), at the first step such a vehicle exists
    within ``look_m``, it slows to ``speed_mps`` over ``slow_down_s`` (SUMO ``slowDown``), holds that
    speed until ``hold_s`` after the start, then drives on.

    Attributes:
        at_s: earliest start [s].
        rank: 1 = the ego's leader, 2 = the vehicle ahead of it.
        speed_mps: target speed [m/s].
        slow_down_s: time to reach it [s].
        hold_s: from the start until the vehicle is released [s].
        hard: ignore the driver's own deceleration limit (SUMO speed mode without its bit 2), so the
            braking can exceed ``decel`` up to what ``slow_down_s`` asks.
        look_m: leaders farther than this are not picked [m].
    """

    at_s: float
    rank: int = 1
    speed_mps: float = 2.0
    slow_down_s: float = 2.0
    hold_s: float = 6.0
    hard: bool = False
    look_m: float = 120.0


@dataclass(frozen=True)
class CutIn:
    """A vehicle in a lane next to the ego's changes into it, in front of the ego.

    From ``at_s`` on, at the first step a vehicle of a neighbouring lane is ahead of the ego with a
    gap in [``min_gap_m``, ``max_gap_m``] (SUMO's leader distance), it is told to change into the ego's
    lane (SUMO ``changeLane``) with a lane-change mode that only avoids immediate collisions (1365:
    SUMO's default 1621 with bits 9-8 = 01), and to drive ``speed_delta_mps`` slower than the ego;
    after ``hold_s`` its own lane-change mode and speed come back.

    Attributes:
        at_s: earliest start [s].
        min_gap_m: smallest gap ahead of the ego [m].
        max_gap_m: largest gap [m].
        speed_delta_mps: it drives this much slower than the ego once it changes [m/s].
        hold_s: how long it is controlled [s].
        window_s: the event is dropped when no vehicle qualifies within this time after ``at_s`` [s].
    """

    at_s: float
    min_gap_m: float = 2.0
    max_gap_m: float = 15.0
    speed_delta_mps: float = 2.0
    hold_s: float = 5.0
    window_s: float = 10.0


@dataclass(frozen=True)
class CloseGap:
    """The vehicle behind the ego in the lane the ego merges into speeds up to close the gap.

    From ``at_s`` on, at the first step a follower within ``max_gap_m`` drives in the lane on the
    ``side`` of the ego, it is set to ``speed_delta_mps`` above the ego's speed (SUMO ``setSpeed``,
    its safe-speed checks kept) for ``hold_s``.

    Attributes:
        at_s: earliest start [s].
        side: "left" or "right" of the ego.
        max_gap_m: largest gap behind the ego [m].
        speed_delta_mps: speed above the ego's [m/s].
        hold_s: how long it is controlled [s].
        window_s: the event is dropped when no vehicle qualifies within this time after ``at_s`` [s].
    """

    at_s: float
    side: Literal["left", "right"] = "left"
    max_gap_m: float = 25.0
    speed_delta_mps: float = 3.0
    hold_s: float = 4.0
    window_s: float = 10.0


ScriptedEvent = BrakeAhead | CutIn | CloseGap
"""What a scenario may script (run by `planner_demo.closed_loop`)."""


@dataclass(frozen=True)
class ScenarioFiles:
    """Everything one episode's SUMO run needs.

    Attributes:
        name: scenario name.
        seed: episode seed.
        net_file: ``.net.xml``.
        route_files: route/trip files.
        additional_files: additional files (vTypes).
        ego_route: the ego's route edges.
        ego_depart_lane: lane index the ego is inserted on.
        ego_depart_pos_m: position on the first edge [m].
        leader_brake_at_s: seconds after the ego's insertion when its leader brakes (None: never): the
            `BrakeAhead` defaults (to 2 m/s over 2 s, for 6 s).
        events: scripted driver actions.
        warmup_s: simulated time before the ego's insertion (None: ``LoopConfig.warmup_s``).
    """

    name: str
    seed: int
    net_file: Path
    route_files: tuple[Path, ...]
    additional_files: tuple[Path, ...]
    ego_route: tuple[str, ...]
    ego_depart_lane: int
    ego_depart_pos_m: float
    leader_brake_at_s: float | None = None
    events: tuple[ScriptedEvent, ...] = ()
    warmup_s: float | None = None

    @property
    def all_events(self) -> tuple[ScriptedEvent, ...]:
        """``events``, and the `BrakeAhead` of ``leader_brake_at_s`` first when it is set."""
        lead = () if self.leader_brake_at_s is None else (BrakeAhead(at_s=self.leader_brake_at_s),)
        return lead + self.events


ScenarioBuilder = Callable[[int, Path], ScenarioFiles]
SCENARIOS: dict[str, ScenarioBuilder] = {}
SUITES: dict[str, tuple[str, ...]] = {"easy": EASY_SCENARIOS}
"""Scenario names per suite (``hard``: added by `planner_demo.hard_suite`, which the entry points import)."""


def register_scenario(name: str) -> Callable[[ScenarioBuilder], ScenarioBuilder]:
    """Decorator adding a scenario builder to `SCENARIOS`.

    Args:
        name: scenario name on the command line.

    Returns:
        The decorator.
    """

    def deco(fn: ScenarioBuilder) -> ScenarioBuilder:
        SCENARIOS[name] = fn
        return fn

    return deco


def build_scenario(name: str, seed: int, workdir: Path) -> ScenarioFiles:
    """Build (or reuse) the files of one scenario episode.

    Args:
        name: a key of `SCENARIOS`.
        seed: episode seed.
        workdir: folder for networks and demand (networks are cached in ``workdir/networks``).

    Returns:
        The scenario files.

    Raises:
        KeyError: unknown scenario.
    """
    if name not in SCENARIOS:
        raise KeyError(f"unknown scenario {name!r}; known: {sorted(SCENARIOS)}")
    return SCENARIOS[name](seed, Path(workdir).resolve())


def network_seed(kind: str, seed: int) -> int:
    """The ``seed % NETWORK_POOL``-th network seed whose kind is ``kind``.

    Args:
        kind: network kind (random, grid, roundabout, highway).
        seed: episode seed.

    Returns:
        The network seed.
    """
    want = seed % NETWORK_POOL
    found = -1
    s = 0
    while True:
        if network_spec(s).kind == kind:
            found += 1
            if found == want:
                return s
        s += 1


def scenario_network(kind: str, seed: int, workdir: Path) -> tuple[Path, Any]:
    """The episode's network of a kind (built once into ``workdir/networks``) and its sumolib object.

    Args:
        kind: network kind.
        seed: episode seed (`network_seed` picks the network).
        workdir: work folder.

    Returns:
        The ``.net.xml`` and the network read without internal edges.
    """
    import sumolib

    path, _ = build_network(network_seed(kind, seed), workdir / "networks")
    load_network_map(path)
    return path, sumolib.net.readNet(str(path), withInternal=False)


def episode_dir(workdir: Path, name: str, seed: int) -> Path:
    """The folder of one episode's demand files (created).

    Args:
        workdir: work folder.
        name: scenario name (with a version tag where its files depend on settings).
        seed: episode seed.

    Returns:
        ``workdir/episodes/<name>-<seed>``.
    """
    d = workdir / "episodes" / f"{name}-{seed}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def write_routes(path: Path, routes: dict[str, list[str]], flows: list[tuple[str, str, float, float]]) -> None:
    """Write the ego's vType, routes and flows of drivers of type ``mix`` (atomically).

    Args:
        path: destination ``.rou.xml``.
        routes: route id -> edge ids.
        flows: (flow id, route id, vehicles per hour, begin [s]).
    """
    lines = ["<routes>", f'  <vType id="{EGO_TYPE}" length="5.0" width="1.8" color="0,0.4,1" vClass="passenger"/>']
    for rid, edges in routes.items():
        lines.append(f'  <route id="{rid}" edges="{" ".join(edges)}"/>')
    for fid, rid, vph, begin in sorted(flows, key=lambda f: f[3]):
        lines.append(
            f'  <flow id="{fid}" type="mix" route="{rid}" begin="{begin:.1f}" end="3600" '
            f'vehsPerHour="{vph:.0f}" departLane="best" departSpeed="max"/>'
        )
    lines += ["</routes>", ""]
    write_text_atomic(path, "\n".join(lines))  # cells running in parallel build the same episodes


def background_trips(net_file: Path, trips: Path, seed: int, spec: Any) -> None:
    """randomTrips into ``trips`` (run inside the episode folder: it leaves side files in its cwd).

    Args:
        net_file: ``.net.xml``.
        trips: destination trips file (kept when it exists).
        seed: randomTrips seed.
        spec: a ``cbp_prio.sources.sumo.demand.DemandSpec``.
    """
    if trips.exists():
        return
    net_abs, trips_abs = net_file.resolve(), trips.resolve()
    with contextlib.chdir(trips_abs.parent):
        write_trips(net_abs, trips_abs, seed, spec, 120.0)


def _vtypes(d: Path, rng: np.random.Generator) -> Path:
    add = d / "vtypes.add.xml"
    write_vtypes(add, rng, float(rng.uniform(0.04, 0.08)))
    return add


def follow_main(net: Any, start: str, prefix: str = "m") -> list[str]:
    """The highway's main line from ``start`` on (edges whose ids start with ``prefix``).

    Args:
        net: the sumolib network.
        start: first edge id.
        prefix: id prefix of main-line edges.

    Returns:
        The edge ids.
    """
    edges = [start]
    while True:
        nxt = [e.getID() for e in net.getEdge(edges[-1]).getOutgoing() if e.getID().startswith(prefix)]
        if not nxt or nxt[0] in edges:
            return edges
        edges.append(nxt[0])


@register_scenario("merge")
def merge(seed: int, workdir: Path) -> ScenarioFiles:
    """On-ramp merge onto a highway.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net = scenario_network("highway", seed, workdir)
    rng = np.random.default_rng([seed, 601])
    d = episode_dir(workdir, "merge", seed)
    ramp = net.getEdge("ramp0")
    after = [e.getID() for e in ramp.getOutgoing()][0]
    ego_route = ["ramp0", *follow_main(net, after)]
    main = follow_main(net, "m0")
    lanes = net.getEdge("m0").getLaneNumber()
    routes = {EGO_ROUTE: ego_route, "main": main}
    flows = [("main", "main", float(rng.uniform(700, 1000)) * lanes, 0.0)]
    write_routes(d / "ego.rou.xml", routes, flows)
    return ScenarioFiles(
        name="merge", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml",),
        additional_files=(_vtypes(d, rng),), ego_route=tuple(ego_route), ego_depart_lane=0,
        ego_depart_pos_m=max(0.0, ramp.getLength() - float(rng.uniform(90, 130))),
    )


@register_scenario("car_following")
def car_following(seed: int, workdir: Path) -> ScenarioFiles:
    """Dense highway traffic with a braking leader.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net = scenario_network("highway", seed, workdir)
    rng = np.random.default_rng([seed, 602])
    d = episode_dir(workdir, "car_following", seed)
    main = follow_main(net, "m0")
    lanes = net.getEdge("m0").getLaneNumber()
    routes = {EGO_ROUTE: main, "main": main}
    flows = [("main", "main", float(rng.uniform(1300, 1700)) * lanes, 0.0)]
    write_routes(d / "ego.rou.xml", routes, flows)
    return ScenarioFiles(
        name="car_following", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml",),
        additional_files=(_vtypes(d, rng),), ego_route=tuple(main), ego_depart_lane=int(rng.integers(0, lanes)),
        ego_depart_pos_m=float(rng.uniform(20, 60)), leader_brake_at_s=float(rng.uniform(5.0, 9.0)),
    )


@register_scenario("roundabout")
def roundabout(seed: int, workdir: Path) -> ScenarioFiles:
    """Roundabout entry with circulating traffic.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net = scenario_network("roundabout", seed, workdir)
    rng = np.random.default_rng([seed, 603])
    d = episode_dir(workdir, "roundabout", seed)
    n = roundabout_arms(net)
    ego_in = int(rng.integers(0, n))
    ego_out = (ego_in + max(1, n // 2)) % n
    routes = {EGO_ROUTE: roundabout_path(net, ego_in, ego_out)}
    flows = []
    for i in range(n):
        for j in range(n):
            if i != j:
                rid = f"r{i}_{j}"
                routes[rid] = roundabout_path(net, i, j)
                flows.append((rid, rid, float(rng.uniform(90, 160)), 0.0))
    write_routes(d / "ego.rou.xml", routes, flows)
    first = net.getEdge(f"in{ego_in}")
    return ScenarioFiles(
        name="roundabout", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml",),
        additional_files=(_vtypes(d, rng),), ego_route=tuple(routes[EGO_ROUTE]), ego_depart_lane=0,
        ego_depart_pos_m=max(0.0, first.getLength() - float(rng.uniform(60, 90))),
    )


def roundabout_arms(net: Any) -> int:
    """Arms of a roundabout network (edges ``in<i>`` / ``out<i>``).

    Args:
        net: the sumolib network.

    Returns:
        The number of arms.
    """
    return len([e for e in net.getEdges() if e.getID().startswith("in")])


def roundabout_path(net: Any, i: int, j: int) -> list[str]:
    """Edges from arm ``i`` into the roundabout to arm ``j`` out of it.

    Args:
        net: the sumolib network.
        i: entry arm.
        j: exit arm.

    Returns:
        The edge ids (``["in<i>"]`` when no path exists).
    """
    res = net.getShortestPath(net.getEdge(f"in{i}"), net.getEdge(f"out{j}"))
    return [e.getID() for e in res[0]] if res and res[0] else [f"in{i}"]


def _straight_predecessor(edge: Any) -> Any | None:
    for inc in edge.getIncoming():
        for lane in inc.getLanes():
            for con in lane.getOutgoing():
                if con.getToLane().getEdge() is edge and con.getDirection() == "s":
                    return inc
    return None


def _straight_successor(edge: Any) -> Any | None:
    for lane in edge.getLanes():
        for con in lane.getOutgoing():
            if con.getDirection() == "s":
                return con.getToLane().getEdge()
    return None


@dataclass(frozen=True)
class LeftTurnLayout:
    """Where the ego turns left across an oncoming flow.

    Attributes:
        ego_edges: the ego's route (about 90 m before the junction, 150 m after it).
        oncoming_edges: the oncoming flow's route (300 m before the junction, straight on after it).
        depart_pos_m: the ego's start on its first edge, about 75 m before the junction [m].
        junction_type: SUMO type of the junction.
    """

    ego_edges: tuple[str, ...]
    oncoming_edges: tuple[str, ...]
    depart_pos_m: float
    junction_type: str


def left_turn_layout(net: Any, rng: np.random.Generator, seed: int) -> LeftTurnLayout:
    """A four-arm junction of a grid (traffic light or priority preferred) and the routes across it.

    Args:
        net: the sumolib grid network.
        rng: draws the junction (one integer).
        seed: episode seed (for the error message).

    Returns:
        The layout.

    Raises:
        RuntimeError: the network has no four-arm junction.
    """
    options = []
    for node in net.getNodes():
        inc = node.getIncoming()
        if len(inc) < 4:
            continue
        for e_in in inc:
            left = [c.getToLane().getEdge() for lane in e_in.getLanes() for c in lane.getOutgoing()
                    if c.getDirection() == "l"]
            if not left:
                continue
            opp = [o for o in inc if o is not e_in and any(
                c.getDirection() == "s" and _points_back(c.getToLane().getEdge(), e_in)
                for lane in o.getLanes() for c in lane.getOutgoing())]
            if opp:
                options.append((node.getType(), e_in, left[0], opp[0]))
    if not options:
        raise RuntimeError(f"left_turn: grid network of seed {seed} has no four-arm junction")
    preferred = [o for o in options if o[0] in ("traffic_light", "priority")] or options
    kind, e_in, e_left, e_opp = preferred[int(rng.integers(0, len(preferred)))]

    def extend_back(edge: Any, total: float) -> list[Any]:
        seq = [edge]
        while sum(e.getLength() for e in seq) < total:
            pred = _straight_predecessor(seq[0])
            if pred is None or pred in seq:
                break
            seq.insert(0, pred)
        return seq

    def extend_fwd(edge: Any, total: float) -> list[Any]:
        seq = [edge]
        while sum(e.getLength() for e in seq) < total:
            nxt = _straight_successor(seq[-1])
            if nxt is None or nxt in seq:
                break
            seq.append(nxt)
        return seq

    back = extend_back(e_in, 90.0)
    ego_edges = back + extend_fwd(e_left, 150.0)
    opp_back = extend_back(e_opp, 300.0)
    opp_out = _straight_successor(e_opp)
    opp_edges = opp_back + (extend_fwd(opp_out, 150.0) if opp_out is not None else [])
    before = sum(e.getLength() for e in back[1:])
    depart_pos = max(0.0, back[0].getLength() - max(0.0, 75.0 - before)) if len(back) > 1 else max(
        0.0, back[0].getLength() - 75.0)
    return LeftTurnLayout(ego_edges=tuple(e.getID() for e in ego_edges),
                          oncoming_edges=tuple(e.getID() for e in opp_edges),
                          depart_pos_m=float(min(depart_pos, back[0].getLength())), junction_type=str(kind))


@register_scenario("left_turn")
def left_turn(seed: int, workdir: Path) -> ScenarioFiles:
    """Left turn across an oncoming flow at a four-arm junction of a grid.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net = scenario_network("grid", seed, workdir)
    rng = np.random.default_rng([seed, 604])
    d = episode_dir(workdir, "left_turn", seed)
    lay = left_turn_layout(net, rng, seed)
    routes = {EGO_ROUTE: list(lay.ego_edges), "oncoming": list(lay.oncoming_edges)}
    flows = [("oncoming", "oncoming", float(rng.uniform(500, 800)), 0.0)]
    write_routes(d / "ego.rou.xml", routes, flows)
    trips = d / "background.trips.xml"
    nm = load_network_map(net_file)
    background_trips(net_file, trips, seed, demand_spec(rng, "grid", nm.total_lane_km))
    return ScenarioFiles(
        name="left_turn", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml", trips),
        additional_files=(_vtypes(d, rng),), ego_route=tuple(routes[EGO_ROUTE]),
        ego_depart_lane=0, ego_depart_pos_m=lay.depart_pos_m,
    )


def _points_back(edge: Any, e_in: Any) -> bool:
    """Whether ``edge`` heads roughly opposite to ``e_in`` (the oncoming direction's exit)."""
    a = np.subtract(e_in.getToNode().getCoord(), e_in.getFromNode().getCoord())
    b = np.subtract(edge.getToNode().getCoord(), edge.getFromNode().getCoord())
    return bool(np.dot(a, b) < -0.7 * np.linalg.norm(a) * np.linalg.norm(b))


def long_route(net: Any, rng: np.random.Generator, min_length_m: float = 700.0, tries: int = 40) -> list[str]:
    """The longest of up to ``tries`` shortest paths between random edges (stops once one exceeds
    ``min_length_m``).

    Args:
        net: the sumolib network.
        rng: draws the end edges.
        min_length_m: a path this long is taken at once [m].
        tries: paths tried at most.

    Returns:
        The route's edge ids (empty when no path was found).
    """
    edges = [e for e in net.getEdges() if e.allows("passenger") and e.getLength() > 60]
    best: list[str] = []
    best_len = 0.0
    for _ in range(tries):
        a, b = edges[int(rng.integers(0, len(edges)))], edges[int(rng.integers(0, len(edges)))]
        res = net.getShortestPath(a, b)
        if res and res[0] and res[1] > best_len:
            best, best_len = [e.getID() for e in res[0]], float(res[1])
        if best_len > min_length_m:
            break
    return best


@register_scenario("random")
def random_network(seed: int, workdir: Path) -> ScenarioFiles:
    """A random network with randomTrips demand and a long random ego route.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net = scenario_network("random", seed, workdir)
    rng = np.random.default_rng([seed, 605])
    d = episode_dir(workdir, "random", seed)
    best = long_route(net, rng)
    routes = {EGO_ROUTE: best}
    write_routes(d / "ego.rou.xml", routes, [])
    trips = d / "background.trips.xml"
    nm = load_network_map(net_file)
    background_trips(net_file, trips, seed, demand_spec(rng, "random", nm.total_lane_km))
    return ScenarioFiles(
        name="random", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml", trips),
        additional_files=(_vtypes(d, rng),), ego_route=tuple(best), ego_depart_lane=0,
        ego_depart_pos_m=5.0,
    )
