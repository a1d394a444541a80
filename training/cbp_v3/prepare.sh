#!/bin/bash
# Rebuild what the interventional fine-tune needs on a fresh machine (data/ is not in git), then continue it
# exactly from training/cbp_v3/checkpoint.pt:
#   training/cbp_v3/prepare.sh [--no-progress]
# training/prepare_data.sh builds data/test, data/train and data/cf-head (~13 min on the idle 2-core machine);
# then data/cf-train ~29 min, data/cf-train-scenes ~1 min; the first run then builds the feature caches
# (~10 min, rank 0). Every generator resumes from its index, so re-running this redoes nothing.
set -euo pipefail
cd "$(dirname "$0")/../.."
source training/prepare_interventional_data.sh
exec training/cbp_v3/run.sh --resume "$@"
