#!/bin/bash
# Score the agent-plan fine-tunes (training/cbp_v6, training/cbp_v7) and their controls (training/*_control) with
# the evaluation the shipped model's reports come from, so that each arm compares with the shipped model on the
# same held-out data and each agent-plan arm with its control (results: training/cbp_v6/README.md):
#   - `cbp-prio evaluate` on the 600 stratified held-out scenes of data/test with the 50 counterfactual scenes of
#     data/cf-head (marginal wADE6, the conditioning controls, the brake test): the shipped model's figures are
#     reports/eval_shipped.json;
#   - `cbp-prio causal-bench` on the 1,000 held-out counterfactual scenes (the ranking of the model's own
#     signals, the ego-plan interventional accuracy) and on the held-out agent-plan folder (the ego's accuracy
#     given another agent's executed plan): the shipped model's are reports/causal/causal_bench.json.
# The arms' models folders have no combiner or fast scorer (fitted per model), so their causal-bench ranks the
# single signals (mi, reacts, affects, affects_plan, distance, ...) only. Their export skips the onnxruntime-vs-torch
# verification (`python -m export --no-verify`): these folders only feed causal-bench; an arm that is shipped is
# exported again with it (cbp_v6's first export missed its float32 tolerance by 4 %: 0.105 against 0.101 mm).
#   training/evaluate_agent_plan_arms.sh [ARM ...]        default: cbp_v6 cbp_v6_control cbp_v7 cbp_v7_control
# Needs training/ARM/model.pt (the arm's run) and the data folders of training/prepare_agent_plan_data.sh plus
# data/causal-bench and data/causal-bench-agents (docs/ranking.md). Writes training/ARM/eval.json and
# training/ARM/causal_bench.json; the exported graphs go to runs/agent_plan_arms/ARM (not in git).
set -euo pipefail
cd "$(dirname "$0")/.."
CBP=.venv/bin/cbp-prio
arms=("$@")
[ ${#arms[@]} -gt 0 ] || arms=(cbp_v6 cbp_v6_control cbp_v7 cbp_v7_control)
for arm in "${arms[@]}"; do
  run=training/$arm
  [ -f "$run/model.pt" ] || { echo "$run/model.pt is missing: run training/$arm/run.sh first" >&2; exit 1; }
  models=runs/agent_plan_arms/$arm
  .venv/bin/python -m export --checkpoint "$run/model.pt" --out "$models" --no-verify
  $CBP evaluate --data data/test --model "$run/model.pt" --max-scenes 600 --counterfactuals data/cf-head \
    --json "$run/eval.json"
  $CBP causal-bench --data data/causal-bench --agent-plan-data data/causal-bench-agents --model "$models" \
    --json "$run/causal_bench.json" --markdown "$run/causal_bench.md" --no-figures --no-progress
done
