"""Generate sharded scene data with SUMO: work units, multiprocessing, index and resume.

Seeds: a run with ``--seed S`` consists of work units u = 0, 1, ...; unit u uses the *unit seed*
``S * 100_000 + u`` for everything: its network (kind and geometry, `networks.build_network`), its
demand (randomTrips ``--seed``, driver types), SUMO's ``--seed`` and the numpy generator that picks
egos. Runs with different S therefore never share a network or a simulation. Convention: training
sets use S < 1000 and held-out sets S >= 1000 (`TEST_SEED_MIN`).

Unit u writes shards ``u * shards_per_unit ...`` of ``shard_size`` scenes each (the last shard of the
run may be smaller). The parent process records each finished shard in ``index.json`` (atomically);
re-running with the same arguments skips shards that the index lists and whose sha256 matches,
redoes the others, and deletes what a killed run left (``.tmp-*`` files and folders of atomic writes,
``.build-*`` scratch folders of the SUMO tools, in the folder and in ``_networks/``). The same
arguments give byte-identical shards, however often a run is killed and resumed.

A run holds the output folder's lock (`cbp_prio.io_utils.folder_lock`) from start to end: a second
run on the same folder stops with `FolderLockedError` naming the first, instead of both writing
the shared ``_networks/`` cache. Every file a rerun reuses from ``_networks/`` is written atomically
and checked before reuse (networks and trips exist only once complete; a unit's driver types are
rewritten when the file differs from what the unit seed gives).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final, TypeVar

import numpy as np

from cbp_prio.io_utils import atomic_path, folder_lock, remove_leftovers
from cbp_prio.scene import Scene
from cbp_prio.sources.shards import (
    ShardError,
    file_sha256,
    load_index,
    record_files,
    shard_name,
    write_index,
    write_shard,
)
from cbp_prio.sources.sumo import demand, networks
from cbp_prio.sources.sumo.executors import map_units
from cbp_prio.sources.sumo.network_map import load_network_map
from cbp_prio.sources.sumo.scenes import INTERACTION_KINDS, CutConfig, SceneStats, cut_scenes
from cbp_prio.sources.sumo.simulate import FRAME_S, simulate_windows, sumo_command

GENERATOR_VERSION: Final = "sumo-gen-1"
UNIT_SEED_STRIDE: Final = 100_000
TEST_SEED_MIN: Final = 1000
"""Held-out sets use ``--seed >= TEST_SEED_MIN``, training sets ``--seed < TEST_SEED_MIN``."""
NETWORK_DIR: Final = "_networks"


@dataclass(frozen=True)
class GenerateConfig:
    """Arguments of a generation run (all of them define the data, except none: workers is separate).

    Attributes:
        scenes: total number of scenes.
        seed: run seed S (unit seeds are S * 100_000 + u).
        shard_size: scenes per shard.
        shards_per_unit: shards written by one simulation.
        warmup_s: simulated time before the first cut [s].
        cut_every_s: time between cut frames [s].
        cut: scene cutting parameters.
    """

    scenes: int
    seed: int
    shard_size: int = 500
    shards_per_unit: int = 1
    warmup_s: float = 60.0
    cut_every_s: float = 2.0
    cut: CutConfig = field(default_factory=CutConfig)

    def to_json(self) -> dict[str, Any]:
        """Arguments as a JSON object (stored in the index).

        Returns:
            The dict.
        """
        return asdict(self)


@dataclass(frozen=True)
class Unit:
    """One simulation: a network, a demand and the shards it fills.

    Attributes:
        index: unit number u.
        seed: unit seed.
        shards: (shard number, scenes in it) pairs.
    """

    index: int
    seed: int
    shards: tuple[tuple[int, int], ...]

    @property
    def num_scenes(self) -> int:
        """Scenes this unit makes."""
        return sum(n for _, n in self.shards)


def unit_seed(seed: int, unit: int) -> int:
    """Seed of work unit ``unit`` of a run with seed ``seed``.

    Args:
        seed: run seed (>= 0).
        unit: unit number (< 100,000).

    Returns:
        ``seed * 100_000 + unit``.
    """
    if not 0 <= unit < UNIT_SEED_STRIDE:
        raise ValueError(f"unit {unit} out of range [0, {UNIT_SEED_STRIDE})")
    return seed * UNIT_SEED_STRIDE + unit


def plan_units(cfg: GenerateConfig) -> list[Unit]:
    """Split a run into work units.

    Args:
        cfg: run arguments.

    Returns:
        The units, in order.
    """
    num_shards = math.ceil(cfg.scenes / cfg.shard_size)
    units = []
    for u, first in enumerate(range(0, num_shards, cfg.shards_per_unit)):
        shards = tuple(
            (k, min(cfg.shard_size, cfg.scenes - k * cfg.shard_size))
            for k in range(first, min(first + cfg.shards_per_unit, num_shards))
        )
        units.append(Unit(index=u, seed=unit_seed(cfg.seed, u), shards=shards))
    return units


@dataclass(frozen=True)
class UnitResult:
    """What a work unit produced.

    Attributes:
        unit: unit number.
        records: index entries of the shards it wrote.
        seconds: wall time [s].
        sim_time_s: simulated time [s].
    """

    unit: int
    records: list[dict[str, Any]]
    seconds: float
    sim_time_s: float


def simulate_unit(
    unit: Unit, cfg: GenerateConfig, cache_dir: Path
) -> tuple[list[tuple[Scene, SceneStats]], dict[str, Any], list[str]]:
    """Run the simulation of a unit and cut its scenes.

    Args:
        unit: the unit.
        cfg: run arguments.
        cache_dir: network cache folder.

    Returns:
        (scene, stats) pairs (exactly ``unit.num_scenes``), facts about the unit (network kind,
        demand, simulated time) and the SUMO command that produced them (re-running it reproduces
        the simulation: the counterfactual branches use it).
    """
    net_file, spec = networks.build_network(unit.seed, cache_dir)
    nm = load_network_map(net_file)
    rng_demand = np.random.default_rng([unit.seed, 1])
    dspec = demand.demand_spec(rng_demand, spec.kind, nm.total_lane_km)
    add_file = cache_dir / f"unit-{unit.seed}.vtypes.add.xml"
    demand.write_vtypes(add_file, rng_demand, dspec.truck_share)  # rewritten unless it holds exactly this
    need = unit.num_scenes
    cut_every = max(1, round(cfg.cut_every_s / FRAME_S))
    first = round(cfg.warmup_s / FRAME_S)
    h, f = cfg.cut.history_steps - 1, cfg.cut.future_steps
    # expected scenes per cut frame is below egos_per_cut; plan generously, extend if short
    for attempt in range(4):
        num_cuts = math.ceil(need / (cfg.cut.egos_per_cut * 0.5)) * (2**attempt) + 5
        cut_frames = [first + k * cut_every for k in range(num_cuts)]
        end_s = (cut_frames[-1] + f + 2) * FRAME_S
        trips = cache_dir / f"unit-{unit.seed}.a{attempt}.trips.xml"
        if not trips.exists():
            with atomic_path(trips) as tmp:
                demand.write_trips(net_file, tmp, unit.seed, dspec, end_s)
        cmd = sumo_command(net_file, trips, add_file, unit.seed, end_s)
        rng = np.random.default_rng([unit.seed, 2, attempt])
        out: list[tuple[Scene, SceneStats]] = []
        sim_end = 0.0
        windows = simulate_windows(cmd, nm, cut_frames, h, f)
        try:
            for group, window in windows:
                out.extend(cut_scenes(window, nm, group, rng, cfg.cut))
                sim_end = (group[-1] + f) * FRAME_S
                if len(out) >= need:
                    break
        finally:
            windows.close()
        if len(out) >= need:
            facts = {
                "network_kind": spec.kind,
                "network_seed": spec.seed,
                "period_s": dspec.period_s,
                "fringe_factor": dspec.fringe_factor,
                "truck_share": dspec.truck_share,
                "sim_time_s": sim_end,
                "attempt": attempt,
            }
            return out[:need], facts, cmd
    raise RuntimeError(f"unit {unit.index} (seed {unit.seed}): only {len(out)} of {need} scenes")


def write_scene_shard(out_dir: Path, unit: Unit, shard: int, chunk: list[tuple[Scene, SceneStats]],
                      facts: dict[str, Any]) -> dict[str, Any]:
    """Write one shard of scenes and return its index record.

    Args:
        out_dir: data folder.
        unit: the unit the scenes come from.
        shard: shard number.
        chunk: its (scene, stats) pairs.
        facts: the unit's facts (`simulate_unit`), copied into the record.

    Returns:
        The index record (file, sha256, counts, unit facts, agents per scene, interaction counts).
    """
    name = shard_name(shard)
    digest = write_shard(out_dir / name, [s for s, _ in chunk])
    return {
        "file": name,
        "shard": shard,
        "num_scenes": len(chunk),
        "sha256": digest,
        "unit": unit.index,
        "unit_seed": unit.seed,
        **facts,
        "agents_per_scene": [st.num_agents for _, st in chunk],
        "interactions": {kind: int(sum(getattr(st, kind) for _, st in chunk)) for kind in INTERACTION_KINDS},
    }


def run_unit(unit: Unit, cfg: GenerateConfig, out_dir: Path, skip: frozenset[int]) -> UnitResult:
    """Simulate a unit and write its shards (except those in ``skip``).

    Args:
        unit: the unit.
        cfg: run arguments.
        out_dir: data folder.
        skip: shard numbers already complete.

    Returns:
        Index entries of the shards written.
    """
    t0 = time.perf_counter()
    pairs, facts, _ = simulate_unit(unit, cfg, out_dir / NETWORK_DIR)
    records = []
    pos = 0
    for k, n in unit.shards:
        chunk = pairs[pos : pos + n]
        pos += n
        if k in skip:
            continue
        records.append(write_scene_shard(out_dir, unit, k, chunk, facts))
    return UnitResult(unit=unit.index, records=records, seconds=time.perf_counter() - t0,
                      sim_time_s=float(facts["sim_time_s"]))


def _worker(job: tuple[Unit, GenerateConfig, Path, frozenset[int]]) -> UnitResult:
    return run_unit(*job)


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Totals over shard records: scene count, agents per scene, interaction shares, network kinds.

    Args:
        records: index entries of shards.

    Returns:
        Summary dict.
    """
    n = sum(r["num_scenes"] for r in records)
    agents = [a for r in records for a in r["agents_per_scene"]]
    kinds: dict[str, int] = {}
    for r in records:
        kinds[r["network_kind"]] = kinds.get(r["network_kind"], 0) + r["num_scenes"]
    return {
        "num_scenes": n,
        "mean_agents_per_scene": float(np.mean(agents)) if agents else 0.0,
        "interaction_share": {
            k: (sum(r["interactions"][k] for r in records) / n if n else 0.0) for k in INTERACTION_KINDS
        },
        "scenes_per_network_kind": dict(sorted(kinds.items())),
    }


