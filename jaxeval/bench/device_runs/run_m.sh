#!/usr/bin/env bash
# Session 14's third device call: the exhaustive D1 pipeline over the 177 objects with the default
# bit-set plan (one pass with compile, then a steady pass), then the compacted lists in the same call
# with --winners-from the first (cross-call winners differ in float32 rounding: the autotuned GPU
# kernels of two machines differ). Meanwhile, niced on the host's CPUs: the float64 reference on a
# third slice (ref_winners.py).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
JAX_PLATFORMS=cpu timeout ${T_REF:-400} nice -n 19 python3 jaxeval/bench/device_runs/ref_winners.py "${1:-108:177:24}" \
  $O/ref_winners.jsonl > $O/ref_winners.log 2>&1 &
REF=$!
log d1 exhaustive bits 177, two passes
timeout ${T_D1:-220} python3 -m jaxeval.bench d1 --objects 177 --repeat 1 --ref-objects 0 --stages 0:0:100:1 \
  --out $O/d1_bits177.json
log d1 exhaustive lists 177
JAXEVAL_CULL_PLAN=lists timeout ${T_D1L:-130} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 \
  --stages 0:0:100:1 --winners-from $O/d1_bits177.json --out $O/d1_lists177.json
log d1 done
kill $REF 2>/dev/null; wait
tail -3 $O/ref_winners.log
log done
