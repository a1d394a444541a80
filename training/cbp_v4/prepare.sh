#!/bin/bash
# Rebuild the data folders of the long run on a fresh machine (data/ is not in git; the same folders as
# training/cbp_v3/prepare.sh: data/test, data/train, data/cf-head ~13 min, data/cf-train ~29 min,
# data/cf-train-scenes ~1 min on the idle 2-core machine; every generator resumes from its index), then
# continue the run exactly from training/cbp_v4/checkpoint.pt:
#   training/cbp_v4/prepare.sh [--no-progress]
set -euo pipefail
cd "$(dirname "$0")/../.."
source training/prepare_interventional_data.sh
if [ -f training/cbp_v4/checkpoint.pt ]; then exec training/cbp_v4/run.sh --resume "$@"; fi
exec training/cbp_v4/run.sh "$@"