def _base_index(cfg: GenerateConfig) -> dict[str, Any]:
    return {
        "format": "cbp-prio-shards",
        "generator": "cbp_prio.sources.sumo",
        "generator_version": GENERATOR_VERSION,
        "arguments": cfg.to_json(),
        "seed_policy": (
            f"unit seed = seed * {UNIT_SEED_STRIDE} + unit; "
            "network, demand and SUMO seeds are the unit seed; "
            f"training sets use seed < {TEST_SEED_MIN}, held-out sets seed >= {TEST_SEED_MIN}"
        ),
        "interaction_definitions": "see cbp_prio/sources/sumo/scenes.py module docstring",
        "shards": [],
    }


def _finished_shards(out_dir: Path, base: dict[str, Any]) -> tuple[dict[int, dict[str, Any]], list[Any]]:
    try:
        index = load_index(out_dir)
    except ShardError:
        if (out_dir / "index.json").exists():
            raise
        return {}, []
    for key in ("generator_version", "arguments"):
        if index.get(key) != json.loads(json.dumps(base[key])):  # as stored: tuples read back as lists
            raise ShardError(
                f"{out_dir / 'index.json'}: was written with different {key} "
                f"({index.get(key)!r}); use another --out folder"
            )
    done = {}
    for rec in index["shards"]:
        files = record_files(rec)
        if all((out_dir / name).exists() and file_sha256(out_dir / name) == sha for _, name, sha in files):
            done[int(rec["shard"])] = rec
    runs = index.get("runs", [])
    return done, list(runs) if isinstance(runs, list) else []


