#!/bin/bash
# Issue 15, the "varied plans" arm's data: the scenes of data/cf-train-b (seed 8, the same 1,000 scenes and
# the same standard branches, bit for bit) plus 3 sampled speed-profile ego plans per scene (SUMO drives the ego
# for 0-3 s, then it ramps at 1-4 m/s^2 to a sampled speed between 0 and its speed + 6 m/s and holds it), merged
# with data/cf-train into branch scenes. Against more_branches (data/cf-train + data/cf-train-b) it differs only
# in the sampled plans. One worker: it runs beside a training arm.
set -euo pipefail
cd "$(dirname "$0")/../.."
workers="${WORKERS:-1}"
.venv/bin/cbp-prio counterfactuals --out data/cf-train-c --scenes 1000 --seed 8 --workers "$workers" --removals 0 \
  --shard-size 50 --sampled-plans 3 --no-progress
.venv/bin/python -m cbp_prio.model.interventional --cf data/cf-train data/cf-train-c --out data/cf-train-sampled-scenes
