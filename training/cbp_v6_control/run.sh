#!/bin/bash
# Warm-started fine-tune of the shipped model, the control of training/cbp_v6: the same recipe
# (training/finetune_agent_plans.sh) and the same ego-plan branches (data/cf-train-agents-egoplans) without the
# agent-plan shards, so that a gain of cbp_v6 over this arm is the agent-plan data's and not more training's.
#   training/cbp_v6_control/run.sh [--no-progress]              start
#   training/cbp_v6_control/run.sh --resume [--no-progress]      continue exactly from training/cbp_v6_control/checkpoint.pt
# Needs the data folders of training/prepare_agent_plan_data.sh (training/cbp_v6_control/prepare.sh builds them).
set -euo pipefail
cd "$(dirname "$0")/../.."
exec training/finetune_agent_plans.sh training/cbp_v6_control data/cf-train-agents-egoplans "$@"
