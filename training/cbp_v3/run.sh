#!/bin/bash
# Interventional fine-tune: the cbp_v2 long run's step-5,800 checkpoint trained further on a mix of
# ordinary scenes (data/train) and counterfactual ego-plan branches (data/cf-train-scenes), half of every batch
# each. On the branch scenes only rows that query the ego are trained (p(others | do(ego plan)); see
# cbp_prio.model.train._batch). Fresh optimiser, its own cosine schedule over --steps.
#   training/cbp_v3/run.sh [--no-progress]            start (or, with --resume added, continue exactly)
# Needs data/train and data/test (training/cbp_v2/prepare.sh builds them), data/cf-head (held-out controls) and
#   cbp-prio counterfactuals --out data/cf-train --scenes 1000 --seed 7 --workers 2 --removals 0 --shard-size 50
#   python -m cbp_prio.model.interventional --cf data/cf-train --out data/cf-train-scenes
# (~27 min and ~1 min on the idle 2-core machine).
set -euo pipefail
cd "$(dirname "$0")/../.."
OMP_NUM_THREADS=1 exec nice -n 5 .venv/bin/torchrun --standalone --nproc_per_node 2 -m cbp_prio.cli train \
  --data data/train --out training/cbp_v3 --init-from training/cbp_v2/checkpoint.pt \
  --steps 2500 --warmup-steps 50 --lr 5e-4 --seed 3 --batch-size 32 --threads 1 \
  --interventional-data data/cf-train-scenes --interventional-fraction 0.5 \
  --checkpoint-every 100 --log-every 20 --control-data data/test --control-scenes 48 \
  --control-counterfactuals data/cf-head "$@"
