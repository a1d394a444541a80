#!/bin/bash
# Rebuild what the long run needs on a fresh machine (data/ is not in git), then continue it:
#   training/cbp_v2/prepare.sh [--no-progress]
# On the idle 2-core machine: data/test ~1 min, data/train ~6 min, data/cf-head ~6 min, then the
# first resume builds the feature cache of data/train (~10 min, rank 0) before training. Each
# generator resumes from its index, so re-running this after an interruption redoes nothing.
set -euo pipefail
cd "$(dirname "$0")/../.."
CBP=.venv/bin/cbp-prio
[ -x "$CBP" ] || make install
$CBP generate --out data/test --scenes 3000 --seed 1000 --workers 2 --no-progress
$CBP generate --out data/train --scenes 60000 --seed 1 --workers 2 --no-progress
$CBP counterfactuals --out data/cf-head --scenes 50 --seed 1400 --workers 2 --no-progress
exec training/cbp_v2/resume.sh "$@"
