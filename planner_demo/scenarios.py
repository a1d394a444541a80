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
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from cbp_prio.io_utils import write_text_atomic
from cbp_prio.sources.sumo.demand import demand_spec, write_trips, write_vtypes
from cbp_prio.sources.sumo.network_map import load_network_map
from cbp_prio.sources.sumo.networks import build_network, network_spec

NETWORK_POOL: Final = 4
"""Networks per scenario (the episode seed picks one)."""
EGO_TYPE: Final = "ego_type"
EGO_ROUTE: Final = "ego_route"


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
        leader_brake_at_s: seconds after the ego's insertion when its leader brakes (None: never).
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


ScenarioBuilder = Callable[[int, Path], ScenarioFiles]
SCENARIOS: dict[str, ScenarioBuilder] = {}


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


def _net(kind: str, seed: int, workdir: Path) -> tuple[Path, Any]:
    import sumolib

    path, _ = build_network(network_seed(kind, seed), workdir / "networks")
    load_network_map(path)
    return path, sumolib.net.readNet(str(path), withInternal=False)


def _episode_dir(workdir: Path, name: str, seed: int) -> Path:
    d = workdir / "episodes" / f"{name}-{seed}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _write_routes(path: Path, routes: dict[str, list[str]], flows: list[tuple[str, str, float, float]]) -> None:
    """Routes (id -> edges) and flows (id, route, vehicles/hour, begin) of type ``mix``."""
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


def _trips(net_file: Path, trips: Path, seed: int, spec: Any) -> None:
    """randomTrips into ``trips`` (run inside the episode folder: it leaves side files in its cwd)."""
    if trips.exists():
        return
    net_abs, trips_abs = net_file.resolve(), trips.resolve()
    with contextlib.chdir(trips_abs.parent):
        write_trips(net_abs, trips_abs, seed, spec, 120.0)


def _vtypes(d: Path, rng: np.random.Generator) -> Path:
    add = d / "vtypes.add.xml"
    write_vtypes(add, rng, float(rng.uniform(0.04, 0.08)))
    return add


