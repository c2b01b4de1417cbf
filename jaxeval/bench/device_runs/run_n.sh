#!/usr/bin/env bash
# Session 14's fourth device call: block sizes for the fused plan (the box test inside the kernel;
# without a [programs, tiles] array the best blocks may move). The exhaustive D1 pipeline over the
# 177 objects at the default blocks (32 queries, 32 points, 4 warps), then at three others, each with
# --winners-from the first (the same neighbours, ties included: the tiles' Morton order does not
# depend on their size). Meanwhile, niced on the host's CPUs: the float64 reference on a fourth slice.
# (Output names use underscores: the device tool does not bring back names with commas.)
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
ref_start "${1:-84:177:24}" ${T_REF:-420}
for blocks in 32,32,4,1 64,32,4,1 32,64,4,1 16,32,2,1; do
  log d1 exhaustive fused $blocks 177
  W=(); [[ $blocks != 32,32,4,1 ]] && W=(--winners-from $O/d1_fused_32_32_4_1.json)
  JAXEVAL_CULL_PLAN=fused JAXEVAL_CULL_BLOCKS=$blocks timeout ${T_D1:-100} python3 -m jaxeval.bench d1 --objects 177 \
    --repeat 0 --ref-objects 0 --stages 0:0:100:1 "${W[@]}" --out $O/d1_fused_${blocks//,/_}.json \
    | grep "jaxeval (sample\|winners_vs\|first_run"
done
log d1 done
ref_stop
log done
