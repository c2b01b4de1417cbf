#!/usr/bin/env bash
# Session 14's second device call (one 600 s window): where the bounded search's time goes and the
# bit-set plan (nn_bounded PLAN="bits": the same tiles as bit sets, no cumsum or scatter) against the
# compacted lists. (1) bounded_check.py: both plans' kernels and their plans alone; (2) bench align on
# the bowl and mug, four arms (bounded lists, unbounded, certified, bit-set plan); (3) bench d1 over the
# 177 objects with the bit-set plan, winners against the morning's bounded run (same card kind: H100),
# and on another card kind the lists too. Meanwhile, niced on the host's CPUs: the float64 reference on
# another slice (ref_winners.py).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
GPU=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1); echo "$GPU"
ref_start "${1:-36:177:24}" ${T_REF:-540}
MORNING=jaxeval/bench/device_runs/results/2026-12-22-h100-s14/d1_bounded177.json
log kernel check, plans
timeout ${T_K:-110} python3 jaxeval/bench/device_runs/bounded_check.py $O/bounded_check.json
log align bowl mug, four arms
timeout ${T_A:-200} python3 -m jaxeval.bench align --object 024_bowl,025_mug --probe noisy --no-reference --repeat 1 \
  --out $O/align_abcd.json
if [[ "$GPU" != *H100* ]]; then  # another card: the lists baseline again, in this call
  log d1 exhaustive bounded lists 177
  timeout ${T_D1:-120} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 --stages 0:0:100:1 \
    --out $O/d1_bounded177.json
  MORNING=$O/d1_bounded177.json
fi
log d1 exhaustive bounded bits 177
JAXEVAL_CULL_PLAN=bits timeout ${T_D1B:-130} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 \
  --stages 0:0:100:1 --winners-from $MORNING --out $O/d1_bits177.json
log d1 done
ref_stop
log done
