#!/usr/bin/env bash
# Every condition and the user path on tiny budgets, into OUT (replaced), for benchmarks/check_same.py:
#   benchmarks/check_same_runs.sh /tmp/before   (old code)  ...  benchmarks/check_same_runs.sh /tmp/after
#   .venv/bin/python benchmarks/check_same.py compare /tmp/before /tmp/after
set -euo pipefail
OUT=$(realpath -m "$1")
cd "$(dirname "$0")/.."
M=scripts/mpen
rm -rf "$OUT"; mkdir -p "$OUT"
S="--set mpen.transitions=3000 --set mpen.training.max_epochs=5"
$M reproduce --quick --out $OUT/quick --workers 2 2>$OUT/quick.log
$M reproduce --conditions full-nfq,observed-nfq,stack-nfq --trials 2 --budget 3000 --set nfq.gamma=0.99 --out $OUT/nfq --workers 2 2>$OUT/nfq.log
$M reproduce --conditions mpen-nfq,mpen-rcnn,dcrnn,stack,dcrnn-nfq --trials 2 --budget 3000 $S --cache $OUT/cache --out $OUT/nets --workers 2 2>$OUT/nets.log
# same again from the cache (loads the networks)
$M reproduce --conditions mpen,dcrnn --trials 2 --budget 3000 $S --cache $OUT/cache --out $OUT/cached --workers 2 2>$OUT/cached.log
$M reproduce --conditions full,observed,mpen,mpen-rcnn,stack,stack-nfq,dcrnn,dcrnn-nfq --trials 2 --budget 3000 --distractors 4 $S --out $OUT/dist --workers 2 2>$OUT/dist.log
$M reproduce --conditions mpen,mpen-nfq,stack --trials 2 --budget 3000 $S --set mpen.retrain_at=2000 --set mpen.table_seed=true --set mpen.retrain_epochs=3 --out $OUT/retrain --workers 2 2>$OUT/retrain.log
$M reproduce --conditions mpen-nfq,mpen-rcnn --trials 2 --budget 3000 $S --set mpen.features=state+obs --set rcnn.rounds=1 --set rcnn.round_transitions=500 --set rcnn.control.steps=50 --set nfq.ensemble=2 --set nfq.optimizer=rprop --set nfq.average=0.1 --out $OUT/variants --workers 2 2>$OUT/variants.log
$M reproduce --conditions full,observed,mpen --trials 2 --budget 3000 $S --set table.method=sigma --set table.rotate=pca --out $OUT/sigma --workers 2 2>$OUT/sigma.log
$M reproduce --conditions full,observed --trials 2 --budget 3000 --set table.method=quantile --set table.rotate=whiten --set table.refit=false --out $OUT/quantile --workers 2 2>$OUT/quantile.log
$M reproduce --conditions full,observed --trials 2 --budget 2000 --grid table.gamma=0.9,0.95 --out $OUT/grid --workers 2 2>$OUT/grid.log
# the data-efficient pipeline (equal data, the regulator, the closed loop) and MPC
$M reproduce --preset efficient --quick --set mpen.training.max_epochs=5 --out $OUT/efficient --workers 2 2>$OUT/efficient.log
$M reproduce --conditions mpen-mpc,full-lqr,observed-lqr --trials 2 --budget 2000 $S --set mpc.rounds=1 --set mpc.round_transitions=500 --out $OUT/mpc-lqr --workers 2 2>$OUT/mpc-lqr.log
# the user path
$M simulate --out $OUT/log.csv --episodes 150 --seed 3 2>>$OUT/user.log
$M simulate --out $OUT/log-d.csv --episodes 60 --behaviour-episodes 20 --seed 4 --distractors 5 2>>$OUT/user.log
F="--obs x,x_dot,theta --action action --reward reward --episode episode --time t --terminal terminal"
$M fit --data $OUT/log.csv $F --out $OUT/model --max-epochs 5 --past 4 --future 6 2>>$OUT/user.log
$M fit --data $OUT/log-d.csv --obs x,x_dot,theta,d_osc0,d_ar0,d_ou0,d_osc1,d_ar1 --action action --reward reward --episode episode --terminal terminal --out $OUT/model-d --max-epochs 3 --past 3 --future 4 --hidden-dim 8 2>>$OUT/user.log
$M plan --data $OUT/log.csv --model $OUT/model --out $OUT/policy-table 2>>$OUT/user.log
$M plan --data $OUT/log.csv --model $OUT/model --out $OUT/policy-quantile --method quantile --bins 5 --gamma 0.95 2>>$OUT/user.log
$M plan --data $OUT/log.csv --model $OUT/model --out $OUT/policy-nfq --method nfq --iterations 5 --steps 20 2>>$OUT/user.log
$M plan --data $OUT/log.csv --model $OUT/model --out $OUT/policy-rcnn --method rcnn --steps 30 2>>$OUT/user.log
$M plan --data $OUT/log-d.csv --model $OUT/model-d --out $OUT/policy-d --method sigma 2>>$OUT/user.log
$M evaluate --data $OUT/log.csv --model $OUT/model --out $OUT/eval.json 2>>$OUT/user.log
$M encode --data $OUT/log.csv --model $OUT/model --out $OUT/states.csv 2>>$OUT/user.log
$M plan --data $OUT/log.csv --model $OUT/model --out $OUT/policy-lqr --method lqr 2>>$OUT/user.log
$M plan --data $OUT/log.csv --model $OUT/model --out $OUT/policy-mpc --method mpc --rest-action 1 2>>$OUT/user.log
$M evaluate-policy --data $OUT/log.csv --policy $OUT/policy-table $F --gamma 0.95 --bootstrap 20 --fqe-iterations 5 --out $OUT/ope-fqe.json 2>>$OUT/user.log
$M evaluate-policy --data $OUT/log.csv --policy $OUT/policy-nfq $F --gamma 0.95 --bootstrap 20 --method model --model-steps 50 --out $OUT/ope-model.json 2>>$OUT/user.log
# an Industrial Benchmark log: fit with the plant preset, plan, evaluate
$M simulate --plant ib --setpoint 10,50,90 --episodes 6 --max-steps 200 --seed 5 --out $OUT/ib.csv 2>>$OUT/user.log
I="--obs p,v,g,h,f,c --action delta_v,delta_g,delta_h --reward reward --episode episode --time t"
$M fit --data $OUT/ib.csv $I --preset plant --max-epochs 3 --past 5 --future 5 --out $OUT/model-ib 2>>$OUT/user.log
$M evaluate --data $OUT/ib.csv --model $OUT/model-ib --out $OUT/eval-ib.json 2>>$OUT/user.log
$M plan --data $OUT/ib.csv --model $OUT/model-ib --method mpc --out $OUT/policy-ib-mpc 2>>$OUT/user.log
$M plan --data $OUT/ib.csv --model $OUT/model-ib --method nfq --iterations 3 --steps 20 --out $OUT/policy-ib-nfq 2>>$OUT/user.log
# the network controller with the observation, a table on continuous actions, the regulator with distractors
$M plan --data $OUT/log.csv --model $OUT/model --out $OUT/policy-nfq-obs --method nfq --iterations 3 --steps 20 --with-observation 2>>$OUT/user.log
$M plan --data $OUT/ib.csv --model $OUT/model-ib --method fixed --bins 3 --out $OUT/policy-ib-table 2>>$OUT/user.log
$M plan --data $OUT/log-d.csv --model $OUT/model-d --out $OUT/policy-d-lqr --method lqr --regulate x=1,theta=10 2>>$OUT/user.log
.venv/bin/python benchmarks/check_same.py trace $OUT/trace.npz 2>>$OUT/user.log
echo done
