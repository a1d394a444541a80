#!/bin/bash
# The agent-plan fine-tune again at a fifth of the learning rate (cosine from 2e-5 instead of 1e-4): training/cbp_v6 and
# its control lost about 1.6 % marginal wADE6 to the restart at 1e-4 (training/cbp_v6/README.md). Same recipe
# otherwise (training/finetune_agent_plans.sh), same data (data/cf-train-agents-scenes); control: training/cbp_v7_control.
#   training/cbp_v7/run.sh [--no-progress]              start
#   training/cbp_v7/run.sh --resume [--no-progress]      continue exactly from training/cbp_v7/checkpoint.pt
# Needs the data folders of training/prepare_agent_plan_data.sh (training/cbp_v6/prepare.sh builds them).
set -euo pipefail
cd "$(dirname "$0")/../.."
exec training/finetune_agent_plans.sh training/cbp_v7 data/cf-train-agents-scenes --lr 2e-5 "$@"
