#!/bin/bash
# The one recipe of the agent-plan fine-tunes (training/cbp_v6 and its control training/cbp_v6_control), so
# that the two arms differ only in their interventional folder: a warm start from the shipped model, 1,000 steps
# x 32 scenes x 2 processes (~10 min at 0.6 s/step on both cores), AdamW fresh, cosine from 1e-4 (a run.sh may pass
# another --lr after the two folders: the last one counts), seed 6, half
# of every batch ordinary scenes of data/train and half the branches of INTERVENTIONAL_DIR:
#   training/finetune_agent_plans.sh RUN_DIR INTERVENTIONAL_DIR [--resume] [--no-progress]
# Needs the data folders of training/prepare_agent_plan_data.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
out=$1 inter=$2
shift 2
OMP_NUM_THREADS=1 exec nice -n 5 .venv/bin/torchrun --standalone --nproc_per_node 2 -m cbp_prio.cli train \
  --data data/train --out "$out" --init-from cbp_prio/shipped_model/model.pt \
  --steps 1000 --warmup-steps 50 --lr 1e-4 --seed 6 --batch-size 32 --threads 1 \
  --interventional-data "$inter" --interventional-fraction 0.5 \
  --checkpoint-every 100 --log-every 20 --control-data data/test --control-scenes 48 \
  --control-counterfactuals data/cf-head "$@"
