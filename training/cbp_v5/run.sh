#!/bin/bash
# Issue 15, the query-mode compatibility (ModelConfig.mode_compat) measured against its control: two
# fine-tunes of the shipped model (training/cbp_v4's end, cbp_prio/shipped_model/model.pt, 1,500,160
# scene-samples) with the same recipe, data mix (half ordinary scenes of data/train, half counterfactual
# ego-plan branches of data/cf-train-scenes), schedule (2,000 steps x 32 scenes, one process, peak lr 3e-4,
# 50 warm-up steps, one cosine) and seed; they differ only in --mode-compat:
#   training/cbp_v5/run.sh compat  [--resume] [--no-progress]   the new module (zero-initialised)
#   training/cbp_v5/run.sh control [--resume] [--no-progress]   the same steps without it
#   training/cbp_v5/run.sh compat_lr10 [--resume] [--no-progress]  the module with 10x the learning rate
#     (--new-module-lr-scale 10: at 1x its zero-initialised output layer had moved to |w| < 0.08 by step 1,000)
#   training/cbp_v5/run.sh more_branches [--resume] [--no-progress]  the control's network and steps with twice
#     the counterfactual branch scenes (data/cf-train + data/cf-train-b, seed 8), built by
#     training/cbp_v5/prepare_more_branches.sh
#   training/cbp_v5/run.sh conflict [--resume] [--no-progress]  explicit conflict-timing features of each
#     (query, target) in the query encoder (--query-conflict, zero-initialised layer, its lr x10)
#   training/cbp_v5/run.sh sampled_plans [--resume] [--no-progress]  more_branches with the sampled speed-profile
#     ego plans added to the second folder's scenes (data/cf-train + data/cf-train-c, built by
#     training/cbp_v5/prepare_sampled_branches.sh): against more_branches it differs only in those plans
#   training/cbp_v5/run.sh control_seed6 [--resume] [--no-progress]  the control with another seed: the spread
#     of the 600-scene numbers between two runs that differ in nothing but the seed (session 12 started it and stopped it unfinished)
#   training/cbp_v5/run.sh pair_gate [--resume] [--no-progress]  copy gains that also read the pair relation (soft
#     in-lane leader / follower now, query path entering the target's lane ahead; --query-pair-gate,
#     zero-initialised layer, its lr x10): the control's data and steps
#   training/cbp_v5/run.sh surprise [--resume] [--no-progress]  the control with each conditional row's loss weighted
#     by its query's surprise (the marginal row's wADE of the query agent against the query, over the batch
#     mean, clipped to [0.25, 4]; --surprise-weight 1): more weight where the query is news
# The two run side by side, one core each. Needs the data folders of training/prepare_interventional_data.sh.
set -euo pipefail
cd "$(dirname "$0")/../.."
arm="${1:?usage: training/cbp_v5/run.sh ARM [--resume] [--no-progress]}"
shift
branches=data/cf-train-scenes
case "$arm" in
  compat) extra=(--mode-compat) ;;
  control) extra=() ;;
  compat_lr10) extra=(--mode-compat --new-module-lr-scale 10) ;;
  more_branches) extra=(); branches=data/cf-train-2x-scenes ;;
  conflict) extra=(--query-conflict --new-module-lr-scale 10) ;;
  sampled_plans) extra=(); branches=data/cf-train-sampled-scenes ;;
  control_seed6) extra=(--seed 6) ;;
  pair_gate) extra=(--query-pair-gate --new-module-lr-scale 10) ;;
  surprise) extra=(--surprise-weight 1) ;;
  *) echo "training/cbp_v5/run.sh: unknown arm '$arm' (compat, control, compat_lr10, more_branches, conflict, sampled_plans, control_seed6, pair_gate or surprise)" >&2; exit 2 ;;
esac
OMP_NUM_THREADS=1 exec nice -n 5 .venv/bin/cbp-prio train \
  --data data/train --out "training/cbp_v5/$arm" --init-from cbp_prio/shipped_model/model.pt \
  --steps 2000 --warmup-steps 50 --lr 3e-4 --seed 5 --batch-size 32 --threads 1 \
  --interventional-data "$branches" --interventional-fraction 0.5 \
  --checkpoint-every 250 --log-every 20 --control-data data/test --control-scenes 48 \
  --control-counterfactuals data/cf-head "${extra[@]}" "$@"
