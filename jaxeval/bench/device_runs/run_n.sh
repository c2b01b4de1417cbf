#!/usr/bin/env bash
# Session 14's fourth device call: block sizes for the fused plan (the box test inside the kernel;
# without a [programs, tiles] array the best blocks may move). The exhaustive D1 pipeline over the
# 177 objects at the default blocks (32 queries, 32 points, 4 warps), then at three others, each with
# --winners-from the first (the same neighbours, ties included: the tiles' Morton order does not
# depend on their size). Meanwhile, niced on the host's CPUs: the float64 reference on a fourth slice.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
JAX_PLATFORMS=cpu timeout ${T_REF:-420} nice -n 19 python3 jaxeval/bench/device_runs/ref_winners.py "${1:-84:177:24}" \
  $O/ref_winners.jsonl > $O/ref_winners.log 2>&1 &
REF=$!
for blocks in 32,32,4,1 64,32,4,1 32,64,4,1 16,32,2,1; do
  log d1 exhaustive fused $blocks 177
  W=(); [[ $blocks != 32,32,4,1 ]] && W=(--winners-from $O/d1_fused_32,32,4,1.json)
  JAXEVAL_CULL_PLAN=fused JAXEVAL_CULL_BLOCKS=$blocks timeout ${T_D1:-100} python3 -m jaxeval.bench d1 --objects 177 \
    --repeat 0 --ref-objects 0 --stages 0:0:100:1 "${W[@]}" --out $O/d1_fused_$blocks.json \
    | grep "jaxeval (sample\|winners_vs\|first_run"
done
log d1 done
kill $REF 2>/dev/null; wait
tail -3 $O/ref_winners.log
log done
