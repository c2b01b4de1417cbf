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
K=/tmp/keep; mkdir -p $K
log slow tier starts
slow_start
log d1 exhaustive fused 177
timeout ${T_D1:-150} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 --stages 0:0:100:1 \
  --out $O/d1_fused177.json | grep "jaxeval (sample\|first_run\|bytes"
cp $O/d1_fused177.json $K/ 2>/dev/null
log align bowl mug
timeout ${T_A:-240} python3 -m jaxeval.bench align --object 024_bowl,025_mug --probe noisy --no-reference --repeat 1 \
  --out $O/align_plans.json | tail -12
log waiting for the slow tier
slow_wait ${T_END:-560}
log done
