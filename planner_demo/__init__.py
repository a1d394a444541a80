"""Demo planner for cbp-prio: candidate plans from the SUMO lane graph, two tiers of prediction
(plan-conditional for the agents chosen by ``cbp_prio.select``, a cheap marginal or constant-velocity
prediction for every other agent), CasADi/IPOPT refinement, and a closed loop in SUMO.

Modules: `config` (all settings), `predictions` (providers: mi, distance, hybrid, all, cheap, cv;
the two tiers), `lanes` (lane graph), `candidates`, `risk`, `cost` (the one planner cost),
`optimizer` (the ``Opti`` problem), `planner`, `scenarios`, `scene_builder`, `closed_loop`
(simulate, then measure: collisions, fault, accounting), `frames` (picture), `cli`
(``python -m planner_demo``), `experiment` (``python -m planner_demo.experiment``, the budget study)
and `bench` (``python -m planner_demo.bench``, two cells' cycle times side by side).
"""
