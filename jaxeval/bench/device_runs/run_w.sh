#!/usr/bin/env bash
# Session 18's first device call. (1) On the GPU, the exhaustive D1 pipeline over the 177 objects on the host
# draws (bench d1 --samples host, batch 32: every winner with its inputs' digest). (2) Then, as a job kept
# across calls, the float64 brute-force reference (ref_winners.py with JAXEVAL_REF_ENGINE=brute64:
# bench.brute64 on the GPU, x64) on the same host draws of all 177 objects, the five with scipy rows from
# session 17 first (results/2026-12-22-cpu2-s17/ref_host.jsonl: brute64 against scipy on the same digests),
# then those of (3), then the rest. (3) Beside them on the host's CPUs, the scipy float64 reference on host
# draws of $SCIPY_POS (a kept job): more objects where brute64 meets scipy. run_x.sh waits for both.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1; nproc
SP=${SCIPY_POS:-55,117,76,159,97,118,1,2,3,4,5,6,7,8,9,10}
BP=$(python3 -c "
first = [0, 13, 33, 34, 96] + [int(k) for k in '$SP'.split(',')]
print(','.join(str(k) for k in dict.fromkeys(first + list(range(177)))))")
log scipy reference on $SP
keep_start ref 19 "JAXEVAL_REF_SAMPLES=host JAX_PLATFORMS=cpu python3 jaxeval/bench/device_runs/ref_winners.py \
  $SP /tmp/keep_ref/ref.jsonl"
log d1 177 host draws batch 32
timeout ${T_D1:-300} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 --samples host \
  --stages 0:0:100:1 --batch 32 --out $O/d1_host_b32.json | grep "jaxeval (sample\|first_run_s\|bytes"
log brute64 reference on the GPU
keep_start b64 0 "JAXEVAL_REF_SAMPLES=host JAXEVAL_REF_ENGINE=brute64 python3 jaxeval/bench/device_runs/ref_winners.py \
  $BP /tmp/keep_b64/ref.jsonl"
sleep ${T_B64:-150}; nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
keep_wait b64 ${T_END:-560} ref.jsonl
keep_wait ref 1 ref.jsonl
log done
