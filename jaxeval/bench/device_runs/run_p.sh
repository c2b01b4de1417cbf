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
S=/tmp/slow; K=/tmp/keep; mkdir -p $S $K
if [ ! -f $S/t0 ]; then
  log fresh machine: slow tier "${SLOW_K:-all}"
  python3 jaxeval/bench/device_runs/export_ycb.py $S/data/ycb_models
  JAXEVAL_SHARED_DATA=$S/data JAX_PLATFORMS=cpu OMP_NUM_THREADS=$(nproc) setsid nohup nice -n 10 bash -c \
    "date +%s > $S/t0; python3 -m pytest -m slow tests/test_align_exact.py -v -p no:cacheprovider --durations=0 \
     -k '${SLOW_K:-paper_size}' --junitxml=$S/slow.xml > $S/slow.log 2>&1; echo \$? > $S/rc; date +%s > $S/t1" \
    > /dev/null 2>&1 < /dev/null &
fi
W=(); [ -f $K/d1_fused177.json ] && W=(--winners-from $K/d1_fused177.json)
for b in 64 96; do
  log d1 exhaustive fused 177 batch $b
  timeout ${T_D1:-150} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 --stages 0:0:100:1 \
    --batch $b "${W[@]}" --out $O/d1_fused177_b$b.json | grep "jaxeval (sample\|first_run\|winners_vs\|bytes"
done
log waiting for the slow tier
while [ ! -f $S/rc ] && [ $SECONDS -lt ${T_END:-570} ]; do sleep 5; done
cp $S/slow.log $S/t0 $O/; [ -f $S/rc ] && cp $S/rc $S/t1 $S/slow.xml $O/
grep -E "PASSED|FAILED|ERROR|passed|failed" $S/slow.log | tail -12
log done