def generate(
    out_dir: Path,
    cfg: GenerateConfig,
    workers: int = 1,
    progress: bool = True,
    on_result: Callable[[UnitResult], None] | None = None,
    executor: str = "local",
    ray_address: str | None = None,
) -> dict[str, Any]:
    """Generate (or resume) a data folder.

    Args:
        out_dir: data folder.
        cfg: run arguments.
        workers: processes (one libsumo simulation each); 1 runs in this process (local executor).
        progress: show a tqdm bar over scenes.
        on_result: called in the parent after each finished unit.
        executor: ``"local"`` (processes) or ``"ray"`` (Ray tasks, `executors.map_units`).
        ray_address: Ray cluster address; None starts a local Ray instance with ``workers`` CPUs.

    Returns:
        The final index.
    """
    return run_units(out_dir, _base_index(cfg), plan_units(cfg), cfg, _worker, summarize, workers=workers,
                     progress=progress, on_result=on_result, executor=executor, ray_address=ray_address)


C = TypeVar("C")


def run_units(
    out_dir: Path,
    base_index: dict[str, Any],
    units: list[Unit],
    cfg: C,
    worker: Callable[[tuple[Unit, C, Path, frozenset[int]]], UnitResult],
    summarize_records: Callable[[list[dict[str, Any]]], dict[str, Any]],
    workers: int = 1,
    progress: bool = True,
    on_result: Callable[[UnitResult], None] | None = None,
    executor: str = "local",
    ray_address: str | None = None,
    isolate: bool = False,
    command: str = "cbp-prio generate",
) -> dict[str, Any]:
    """Run (or resume) the units of a sharded data folder: skip finished shards, index, progress, rate.

    The index gets ``runs``: one entry per invocation that did work (scenes made, wall seconds,
    executor, workers, load average), from which the rate of the run is read.

    Args:
        out_dir: data folder.
        base_index: the index fields that define the data (``generator_version``, ``arguments``, ...).
        units: all work units of the run.
        cfg: the run's configuration, passed to ``worker``.
        worker: module-level function of (unit, cfg, out_dir, shards to skip) -> `UnitResult`.
        summarize_records: shard records -> ``index["summary"]``.
        workers: parallel processes / Ray CPUs.
        progress: show a tqdm bar over scenes.
        on_result: called in the parent after each finished unit.
        executor: ``"local"`` or ``"ray"``.
        ray_address: Ray cluster address (None: local instance).
        isolate: never run a unit in this process (for workers that fork).
        command: what holds the folder's lock, for the message a second run gets.

    Returns:
        The final index.

    Raises:
        FolderLockedError: another run holds ``out_dir``.
        ShardError: ``out_dir`` holds data of other arguments.
    """
    out_dir = Path(out_dir).resolve()  # SUMO's tools run in other working folders: no relative paths
    with folder_lock(out_dir, command):
        remove_leftovers(out_dir)
        remove_leftovers(out_dir / NETWORK_DIR)
        done, runs = _finished_shards(out_dir, base_index)
        index = dict(base_index)
        todo = [u for u in units if any(k not in done for k, _ in u.shards)]
        all_shards = {k for u in units for k, _ in u.shards}
        total = sum(u.num_scenes for u in units)
        t0 = time.perf_counter()
        made = 0

        def save() -> None:
            recs = [done[k] for k in sorted(done)]
            index["shards"] = recs
            index["summary"] = summarize_records(recs)
            index["complete"] = set(done) == all_shards
            this_run = {"executor": executor, "workers": workers, "scenes": made,
                        "seconds": round(time.perf_counter() - t0, 3), "load_average_1min": os.getloadavg()[0]}
            index["runs"] = runs + ([this_run] if made else [])
            write_index(out_dir, index)

        save()
        from tqdm import tqdm

        bar = tqdm(total=total, initial=sum(r["num_scenes"] for r in done.values()), unit="scene",
                   disable=not progress, smoothing=0.05)
        jobs = [(u, cfg, out_dir, frozenset(k for k, _ in u.shards if k in done)) for u in todo]
        try:
            for res in map_units(worker, jobs, workers, executor=executor, isolate=isolate, ray_address=ray_address):
                for rec in res.records:
                    done[int(rec["shard"])] = rec
                    bar.update(rec["num_scenes"])
                    made += int(rec["num_scenes"])
                save()
                if on_result is not None:
                    on_result(res)
        finally:
            bar.close()
        return index


def run_rate(index: dict[str, Any]) -> float:
    """Scenes per minute over the runs recorded in an index (wall clock of the invocations that worked).

    Args:
        index: a data folder's index.

    Returns:
        Scenes per minute; NaN when no run is recorded.
    """
    runs = [r for r in index.get("runs", []) if r.get("scenes", 0) > 0 and r.get("seconds", 0) > 0]
    if not runs:
        return float("nan")
    return 60.0 * sum(r["scenes"] for r in runs) / sum(r["seconds"] for r in runs)
