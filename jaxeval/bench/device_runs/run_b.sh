#!/usr/bin/env bash
# device call B: schedule study (exhaustive reference, time-budgeted), D1 with the cheapest exact schedule
# re-checked against it, D2 bench with FCL worker processes on the host's cores
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
[ -s .gpu_d1/best_blocks.txt ] && export JAXEVAL_PALLAS_BLOCKS=$(cat .gpu_d1/best_blocks.txt) JAXEVAL_AUTO_NN=${AUTO_NN:-pallas}
echo "blocks=${JAXEVAL_PALLAS_BLOCKS:-default} auto_nn=${JAXEVAL_AUTO_NN:-brute}"
log schedule
timeout ${STUDY_S:-330} python3 -m jaxeval.bench schedule --objects 177 --batch 4 --budget-s ${BUDGET_S:-270} --out $O/study.npz --best-out $O/best_stages.txt
ls -la $O
log d1
ST=$(cat $O/best_stages.txt 2>/dev/null)
timeout 150 python3 -m jaxeval.bench d1 --objects 177 --repeat 1 --ref-objects 0 ${ST:+--stages $ST} --exhaustive-from $O/study.npz --out $O/d1_best.json
log collision
timeout 120 python3 -m jaxeval.bench collision --processes 2,4,8 --repeat 1 --out $O/collision.json
log done
