#!/bin/bash
# The data folders of the interventional runs (training/cbp_v3, training/cbp_v4) on a fresh machine; sourced
# by their prepare.sh. training/prepare_data.sh first (data/test, data/train, data/cf-head, ~13 min), then the
# counterfactual training scenes data/cf-train (~29 min on the idle 2-core machine) and their ego-plan branches
# as ordinary scenes, data/cf-train-scenes (2,864 scenes, ~1 min). Every generator resumes from its index.
# Leaves $CBP set to the cbp-prio command.
source training/prepare_data.sh
$CBP counterfactuals --out data/cf-train --scenes 1000 --seed 7 --workers 2 --removals 0 --shard-size 50 --no-progress
.venv/bin/python -m cbp_prio.model.interventional --cf data/cf-train --out data/cf-train-scenes
