#!/bin/bash
# The data of training/cbp_v5/run.sh more_branches on a fresh machine: the folders of
# training/prepare_interventional_data.sh, a second 1,000-scene counterfactual training folder (seed 8,
# ~20 min on the idle 2-core machine) and the ego-plan branches of both as one shard folder
# (data/cf-train-2x-scenes). Every generator resumes from its index.
set -euo pipefail
cd "$(dirname "$0")/../.."
source training/prepare_interventional_data.sh
$CBP counterfactuals --out data/cf-train-b --scenes 1000 --seed 8 --workers 2 --removals 0 --shard-size 50 --no-progress
.venv/bin/python -m cbp_prio.model.interventional --cf data/cf-train data/cf-train-b --out data/cf-train-2x-scenes