def _follow_main(net: Any, start: str, prefix: str = "m") -> list[str]:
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
    net_file, net = _net("highway", seed, workdir)
    rng = np.random.default_rng([seed, 601])
    d = _episode_dir(workdir, "merge", seed)
    ramp = net.getEdge("ramp0")
    after = [e.getID() for e in ramp.getOutgoing()][0]
    ego_route = ["ramp0", *_follow_main(net, after)]
    main = _follow_main(net, "m0")
    lanes = net.getEdge("m0").getLaneNumber()
    routes = {EGO_ROUTE: ego_route, "main": main}
    flows = [("main", "main", float(rng.uniform(700, 1000)) * lanes, 0.0)]
    _write_routes(d / "ego.rou.xml", routes, flows)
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
    net_file, net = _net("highway", seed, workdir)
    rng = np.random.default_rng([seed, 602])
    d = _episode_dir(workdir, "car_following", seed)
    main = _follow_main(net, "m0")
    lanes = net.getEdge("m0").getLaneNumber()
    routes = {EGO_ROUTE: main, "main": main}
    flows = [("main", "main", float(rng.uniform(1300, 1700)) * lanes, 0.0)]
    _write_routes(d / "ego.rou.xml", routes, flows)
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
    net_file, net = _net("roundabout", seed, workdir)
    rng = np.random.default_rng([seed, 603])
    d = _episode_dir(workdir, "roundabout", seed)
    arms = sorted(e.getID() for e in net.getEdges() if e.getID().startswith("in"))
    n = len(arms)
    ego_in = int(rng.integers(0, n))
    ego_out = (ego_in + max(1, n // 2)) % n

    def path(i: int, j: int) -> list[str]:
        res = net.getShortestPath(net.getEdge(f"in{i}"), net.getEdge(f"out{j}"))
        return [e.getID() for e in res[0]] if res and res[0] else [f"in{i}"]

    routes = {EGO_ROUTE: path(ego_in, ego_out)}
    flows = []
    for i in range(n):
        for j in range(n):
            if i != j:
                rid = f"r{i}_{j}"
                routes[rid] = path(i, j)
                flows.append((rid, rid, float(rng.uniform(90, 160)), 0.0))
    _write_routes(d / "ego.rou.xml", routes, flows)
    first = net.getEdge(f"in{ego_in}")
    return ScenarioFiles(
        name="roundabout", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml",),
        additional_files=(_vtypes(d, rng),), ego_route=tuple(routes[EGO_ROUTE]), ego_depart_lane=0,
        ego_depart_pos_m=max(0.0, first.getLength() - float(rng.uniform(60, 90))),
    )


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


@register_scenario("left_turn")
def left_turn(seed: int, workdir: Path) -> ScenarioFiles:
    """Left turn across an oncoming flow at a four-arm junction of a grid.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net = _net("grid", seed, workdir)
    rng = np.random.default_rng([seed, 604])
    d = _episode_dir(workdir, "left_turn", seed)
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
    _, e_in, e_left, e_opp = preferred[int(rng.integers(0, len(preferred)))]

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
    routes = {EGO_ROUTE: [e.getID() for e in ego_edges], "oncoming": [e.getID() for e in opp_edges]}
    flows = [("oncoming", "oncoming", float(rng.uniform(500, 800)), 0.0)]
    _write_routes(d / "ego.rou.xml", routes, flows)
    before = sum(e.getLength() for e in back[1:])
    depart_pos = max(0.0, back[0].getLength() - max(0.0, 75.0 - before)) if len(back) > 1 else max(
        0.0, back[0].getLength() - 75.0)
    trips = d / "background.trips.xml"
    nm = load_network_map(net_file)
    _trips(net_file, trips, seed, demand_spec(rng, "grid", nm.total_lane_km))
    return ScenarioFiles(
        name="left_turn", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml", trips),
        additional_files=(_vtypes(d, rng),), ego_route=tuple(routes[EGO_ROUTE]),
        ego_depart_lane=0, ego_depart_pos_m=float(min(depart_pos, back[0].getLength())),
    )


def _points_back(edge: Any, e_in: Any) -> bool:
    """Whether ``edge`` heads roughly opposite to ``e_in`` (the oncoming direction's exit)."""
    a = np.subtract(e_in.getToNode().getCoord(), e_in.getFromNode().getCoord())
    b = np.subtract(edge.getToNode().getCoord(), edge.getFromNode().getCoord())
    return bool(np.dot(a, b) < -0.7 * np.linalg.norm(a) * np.linalg.norm(b))


@register_scenario("random")
def random_network(seed: int, workdir: Path) -> ScenarioFiles:
    """A random network with randomTrips demand and a long random ego route.

    Args:
        seed: episode seed.
        workdir: work folder.

    Returns:
        The scenario files.
    """
    net_file, net = _net("random", seed, workdir)
    rng = np.random.default_rng([seed, 605])
    d = _episode_dir(workdir, "random", seed)
    edges = [e for e in net.getEdges() if e.allows("passenger") and e.getLength() > 60]
    best: list[str] = []
    best_len = 0.0
    for _ in range(40):
        a, b = edges[int(rng.integers(0, len(edges)))], edges[int(rng.integers(0, len(edges)))]
        res = net.getShortestPath(a, b)
        if res and res[0] and res[1] > best_len:
            best, best_len = [e.getID() for e in res[0]], float(res[1])
        if best_len > 700:
            break
    routes = {EGO_ROUTE: best}
    _write_routes(d / "ego.rou.xml", routes, [])
    trips = d / "background.trips.xml"
    nm = load_network_map(net_file)
    _trips(net_file, trips, seed, demand_spec(rng, "random", nm.total_lane_km))
    return ScenarioFiles(
        name="random", seed=seed, net_file=net_file, route_files=(d / "ego.rou.xml", trips),
        additional_files=(_vtypes(d, rng),), ego_route=tuple(best), ego_depart_lane=0,
        ego_depart_pos_m=5.0,
    )
