"""Seed-derived SUMO road networks: random, grid, roundabout and highway (built with netgenerate/netconvert).

A network is a pure function of its *network seed*: the kind is drawn from the seed, and so are all
of its parameters (sizes, lane numbers, junction types, speeds). Built networks are cached by seed
(``<cache>/net-<seed>.net.xml``) so that a resumed run does not rebuild them.

Kinds:

- ``random``: ``netgenerate --rand``; junctions of degree >= 3 become traffic lights or priority
  junctions (a few right-before-left).
- ``grid``: ``netgenerate --grid`` with left-turn lanes; junction types mixed between priority,
  right_before_left, allway_stop and traffic_light (SUMO's static programs give permissive lefts, 'g').
- ``roundabout``: an explicit ring (node/edge XML with a ``<roundabout>`` element) with 3-5 arms.
- ``highway``: a 2-3 lane carriageway with on-ramps (acceleration lanes that end, forcing merges) and
  off-ramps.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from cbp_prio.io_utils import atomic_path

NETWORK_KINDS: Final = ("random", "grid", "roundabout", "highway")
_KIND_WEIGHTS: Final = (0.3, 0.35, 0.15, 0.2)
_BIN_DIR: Final = Path(__file__).resolve().parents[3] / ".venv" / "bin"


class NetworkBuildError(RuntimeError):
    """netgenerate/netconvert failed; the message holds the command and its error output."""


@dataclass(frozen=True)
class NetworkSpec:
    """What a network seed builds.

    Attributes:
        seed: network seed.
        kind: one of `NETWORK_KINDS`.
    """

    seed: int
    kind: str


def sumo_binary(name: str) -> str:
    """Path of a SUMO binary (netgenerate, netconvert, sumo).

    Args:
        name: binary name.

    Returns:
        The venv's binary when present, else the one in ``$SUMO_HOME/bin``, else the bare name (PATH).
    """
    for folder in (_BIN_DIR, Path(os.environ.get("SUMO_HOME", "/nonexistent")) / "bin"):
        cand = folder / name
        if cand.exists():
            return str(cand)
    try:
        import sumo

        cand = Path(sumo.SUMO_HOME) / "bin" / name
        if cand.exists():
            return str(cand)
    except ImportError:
        pass
    return name


def network_spec(seed: int) -> NetworkSpec:
    """The network kind a seed builds.

    Args:
        seed: network seed.

    Returns:
        The spec.
    """
    rng = np.random.default_rng([seed, 11])
    kind = NETWORK_KINDS[int(rng.choice(len(NETWORK_KINDS), p=np.asarray(_KIND_WEIGHTS)))]
    return NetworkSpec(seed=seed, kind=kind)


def _run(cmd: list[str], cwd: Path) -> None:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise NetworkBuildError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr[-2000:]}")


_NETCONVERT_COMMON: Final = [
    "--no-turnarounds",
    "true",
    "--junctions.corner-detail",
    "5",
    "--no-warnings",
    "true",
    "--offset.disable-normalization",
    "true",
]


def build_network(seed: int, cache_dir: Path) -> tuple[Path, NetworkSpec]:
    """Build (or reuse from the cache) the network of a seed.

    Args:
        seed: network seed.
        cache_dir: folder of cached networks.

    Returns:
        Path of the ``.net.xml`` and the spec.

    Raises:
        NetworkBuildError: a SUMO tool failed.
    """
    spec = network_spec(seed)
    cache_dir.mkdir(parents=True, exist_ok=True)
    out = cache_dir / f"net-{seed}.net.xml"
    if out.exists():
        return out, spec
    rng = np.random.default_rng([seed, 12])
    with tempfile.TemporaryDirectory(dir=cache_dir, prefix=".build-") as tmp_str, atomic_path(out) as tmp_net:
        tmp = Path(tmp_str)
        if spec.kind == "random":
            _build_random(seed, rng, tmp, tmp_net)
        elif spec.kind == "grid":
            _build_grid(seed, rng, tmp, tmp_net)
        elif spec.kind == "roundabout":
            _build_roundabout(rng, tmp, tmp_net)
        else:
            _build_highway(rng, tmp, tmp_net)
    return out, spec


def _retype_nodes(nod_file: Path, edg_file: Path, rng: np.random.Generator, types: dict[str, float],
                  id_pattern: str | None) -> None:
    """Assign junction types (drawn from ``types``) to nodes with >= 3 neighbours."""
    edges = edg_file.read_text()
    neighbours: dict[str, set[str]] = {}
    for m in re.finditer(r'<edge id="[^"]*" from="([^"]*)" to="([^"]*)"', edges):
        a, b = m.group(1), m.group(2)
        neighbours.setdefault(a, set()).add(b)
        neighbours.setdefault(b, set()).add(a)
    names = list(types)
    probs = np.asarray([types[n] for n in names])
    probs = probs / probs.sum()
    text = nod_file.read_text()

    def repl(m: re.Match[str]) -> str:
        node_id, rest = m.group(1), m.group(2)
        if len(neighbours.get(node_id, ())) < 3 or (id_pattern and not re.fullmatch(id_pattern, node_id)):
            return m.group(0)
        new_type = names[int(rng.choice(len(names), p=probs))]
        rest = re.sub(r' type="[^"]*"', "", rest)
        return f'<node id="{node_id}"{rest} type="{new_type}"'

    text = re.sub(r'<node id="([^"]*)"([^/>]*?)(?: type="[^"]*")?(?=\s*/?>)', repl, text)
    nod_file.write_text(text)


def _build_random(seed: int, rng: np.random.Generator, tmp: Path, out: Path) -> None:
    iterations = int(rng.integers(40, 90))
    cmd = [
        sumo_binary("netgenerate"), "--rand", "--seed", str(seed % (2**31 - 1)),
        "--rand.iterations", str(iterations),
        "--rand.min-distance", str(int(rng.integers(80, 120))),
        "--rand.max-distance", str(int(rng.integers(160, 260))),
        "--rand.min-angle", "45", "--rand.connectivity", f"{rng.uniform(0.8, 0.98):.2f}",
        "--default.lanenumber", str(int(rng.integers(2, 4))), "--random-lanenumber",
        "--default.speed", f"{rng.uniform(11.0, 17.0):.2f}",
        "--random-priority",
        "-o", str(tmp / "gen.net.xml"), "--plain-output-prefix", str(tmp / "plain"),
        "--no-turnarounds", "true", "--no-warnings", "true",
    ]
    _run(cmd, tmp)
    _retype_nodes(tmp / "plain.nod.xml", tmp / "plain.edg.xml", rng,
                  {"traffic_light": 0.4, "priority": 0.5, "right_before_left": 0.1}, None)
    _run([sumo_binary("netconvert"), "-n", "plain.nod.xml", "-e", "plain.edg.xml", "-o", str(out),
          *_NETCONVERT_COMMON], tmp)


def _build_grid(seed: int, rng: np.random.Generator, tmp: Path, out: Path) -> None:
    nx, ny = int(rng.integers(3, 6)), int(rng.integers(3, 6))
    cmd = [
        sumo_binary("netgenerate"), "--grid", "--seed", str(seed % (2**31 - 1)),
        "--grid.x-number", str(nx), "--grid.y-number", str(ny),
        "--grid.x-length", str(int(rng.integers(110, 220))),
        "--grid.y-length", str(int(rng.integers(110, 220))),
        "--grid.attach-length", str(int(rng.integers(60, 150))),
        "--default.lanenumber", str(int(rng.integers(1, 3))),
        "--default.speed", f"{rng.uniform(11.0, 15.0):.2f}",
        "--turn-lanes", "1", "--turn-lanes.length", str(int(rng.integers(20, 45))),
        "-o", str(tmp / "gen.net.xml"), "--plain-output-prefix", str(tmp / "plain"),
        "--no-turnarounds", "true", "--no-warnings", "true",
    ]
    _run(cmd, tmp)
    _retype_nodes(tmp / "plain.nod.xml", tmp / "plain.edg.xml", rng,
                  {"traffic_light": 0.45, "priority": 0.35, "right_before_left": 0.1, "allway_stop": 0.1},
                  r"[A-Z]+\d+")
    _run([sumo_binary("netconvert"), "-n", "plain.nod.xml", "-e", "plain.edg.xml", "-o", str(out),
          *_NETCONVERT_COMMON], tmp)


def _write_plain(tmp: Path, nodes: list[str], edges: list[str]) -> None:
    (tmp / "plain.nod.xml").write_text("<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n")
    (tmp / "plain.edg.xml").write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")


def _build_roundabout(rng: np.random.Generator, tmp: Path, out: Path) -> None:
    arms = int(rng.integers(3, 6))
    radius = float(rng.uniform(18.0, 35.0))
    ring_lanes = int(rng.integers(1, 3))
    base = rng.uniform(0, 2 * math.pi)
    angles = np.sort((base + np.arange(arms) * 2 * math.pi / arms + rng.uniform(-0.25, 0.25, arms))
                     % (2 * math.pi))
    nodes, edges = [], []
    for i, a in enumerate(angles):
        nodes.append(f'<node id="r{i}" x="{radius * math.cos(a):.2f}" y="{radius * math.sin(a):.2f}" '
                     'type="priority"/>')
        arm_len = float(rng.uniform(150.0, 280.0))
        ox, oy = (radius + arm_len) * math.cos(a), (radius + arm_len) * math.sin(a)
        nodes.append(f'<node id="o{i}" x="{ox:.2f}" y="{oy:.2f}" type="priority"/>')
        lanes = int(rng.integers(1, 3))
        speed = f"{rng.uniform(11.0, 16.0):.2f}"
        edges.append(f'<edge id="in{i}" from="o{i}" to="r{i}" numLanes="{lanes}" speed="{speed}"/>')
        edges.append(f'<edge id="out{i}" from="r{i}" to="o{i}" numLanes="{lanes}" speed="{speed}"/>')
    ring_ids = []
    for i in range(arms):
        j = (i + 1) % arms
        a0, a1 = angles[i], angles[j] + (2 * math.pi if j == 0 else 0.0)
        pts = " ".join(f"{radius * math.cos(t):.2f},{radius * math.sin(t):.2f}"
                       for t in np.linspace(a0, a1, 9))
        ring_ids.append(f"ring{i}")
        edges.append(f'<edge id="ring{i}" from="r{i}" to="r{j}" numLanes="{ring_lanes}" speed="9.0" '
                     f'priority="10" shape="{pts}"/>')
    ring_nodes = " ".join(f"r{i}" for i in range(arms))
    edges.append(f'<roundabout nodes="{ring_nodes}" edges="{" ".join(ring_ids)}"/>')
    _write_plain(tmp, nodes, edges)
    _run([sumo_binary("netconvert"), "-n", "plain.nod.xml", "-e", "plain.edg.xml", "-o", str(out),
          *_NETCONVERT_COMMON], tmp)


def _build_highway(rng: np.random.Generator, tmp: Path, out: Path) -> None:
    main_lanes = int(rng.integers(2, 4))
    speed = f"{rng.uniform(25.0, 36.0):.2f}"
    ramp_speed = f"{rng.uniform(14.0, 22.0):.2f}"
    n_ramps = int(rng.integers(2, 4))
    x = 0.0
    nodes = ['<node id="h0" x="0" y="0" type="priority"/>']
    edges = []
    prev = "h0"
    k = 0
    cons: list[str] = []
    for r in range(n_ramps):
        # off-ramp (diverge), then on-ramp (merge) with an acceleration lane that ends
        x += float(rng.uniform(300.0, 500.0))
        nodes.append(f'<node id="d{r}" x="{x:.1f}" y="0" type="priority"/>')
        edges.append(f'<edge id="m{k}" from="{prev}" to="d{r}" numLanes="{main_lanes}" speed="{speed}"/>')
        k += 1
        nodes.append(f'<node id="dx{r}" x="{x + 250:.1f}" y="-90" type="priority"/>')
        edges.append(f'<edge id="off{r}" from="d{r}" to="dx{r}" numLanes="1" speed="{ramp_speed}"/>')
        x += float(rng.uniform(250.0, 400.0))
        nodes.append(f'<node id="mg{r}" x="{x:.1f}" y="0" type="priority"/>')
        edges.append(f'<edge id="m{k}" from="d{r}" to="mg{r}" numLanes="{main_lanes}" speed="{speed}"/>')
        k += 1
        nodes.append(f'<node id="on{r}" x="{x - 300:.1f}" y="-80" type="priority"/>')
        edges.append(f'<edge id="ramp{r}" from="on{r}" to="mg{r}" numLanes="1" speed="{ramp_speed}"/>')
        accel = float(rng.uniform(120.0, 260.0))
        nodes.append(f'<node id="ae{r}" x="{x + accel:.1f}" y="0" type="priority"/>')
        edges.append(f'<edge id="m{k}" from="mg{r}" to="ae{r}" numLanes="{main_lanes + 1}" speed="{speed}"/>')
        # the ramp feeds the new rightmost (acceleration) lane, main lanes shift left: no conflict
        cons.append(f'<connection from="ramp{r}" to="m{k}" fromLane="0" toLane="0"/>')
        cons += [f'<connection from="m{k - 1}" to="m{k}" fromLane="{i}" toLane="{i + 1}"/>'
                 for i in range(main_lanes)]
        # the acceleration lane ends: its vehicles must merge left before the node
        cons += [f'<connection from="m{k}" to="m{k + 1}" fromLane="{i + 1}" toLane="{i}"/>'
                 for i in range(main_lanes)]
        k += 1
        x += accel
        prev = f"ae{r}"
    x += float(rng.uniform(300.0, 500.0))
    nodes.append(f'<node id="hend" x="{x:.1f}" y="0" type="priority"/>')
    edges.append(f'<edge id="m{k}" from="{prev}" to="hend" numLanes="{main_lanes}" speed="{speed}"/>')
    _write_plain(tmp, nodes, edges)
    (tmp / "plain.con.xml").write_text("<connections>\n" + "\n".join(cons) + "\n</connections>\n")
    _run([sumo_binary("netconvert"), "-n", "plain.nod.xml", "-e", "plain.edg.xml", "-x", "plain.con.xml",
          "-o", str(out), *_NETCONVERT_COMMON], tmp)
