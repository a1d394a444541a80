#!/bin/bash
# The data folders every training run of the current recipe needs on a fresh machine (data/ is not in git); sourced
# by training/cbp_v2/prepare.sh and training/cbp_v3/prepare.sh. On the idle 2-core machine: data/test ~1 min,
# data/train ~6 min, data/cf-head ~6 min. Each generator resumes from its index, so re-running this after an
# interruption redoes nothing. Leaves $CBP set to the cbp-prio command.
CBP=.venv/bin/cbp-prio
[ -x "$CBP" ] || make install
$CBP generate --out data/test --scenes 3000 --seed 1000 --workers 2 --no-progress
$CBP generate --out data/train --scenes 60000 --seed 1 --workers 2 --no-progress
$CBP counterfactuals --out data/cf-head --scenes 50 --seed 1400 --workers 2 --no-progress
