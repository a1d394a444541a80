#!/bin/bash
# Continue the long run of the current recipe exactly from training/cbp_v2/checkpoint.pt (1.5 M scene-samples budget:
# 23,440 steps x 32 scenes x 2 processes; cosine schedule over the whole budget). Needs data/train
# (`cbp-prio generate --out data/train --scenes 60000 --seed 1`), data/test (3000 scenes, seed 1000) and, for
# the checkpoint controls (they read its first 20 scenes), data/cf-head
# (`cbp-prio counterfactuals --out data/cf-head --scenes 50 --seed 1400 --workers 2`, ~6 min: the same first
# shards as the 1000-scene data/causal-bench of seed 1400, which serves equally).
# Extra arguments are passed on (e.g. --no-progress).
set -euo pipefail
cd "$(dirname "$0")/../.."
OMP_NUM_THREADS=1 exec nice -n 5 .venv/bin/torchrun --standalone --nproc_per_node 2 -m cbp_prio.cli train \
  --data data/train --out training/cbp_v2 --resume --steps 23440 --warmup-steps 500 --batch-size 32 --threads 1 \
  --checkpoint-every 100 --log-every 20 --control-data data/test --control-scenes 48 \
  --control-counterfactuals data/cf-head "$@"
