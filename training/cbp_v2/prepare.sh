#!/bin/bash
# Rebuild what the long run needs on a fresh machine (data/ is not in git), then continue it:
#   training/cbp_v2/prepare.sh [--no-progress]
# training/prepare_data.sh builds data/test, data/train and data/cf-head (~13 min on the idle 2-core machine);
# the first resume then builds the feature cache of data/train (~10 min, rank 0) before training.
set -euo pipefail
cd "$(dirname "$0")/../.."
source training/prepare_data.sh
exec training/cbp_v2/resume.sh "$@"
