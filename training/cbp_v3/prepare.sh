#!/bin/bash
# Rebuild what the interventional fine-tune needs on a fresh machine (data/ is not in git), then continue it
# exactly from training/cbp_v3/checkpoint.pt:
#   training/cbp_v3/prepare.sh [--no-progress]
# On the idle 2-core machine: data/test ~1 min, data/train ~6 min, data/cf-head ~6 min, data/cf-train ~27 min,
# data/cf-train-scenes ~1 min; the first run then builds the feature caches (~10 min, rank 0). Every generator
# resumes from its index, so re-running this after an interruption redoes nothing.
set -euo pipefail
cd "$(dirname "$0")/../.."
CBP=.venv/bin/cbp-prio
[ -x "$CBP" ] || make install
$CBP generate --out data/test --scenes 3000 --seed 1000 --workers 2 --no-progress
$CBP generate --out data/train --scenes 60000 --seed 1 --workers 2 --no-progress
$CBP counterfactuals --out data/cf-head --scenes 50 --seed 1400 --workers 2 --no-progress
$CBP counterfactuals --out data/cf-train --scenes 1000 --seed 7 --workers 2 --removals 0 --shard-size 50 --no-progress
.venv/bin/python -m cbp_prio.model.interventional --cf data/cf-train --out data/cf-train-scenes
exec training/cbp_v3/run.sh --resume "$@"
