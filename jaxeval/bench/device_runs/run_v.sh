#!/usr/bin/env bash
# Superseded in session 18 by run_w.sh (the same d1 pass, with the brute64 reference on the GPU for all 177).
# Prepared in session 17 (not run: the session had 47 s of device time). (1) On the GPU, the exhaustive D1
# pipeline over the 177 objects on the host draws (bench d1 --samples host: protocol.host_draws, the same
# numbers on every machine; each winner carries its inputs' digest), at batch 32 like the timing runs; its
# winners compare with reference rows computed anywhere on the same draws (compare_winners.py counts the
# equal digests). (2) Beside it, the float64 reference on the host draws of the positions in $REF_POS (default:
# the 141 not yet checked on the GPU's own draws) as a kept job on the host's CPUs, living on into the next
# calls (run_u.sh waits for it and brings its rows back).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1; nproc
P=${REF_POS:-$(python3 -c "
done = set(range(0, 177, 12)) - {96, 120} | set(range(6, 177, 12)) | set(range(3, 177, 24))
print(','.join(str(k) for k in range(177) if k not in done))")}
log reference starts on $(echo $P | tr ',' ' ' | wc -w) positions
keep_start ref 19 "JAXEVAL_REF_SAMPLES=host JAX_PLATFORMS=cpu python3 jaxeval/bench/device_runs/ref_winners.py \
  $P /tmp/keep_ref/ref.jsonl"
log d1 177 host draws batch 32
timeout ${T_D1:-300} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 --samples host \
  --stages 0:0:100:1 --batch 32 --out $O/d1_host_b32.json | grep "jaxeval (sample\|first_run_s\|bytes"
log waiting for the reference
keep_wait ref ${T_END:-570} ref.jsonl
log done
