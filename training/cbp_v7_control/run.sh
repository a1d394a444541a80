#!/bin/bash
# The control of training/cbp_v7: the same recipe and learning rate (cosine from 2e-5) on the ego-plan branches
# only (data/cf-train-agents-egoplans), so that a gain of cbp_v7 over this arm is the agent-plan data's.
#   training/cbp_v7_control/run.sh [--no-progress]              start
#   training/cbp_v7_control/run.sh --resume [--no-progress]      continue exactly from its checkpoint.pt
# Needs the data folders of training/prepare_agent_plan_data.sh (training/cbp_v6/prepare.sh builds them).
set -euo pipefail
cd "$(dirname "$0")/../.."
exec training/finetune_agent_plans.sh training/cbp_v7_control data/cf-train-agents-egoplans --lr 2e-5 "$@"
