#!/bin/bash
# The data folders of the agent-plan fine-tunes (training/cbp_v6, training/cbp_v6_control) on a fresh machine;
# sourced by their prepare.sh. training/prepare_data.sh first (data/test, data/train, data/cf-head), then
# counterfactual training scenes with agent plans for the 2 vehicles nearest each ego (training networks, no
# removals; ~70 min on the idle 2-core machine) and their branches as ordinary scenes twice: with the agent-plan
# shards (data/cf-train-agents-scenes) and without them (data/cf-train-agents-egoplans: the same ego-plan
# shards, the control arm's data). Every generator resumes from its index. Leaves $CBP set.
source training/prepare_data.sh
$CBP counterfactuals --out data/cf-train-agents --scenes 1000 --seed 9 --workers 2 --removals 0 --agent-plans 2 \
  --shard-size 25 --no-progress
.venv/bin/python -m cbp_prio.model.interventional --cf data/cf-train-agents --out data/cf-train-agents-scenes --agent-plans
.venv/bin/python -m cbp_prio.model.interventional --cf data/cf-train-agents --out data/cf-train-agents-egoplans
