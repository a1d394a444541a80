"""Demo planner for cbp-prio: candidate plans from the SUMO lane graph, conditional predictions of
the agents chosen by ``cbp_prio.select``, CasADi/IPOPT refinement, and a closed loop in SUMO.

Modules: `config` (all settings), `predictions` (providers: mi, distance, all, cv), `lanes` (lane
graph), `candidates`, `risk`, `optimizer` (the ``Opti`` problem), `planner`, `scenarios`,
`scene_builder`, `closed_loop`, `frames` (picture), `cli` (``python -m planner_demo``) and
`experiment` (``python -m planner_demo.experiment``).
"""
