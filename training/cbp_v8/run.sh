#!/bin/bash
# The agent-plan branches in the last stage of the full schedule: the training/cbp_v4 recipe (the stage that gave
# the shipped model) from the same training/cbp_v3 checkpoint, the same steps, batch, learning rate, warm-up and
# seed, with the interventional half of every batch drawn from data/cf-train-agents-scenes (ego-plan and
# agent-plan branches: p(ego, others | do(agent j's plan))) instead of data/cf-train-scenes (ego-plan branches
# only). The shipped model is its control; the short warm-started fine-tunes (training/cbp_v6, cbp_v7) lost
# accuracy to the restart, which this run does not have. ~2.7 h of both cores, over several sessions:
#   training/cbp_v8/run.sh [--no-progress]              start
#   training/cbp_v8/run.sh --resume [--no-progress]      continue exactly from training/cbp_v8/checkpoint.pt
# Needs the data folders of training/prepare_agent_plan_data.sh (training/cbp_v8/prepare.sh builds them and resumes).
set -euo pipefail
cd "$(dirname "$0")/../.."
OMP_NUM_THREADS=1 exec nice -n "${NICE:-5}" .venv/bin/torchrun --standalone --nproc_per_node 2 -m cbp_prio.cli train \
  --data data/train --out training/cbp_v8 --init-from training/cbp_v3/checkpoint.pt \
  --steps 15140 --warmup-steps 100 --lr 4e-4 --seed 4 --batch-size 32 --threads 1 \
  --interventional-data data/cf-train-agents-scenes --interventional-fraction 0.5 \
  --checkpoint-every 100 --log-every 20 --control-data data/test --control-scenes 48 \
  --control-counterfactuals data/cf-head "$@"
