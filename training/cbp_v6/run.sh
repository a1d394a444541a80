#!/bin/bash
# Warm-started fine-tune of the shipped model, the agent-plan arm: the branches of data/cf-train-agents-scenes
# (ego-plan shards and agent-plan shards, in which agent j follows an exogenous plan and is queried where the ego
# would be: p(ego, others | do(agent j's plan))); the recipe is training/finetune_agent_plans.sh.
#   training/cbp_v6/run.sh [--no-progress]              start
#   training/cbp_v6/run.sh --resume [--no-progress]      continue exactly from training/cbp_v6/checkpoint.pt
# Needs the data folders of training/prepare_agent_plan_data.sh (training/cbp_v6/prepare.sh builds them and resumes).
set -euo pipefail
cd "$(dirname "$0")/../.."
exec training/finetune_agent_plans.sh training/cbp_v6 data/cf-train-agents-scenes "$@"
