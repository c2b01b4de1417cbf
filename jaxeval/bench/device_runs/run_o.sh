#!/usr/bin/env bash
# Session 15's first device call. (1) The slow tier (`pytest -m slow tests/test_align_exact.py`: 8 real
# YCB objects at the paper's size, 512 starts x 10,000 points, our CPU engine against the float64 scipy
# exhaustive reference) on the host's CPUs, JAX on the CPU, the meshes written from the packed npz as
# PLY (export_ycb.py) for the tests' fixtures (JAXEVAL_SHARED_DATA). It runs in its own process session
# (setsid), so it lives on into the next call (run_p.sh) while the machine stays warm; niced beside the
# GPU work. (2) On the GPU meanwhile: the exhaustive D1 pipeline over the 177 objects at the defaults
# (fused plan; the device peak after the chunked seed; winners with rotations), then bench align on the
# bowl and mug (every plan, unbounded, certified).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name --format=csv,noheader | head -1; nproc
S=/tmp/slow; K=/tmp/keep; mkdir -p $S $K
python3 jaxeval/bench/device_runs/export_ycb.py $S/data/ycb_models
log slow tier starts
JAXEVAL_SHARED_DATA=$S/data JAX_PLATFORMS=cpu OMP_NUM_THREADS=$(nproc) setsid nohup nice -n 10 bash -c \
  "date +%s > $S/t0; python3 -m pytest -m slow tests/test_align_exact.py -v -p no:cacheprovider --durations=0 \
   --junitxml=$S/slow.xml > $S/slow.log 2>&1; echo \$? > $S/rc; date +%s > $S/t1" > /dev/null 2>&1 < /dev/null &
log d1 exhaustive fused 177
timeout ${T_D1:-150} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 --stages 0:0:100:1 \
  --out $O/d1_fused177.json | grep "jaxeval (sample\|first_run\|bytes"
cp $O/d1_fused177.json $K/ 2>/dev/null
log align bowl mug
timeout ${T_A:-240} python3 -m jaxeval.bench align --object 024_bowl,025_mug --probe noisy --no-reference --repeat 1 \
  --out $O/align_plans.json | tail -12
log waiting for the slow tier
while [ ! -f $S/rc ] && [ $SECONDS -lt ${T_END:-560} ]; do sleep 5; done
cp $S/slow.log $S/t0 $O/; [ -f $S/rc ] && cp $S/rc $S/t1 $S/slow.xml $O/
grep -E "PASSED|FAILED|ERROR|passed|failed" $S/slow.log | tail -12
log done
