#!/bin/bash
# The README's end-to-end run with 16 distractor observables in the file (run it in an empty directory):
#   mkdir -p runs/e2e-distractors && cd runs/e2e-distractors && ../../studies/distractors/e2e_distractors.sh
set -e
ROOT=$(cd "$(dirname "$0")/.." && pwd)
M=$ROOT/scripts/mpen
PY=$ROOT/.venv/bin/python
D=16
NAMES=$($PY -c "from mpen.envs import distractors as ds; print(','.join(ds.column_names(ds.make_params($D))))")
COLS="--obs x,x_dot,theta,$NAMES --action action --reward reward --episode episode --time t --terminal terminal"
START=$(date +%s)
$M simulate --out cartpole-d16.csv --episodes 1000 --behaviour-episodes 50 --epsilon 0.2 --max-steps 500 --seed 0 --distractors 16
for H in 0 24; do
  for S in 0; do
    T0=$(date +%s)
    $M fit --data cartpole-d16.csv $COLS --seed $S --hidden-dim $H --out model-h$H-s$S 2>fit-h$H-s$S.log
    $M evaluate --data cartpole-d16.csv --model model-h$H-s$S --out eval-h$H-s$S.json
    $M plan --data cartpole-d16.csv --model model-h$H-s$S --out policy-h$H-s$S
    $PY -c "import mpen, numpy as np, json; from mpen.data.simulate import balanced_steps; s = balanced_steps(mpen.load_policy('policy-h$H-s$S'), 20, 100_000, seed=123, distractors=16); print(json.dumps({'h': $H, 'seed': $S, 'median': float(np.median(s)), 'mean': float(s.mean()), 'min': int(s.min()), 'max': int(s.max()), 'at_cap': int((s>=100000).sum()), 'seconds': $(date +%s)-$T0}))" >> steps.jsonl
  done
done
echo total $(( $(date +%s) - START )) >> steps.jsonl
