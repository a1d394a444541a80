"""A hand-built SUMO scenario with its counterfactual branches (shared by the causal tests)."""

from __future__ import annotations

import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cbp_prio.scene import Scene
from cbp_prio.sources.sumo.counterfactual import (
    CounterfactualConfig,
    CounterfactualRecord,
    InterventionConfig,
    branch_unit_scenes,
)
from cbp_prio.sources.sumo.generate import GenerateConfig
from cbp_prio.sources.sumo.network_map import load_network_map
from cbp_prio.sources.sumo.networks import sumo_binary
from cbp_prio.sources.sumo.scenes import CutConfig, SceneStats, cut_scenes
from cbp_prio.sources.sumo.simulate import simulate_windows, sumo_command

CF_FOLDER_CONFIG = CounterfactualConfig(
    base=GenerateConfig(scenes=4, seed=2008, shard_size=4, warmup_s=30.0, cut=CutConfig(egos_per_cut=2)),
    interventions=InterventionConfig(max_removals=3),
)
"""The arguments of `cf_folder` (seed 2008: a roundabout; 4 scenes, 3 removals each)."""

# a hand-built scenario: ego with an in-lane follower on a 2-lane road, a car on a separate road
# 60 m away (in the scene, causally unrelated), and a probe 400 m away; drivers without dawdling


def _scenario(tmp: Path) -> tuple[list[str], list[tuple[Scene, SceneStats]]]:
    (tmp / "n.nod.xml").write_text(
        '<nodes><node id="a" x="0" y="0"/><node id="b" x="800" y="0"/><node id="c" x="1600" y="0"/>'
        '<node id="f" x="0" y="60"/><node id="g" x="200" y="60"/><node id="h" x="1000" y="60"/>'
        '<node id="p" x="0" y="400"/><node id="q" x="1600" y="400"/></nodes>')
    (tmp / "n.edg.xml").write_text(
        '<edges><edge id="e0" from="a" to="b" numLanes="2" speed="20"/>'
        '<edge id="e1" from="b" to="c" numLanes="2" speed="20"/>'
        '<edge id="g0" from="f" to="g" numLanes="1" speed="20"/>'
        '<edge id="g1" from="g" to="h" numLanes="1" speed="20"/>'
        '<edge id="p0" from="p" to="q" numLanes="1" speed="20"/></edges>')
    net = tmp / "n.net.xml"
    subprocess.run([sumo_binary("netconvert"), "-n", str(tmp / "n.nod.xml"), "-e", str(tmp / "n.edg.xml"),
                    "-o", str(net), "--no-warnings", "true"], check=True, capture_output=True)
    (tmp / "t.add.xml").write_text(
        '<additional><vType id="car" sigma="0" length="5" accel="2.6" decel="4.5" speedFactor="1"/>'
        '<vType id="fast" sigma="0" length="5" accel="2.6" decel="4.5" speedFactor="1.25" lcSpeedGain="0"/>'
        '</additional>')
    (tmp / "r.rou.xml").write_text(
        '<routes><route id="main" edges="e0 e1"/><route id="side" edges="g0 g1"/><route id="far" edges="p0"/>'
        '<vehicle id="1" type="car" route="main" depart="0" departPos="60" departSpeed="12" departLane="0"/>'
        '<vehicle id="2" type="fast" route="main" depart="0" departPos="42" departSpeed="12" departLane="0"/>'
        '<vehicle id="3" type="car" route="side" depart="0" departPos="60" departSpeed="12"/>'
        '<vehicle id="4" type="car" route="far" depart="0" departPos="60" departSpeed="12"/></routes>')
    cmd = sumo_command(net, tmp / "r.rou.xml", tmp / "t.add.xml", 1, 12.0)
    nm = load_network_map(net)
    windows = simulate_windows(cmd, nm, [10], 5, 40)
    try:
        _, window = next(windows)
    finally:
        windows.close()
    pairs = cut_scenes(window, nm, [10], np.random.default_rng(0), CutConfig(ego_separation_m=0.0))
    return cmd, pairs


