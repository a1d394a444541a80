#!/bin/bash
# Warm-started fine-tune of the shipped model, the agent-plan arm: half of every batch ordinary scenes of data/train, half the branches of data/cf-train-agents-scenes (ego-plan shards and agent-plan shards, in which agent j follows an exogenous plan and is queried where the ego would be: p(ego, others | do(agent j's plan))).
# 1,000 steps x 32 scenes x 2 processes (~10 min at 0.6 s/step on both cores), AdamW fresh, cosine from 1e-4, seed 6:
#   training/cbp_v6/run.sh [--no-progress]              start
#   training/cbp_v6/run.sh --resume [--no-progress]      continue exactly from training/cbp_v6/checkpoint.pt
# Needs the data folders of training/prepare_agent_plan_data.sh (training/cbp_v6/prepare.sh builds them and resumes).
set -euo pipefail
cd "$(dirname "$0")/../.."
OMP_NUM_THREADS=1 exec nice -n 5 .venv/bin/torchrun --standalone --nproc_per_node 2 -m cbp_prio.cli train \
  --data data/train --out training/cbp_v6 --init-from cbp_prio/shipped_model/model.pt \
  --steps 1000 --warmup-steps 50 --lr 1e-4 --seed 6 --batch-size 32 --threads 1 \
  --interventional-data data/cf-train-agents-scenes --interventional-fraction 0.5 \
  --checkpoint-every 100 --log-every 20 --control-data data/test --control-scenes 48 \
  --control-counterfactuals data/cf-head "$@"
