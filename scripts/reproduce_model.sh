#!/usr/bin/env bash
# Reproduce the shipped model and its Table I from scratch on this CPU (about 2 hours on 2 cores):
# data -> four fusion variants trained with the same budget -> Table I -> ship the best (late-fusion)
# variant into cbp_prio/shipped_model/ -> ONNX export verified against torch.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
STEPS=${STEPS:-1600}
TEST_SCENES=${TEST_SCENES:-1000}

$PY -m cbp_prio.cli generate --out data/train --scenes 60000 --seed 1 --workers 2
$PY -m cbp_prio.cli generate --out data/test --scenes 3000 --seed 1000 --workers 2

# the four variants of Table I, same steps, batch and seed; one thread each, run side by side
for fusion in early none late early_late; do
  $PY -m cbp_prio.cli train --data data/train --out runs/table1/$fusion --fusion $fusion \
      --steps "$STEPS" --threads 1 --checkpoint-every 200 --no-progress &
done
wait

$PY -m cbp_prio.cli fusion-table --data data/test --runs runs/table1 --out reports/table1 --max-scenes "$TEST_SCENES"
$PY - <<'PYEOF'
import json
rows = json.load(open("reports/table1.json"))
json.dump(rows["late"], open("reports/eval_shipped.json", "w"), indent=2)
PYEOF
# late fusion: best wADE, minADE and conditional gain of the four here; the export copies model.pt beside the graphs
$PY -m export --checkpoint runs/table1/late/model.pt --out cbp_prio/shipped_model --eval-json reports/eval_shipped.json --data data/test