def _branched_scenario(tmp: Path, cfg: InterventionConfig) -> dict[int, tuple[Scene, CounterfactualRecord]]:
    pytest.importorskip("libsumo")
    pytest.importorskip("sumolib")
    cmd, pairs = _scenario(tmp)
    records = branch_unit_scenes(cmd, pairs, cfg, "hand-built")
    return {int(s.ids[0]): (s, r) for (s, _), r in zip(pairs, records, strict=True)}


@pytest.fixture(scope="session")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> dict[int, tuple[Scene, CounterfactualRecord]]:
    """Scenes of the scenario keyed by the ego's SUMO id (1 ego, 2 its follower, 3 the side car, 4 the probe)."""
    return _branched_scenario(tmp_path_factory.mktemp("scenario"), replace(InterventionConfig(), max_removals=5))


@pytest.fixture(scope="session")
def scenario_agent_plans(tmp_path_factory: pytest.TempPathFactory) -> dict[int, tuple[Scene, CounterfactualRecord]]:
    """The scenes of `scenario` with its branches plus the agent plans of the vehicle nearest the ego."""
    return _branched_scenario(tmp_path_factory.mktemp("scenario-agent-plans"),
                              replace(InterventionConfig(), max_removals=5, agent_plans=1))


CF_AGENT_PLANS_CONFIG = CounterfactualConfig(
    base=CF_FOLDER_CONFIG.base, interventions=replace(CF_FOLDER_CONFIG.interventions, max_removals=0, agent_plans=2),
)
"""The arguments of `cf_folder_agent_plans`: the scenes of `cf_folder`, no removals, agent plans of 2 vehicles."""


@pytest.fixture(scope="session")
def cf_folder_agent_plans(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The scenes of `cf_folder` with ego plans and the agent plans of the 2 vehicles nearest the ego."""
    pytest.importorskip("libsumo")
    from cbp_prio.sources.sumo.counterfactual import generate_counterfactuals

    out = tmp_path_factory.mktemp("cf-agent-plans") / "data"
    assert generate_counterfactuals(out, CF_AGENT_PLANS_CONFIG, workers=1, progress=False)["complete"]
    return out


@pytest.fixture(scope="session")
def cf_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small counterfactual folder (seed 2008: a roundabout; 4 scenes, 3 removals each)."""
    pytest.importorskip("libsumo")
    from cbp_prio.sources.sumo.counterfactual import generate_counterfactuals

    out = tmp_path_factory.mktemp("cf-bench") / "data"
    assert generate_counterfactuals(out, CF_FOLDER_CONFIG, workers=1, progress=False)["complete"]
    return out


@pytest.fixture(scope="session")
def cf_folder_reseeded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The scenes of `cf_folder` labelled again with SUMO's random streams perturbed (``reseed_streams``)."""
    pytest.importorskip("libsumo")
    from cbp_prio.sources.sumo.counterfactual import CounterfactualConfig, generate_counterfactuals

    cfg = CounterfactualConfig(base=CF_FOLDER_CONFIG.base,
                               interventions=replace(CF_FOLDER_CONFIG.interventions, reseed_streams=True))
    out = tmp_path_factory.mktemp("cf-bench-reseeded") / "data"
    assert generate_counterfactuals(out, cfg, workers=1, progress=False)["complete"]
    return out


@pytest.fixture(scope="session")
def cf_training_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small counterfactual folder of training networks (seed 8; 8 scenes, 8 removals each): the combiner's data."""
    pytest.importorskip("libsumo")
    from cbp_prio.sources.sumo.counterfactual import CounterfactualConfig, generate_counterfactuals

    cfg = CounterfactualConfig(base=replace(CF_FOLDER_CONFIG.base, seed=8, scenes=6, shard_size=6),
                               interventions=replace(CF_FOLDER_CONFIG.interventions, max_removals=6))
    out = tmp_path_factory.mktemp("cf-training") / "data"
    assert generate_counterfactuals(out, cfg, workers=1, progress=False)["complete"]
    return out
