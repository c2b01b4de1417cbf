#!/usr/bin/env bash
# Prepared in session 18 for the next device session: the slow tier (pytest -m slow tests/test_align_exact.py,
# 8 YCB objects at 512 starts x 10,000 points: the CPU engine, float64 clouds since session 17, against the
# float64 scipy reference) on the host's 16 cores as a kept job (925 s in session 15: two calls), beside it on
# the GPU the D1 pass with the brute64 reference in the same run over $REF_N objects (bench d1 --ref-engine
# brute64). Second call: `ONLY_WAIT=1 bash run_z.sh` (waits for the slow tier, brings its JUnit XML).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1; nproc
if [ -z "$ONLY_WAIT" ]; then
  log slow tier; slow_start
  log d1 with brute64 in the same run
  timeout ${T_D1:-420} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects ${REF_N:-48} --ref-engine brute64 \
    --samples host --stages 0:0:100:1 --batch 32 --out $O/d1_b64_same_run.json | grep -v "^  winners"
fi
slow_wait ${T_END:-560}
log done
