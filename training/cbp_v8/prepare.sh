#!/bin/bash
# Rebuild the data folders of this run on a fresh machine (data/ is not in git), then start or continue it:
#   training/cbp_v8/prepare.sh [--no-progress]
set -euo pipefail
cd "$(dirname "$0")/../.."
source training/prepare_agent_plan_data.sh
if [ -f training/cbp_v8/checkpoint.pt ]; then exec training/cbp_v8/run.sh --resume "$@"; fi
exec training/cbp_v8/run.sh "$@"
