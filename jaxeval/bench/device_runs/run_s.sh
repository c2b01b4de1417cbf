#!/usr/bin/env bash
# Session 16's first device call. (1) The GPU's draws of 23 more of the 177 objects (sample_drift.py;
# positions 6:177:12 and 3:177:24), then the float64 scipy reference on the GPU's draws of 6:177:12
# (ref_winners.py, JAXEVAL_REF_SAMPLES) as a kept job on the host's CPUs that lives on into the next calls
# (run_t.sh, run_u.sh). (2) On the GPU meanwhile: the exhaustive D1 pipeline over the 177 objects at batch
# 32 twice, in two processes (two compiles), under XLA's deterministic-ops flag: do the winners still move
# between compiles (session 14's open question)?
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1; nproc
K=/tmp/keep; mkdir -p $K
P=$(python3 -c "print(','.join(map(str, sorted(set(range(6, 177, 12)) | set(range(3, 177, 24))))))")
log drift $P
timeout ${T_S:-200} python3 jaxeval/bench/device_runs/sample_drift.py $K/drift_gpu.npz $P | tail -2
cp $K/drift_gpu.npz $O/
log reference starts
keep_start ref 19 "JAXEVAL_REF_SAMPLES=$K/drift_gpu.npz JAX_PLATFORMS=cpu python3 jaxeval/bench/device_runs/ref_winners.py \
  ${REF_SLICE:-6:177:12} /tmp/keep_ref/ref.jsonl"
F=--xla_gpu_deterministic_ops=true
XLA_FLAGS=$F python3 -c "import jax; jax.devices()" 2>/dev/null || F=--xla_gpu_exclude_nondeterministic_ops=true
echo "flag $F"; echo "$F" > $K/flag
for r in 1 2; do
  log d1 177 batch 32 $F run $r
  XLA_FLAGS=$F timeout ${T_D1:-200} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 \
    --stages 0:0:100:1 --batch 32 --out $O/d1_det_b32_$r.json | grep "jaxeval (sample\|first_run_s\|bytes"
  cp $O/d1_det_b32_$r.json $K/ 2>/dev/null
done
log waiting for the reference
keep_wait ref ${T_END:-560} ref.jsonl
log done
