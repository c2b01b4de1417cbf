#!/usr/bin/env bash
# Session 16's second device call, right after run_s.sh on the same warm machine: the kept reference job
# goes on; on the GPU the D1 pipeline over the 177 objects under the deterministic-ops flag at batch 64
# (do batches still move winners?), and without it at batch 32 under the same host load (the flag's cost;
# winners against session 15's run of the same commit's engine).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
K=/tmp/keep
[ -f /tmp/keep_ref/log ] || echo "fresh machine: no kept reference job"
F=$(cat $K/flag 2>/dev/null || echo --xla_gpu_deterministic_ops=true)
log d1 177 batch 64 $F
XLA_FLAGS=$F timeout ${T_D1:-200} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 \
  --stages 0:0:100:1 --batch 64 --out $O/d1_det_b64.json | grep "jaxeval (sample\|first_run_s\|bytes"
log d1 177 batch 32 without the flag
timeout ${T_D1:-200} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 \
  --stages 0:0:100:1 --batch 32 --out $O/d1_b32.json | grep "jaxeval (sample\|first_run_s\|bytes"
log waiting for the reference
keep_wait ref ${T_END:-560} ref.jsonl
log done
