#!/usr/bin/env bash
# Reproduce the shipped model (cbp-3cc24fd14e07) and Table I from scratch on this CPU, into runs/repro/
# (the committed runs in training/ and reports/table1_runs/ are not touched until the final export):
#   data -> the four Table I fusion variants (the earlier recipe, --legacy-recipe) -> the current recipe on observational
#   scenes (training/cbp_v2: a 23,440-step schedule stopped at step 5,800) -> fine-tune on counterfactual
#   ego-plan branches (training/cbp_v3: 2,500 steps) -> the same mix to the 1.5 M scene-sample budget
#   (training/cbp_v4: 15,140 steps) -> evaluation, Table I, export into cbp_prio/shipped_model.
# About 1 h of data, 4 x 42 min of variants side by side, ~3 h (v2) + 1 h (v3) + 2.7 h (v4) of data-parallel
# training on 2 cores. Every training step resumes exactly: rerun the script after an interruption (finished steps exit at once).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/repro}
VARIANT_STEPS=${VARIANT_STEPS:-1600}
TEST_SCENES=${TEST_SCENES:-600}
TORCHRUN=(env OMP_NUM_THREADS=1 .venv/bin/torchrun --standalone --nproc_per_node 2 -m cbp_prio.cli train)
CONTROLS=(--control-data data/test --control-scenes 48 --control-counterfactuals data/cf-head)

# data/train (seed 1, 60,000 scenes), data/test (seed 1000, 3,000), data/cf-head (seed 1400, 50 counterfactual scenes)
source training/prepare_data.sh
$CBP counterfactuals --out data/cf-train --scenes 1000 --seed 7 --workers 2 --removals 0 --shard-size 50 --no-progress
$PY -m cbp_prio.model.interventional --cf data/cf-train --out data/cf-train-scenes

resume_flag() { [[ -f "$1/checkpoint.pt" ]] && echo --resume || true; }

# Table I: the four fusion variants, same steps, batch and seed, one thread each, side by side
for fusion in early none late early_late; do
  $PY -m cbp_prio.cli train --data data/train --out "$OUT/table1/$fusion" --fusion $fusion --legacy-recipe \
      --steps "$VARIANT_STEPS" --threads 1 --checkpoint-every 200 --no-progress $(resume_flag "$OUT/table1/$fusion") &
done
wait

# the current recipe on observational scenes: the schedule of training/cbp_v2, stopped where that run was stopped
"${TORCHRUN[@]}" --data data/train --out "$OUT/v2" --steps 23440 --warmup-steps 500 --batch-size 32 --threads 1 \
  --checkpoint-every 100 --log-every 20 "${CONTROLS[@]}" --stop-at-step 5800 --no-progress $(resume_flag "$OUT/v2")

# fine-tune with half of each batch from the counterfactual ego-plan branches (only rows that query the ego are
# trained there) from another run's checkpoint, or resume exactly: finetune OUT INIT STEPS WARMUP LR SEED
finetune() {
  local init=(--init-from "$2")
  [[ -f "$1/checkpoint.pt" ]] && init=(--resume)
  "${TORCHRUN[@]}" --data data/train --out "$1" "${init[@]}" \
    --steps "$3" --warmup-steps "$4" --lr "$5" --seed "$6" --batch-size 32 --threads 1 \
    --interventional-data data/cf-train-scenes --interventional-fraction 0.5 \
    --checkpoint-every 100 --log-every 20 "${CONTROLS[@]}" --no-progress
}
finetune "$OUT/v3" "$OUT/v2/checkpoint.pt" 2500 50 5e-4 3
# the long run to the 1.5 M scene-sample budget (training/cbp_v4): the same recipe and data mix from the v3
# checkpoint, fresh AdamW, one cosine over the remaining 15,140 steps x 64 scene-samples
finetune "$OUT/v4" "$OUT/v3/checkpoint.pt" 15140 100 4e-4 4

$CBP evaluate --data data/test --model "$OUT/v4/model.pt" --max-scenes "$TEST_SCENES" --threads 1 \
  --counterfactuals data/cf-head --json reports/eval_shipped.json
$CBP fusion-table --data data/test --runs "$OUT/table1" --out reports/table1 --max-scenes "$TEST_SCENES" \
  --extra "Early fusion, issue-15 recipe + counterfactual branches, 531 k samples (previous)=$OUT/v3/model.pt" \
  --extra "Early fusion, issue-15 recipe + counterfactual branches, 1.5 M samples (shipped)=$OUT/v4/model.pt"
$PY -m export --checkpoint "$OUT/v4/model.pt" --out cbp_prio/shipped_model --eval-json reports/eval_shipped.json \
  --data data/test --av2 ../shared/fixtures/av2/0a1e6f0a-1817-4a98-b02e-db8c9327d151
