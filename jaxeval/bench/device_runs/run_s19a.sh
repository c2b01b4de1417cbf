#!/usr/bin/env bash
# Session 19, call 1: the Delaunay walk engine (geometry/nn_walk.py) on the GPU. The slow tier starts as a kept
# job on the host's cores (session 18's run_z.sh part; second call: run_s19b.sh waits for it); then the walk
# kernel against the bounded kernel on one launch block (walk_check.py), the D1 pass over the 177 objects on
# host draws with the walk engine (winners against session 18's brute64 rows), and the bounded engine's pass
# on every fourth object beside the walk's on the same ones (warm passes: --repeat 1).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1; nproc
B64=jaxeval/bench/device_runs/results/2026-12-25-h100-s18/call2_b64_ref.jsonl
log slow tier; slow_start
log walk_check; timeout 150 python3 jaxeval/bench/device_runs/walk_check.py $O/walk_check.json 2>&1 | grep -v Warning | cut -c1-330
log d1 walk 177; timeout 200 python3 -m jaxeval.bench d1 --objects 177 --repeat 1 --ref-objects 0 --samples host \
  --stages 0:0:100:1 --batch 32 --nn-method walk --out $O/d1_walk.json | grep -v "^  winners"
python3 jaxeval/bench/device_runs/compare_winners.py $O/d1_walk.json $B64 | tail -15
for nn in walk pallas; do
  log d1 $nn every fourth; timeout 150 python3 -m jaxeval.bench d1 --objects 177 --items 0:177:4 --repeat 1 --ref-objects 0 \
    --samples host --stages 0:0:100:1 --batch 32 --nn-method $nn --out $O/d1_q4_$nn.json | grep "jaxeval (\|first_run\|batch"
done
log done; tail -3 /tmp/keep_slow/log
