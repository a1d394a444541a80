#!/bin/bash
# The long run toward the 1.5 M scene-sample budget that gave the shipped model: the cbp_v3 fine-tune (531,200
# scene-samples in all: cbp_v2 371,200 + cbp_v3 160,000; the model shipped before it) trained further with
# the same recipe and data mix (half of every batch ordinary scenes of data/train, half counterfactual ego-plan branches of
# data/cf-train-scenes) for the rest of the budget: 15,140 steps x 32 scenes x 2 processes = 968,960
# scene-samples (1,500,160 in all), fresh AdamW, one cosine over all of it (peak 4e-4: a warm restart
# below v3's 5e-4, whose schedule had annealed), seed 4. Spans several sessions:
#   training/cbp_v4/run.sh [--no-progress]              start
#   training/cbp_v4/run.sh --resume [--no-progress]      continue exactly from training/cbp_v4/checkpoint.pt
# Needs the data folders of training/cbp_v3/prepare.sh (training/cbp_v4/prepare.sh builds them and resumes).
set -euo pipefail
cd "$(dirname "$0")/../.."
OMP_NUM_THREADS=1 exec nice -n 5 .venv/bin/torchrun --standalone --nproc_per_node 2 -m cbp_prio.cli train \
  --data data/train --out training/cbp_v4 --init-from training/cbp_v3/checkpoint.pt \
  --steps 15140 --warmup-steps 100 --lr 4e-4 --seed 4 --batch-size 32 --threads 1 \
  --interventional-data data/cf-train-scenes --interventional-fraction 0.5 \
  --checkpoint-every 100 --log-every 20 --control-data data/test --control-scenes 48 \
  --control-counterfactuals data/cf-head "$@"
