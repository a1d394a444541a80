#!/bin/bash
# Rebuild the data folders of this arm on a fresh machine (data/ is not in git), then start or continue the run:
#   training/cbp_v6_control/prepare.sh [--no-progress]
set -euo pipefail
cd "$(dirname "$0")/../.."
source training/prepare_agent_plan_data.sh
if [ -f training/cbp_v6_control/checkpoint.pt ]; then exec training/cbp_v6_control/run.sh --resume "$@"; fi
exec training/cbp_v6_control/run.sh "$@"
