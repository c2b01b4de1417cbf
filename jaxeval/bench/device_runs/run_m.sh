#!/usr/bin/env bash
# Session 14's third device call: the three ways a program of the bounded search learns its tiles, in
# one call. (1) bounded_check.py at the default blocks (kernels and plans alone); (2) the exhaustive
# D1 pipeline over the 177 objects with the default bit-set plan, then the compacted lists and the box
# test inside the kernel (plan "fused"), each with --winners-from the first (winners across calls
# differ in float32 rounding: the autotuned GPU kernels of two machines differ). Meanwhile, niced on
# the host's CPUs: the float64 reference on a third slice (ref_winners.py).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
ref_start "${1:-108:177:24}" ${T_REF:-480}
log kernel check, plans
BOUNDED_SWEEP=0 timeout ${T_K:-90} python3 jaxeval/bench/device_runs/bounded_check.py $O/bounded_check.json
for plan in bits lists fused; do
  log d1 exhaustive $plan 177
  W=(); [[ $plan != bits ]] && W=(--winners-from $O/d1_bits177.json)
  JAXEVAL_CULL_PLAN=$plan timeout ${T_D1:-125} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 \
    --stages 0:0:100:1 "${W[@]}" --out $O/d1_${plan}177.json | grep -v "^\[{'object'"
done
log d1 done
ref_stop
log done
