#!/usr/bin/env bash
# Session 15's second device call, right after run_o.sh on the same warm machine: waits for the slow
# tier that run_o.sh started (its log and JUnit XML come back), and meanwhile on the GPU the exhaustive
# D1 pipeline over the 177 objects at batches 64 and 96 (the chunked seed lowered the peak; the same
# winners expected: --winners-from run_o.sh's batch-32 run). If the machine is a fresh one (the slow
# tier is not running), the slow tier's objects that run_o.sh did not finish are run here instead
# (SLOW_K, a pytest -k expression).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
K=/tmp/keep; mkdir -p $K
if [ ! -f $S/t0 ]; then
  log fresh machine: slow tier "${SLOW_K:-all}"
  slow_start "${SLOW_K:-paper_size}"
fi
W=(); [ -f $K/d1_fused177.json ] && W=(--winners-from $K/d1_fused177.json)
for b in 64 96; do
  log d1 exhaustive fused 177 batch $b
  timeout ${T_D1:-150} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 --stages 0:0:100:1 \
    --batch $b "${W[@]}" --out $O/d1_fused177_b$b.json | grep "jaxeval (sample\|first_run\|winners_vs\|bytes"
done
log waiting for the slow tier
slow_wait ${T_END:-570}
log done
