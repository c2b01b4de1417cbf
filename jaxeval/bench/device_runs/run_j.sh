#!/usr/bin/env bash
# Session 12's second device call, on the machine of run_i.sh: the same exhaustive D1 pipeline over the 177
# protocol objects with the unbounded fused kernel (JAXEVAL_PALLAS_BOUNDED=0), one pass, every winner
# compared with the bounded run's (pass its JSON as $1, carried back from run_i.sh's $OUT). Meanwhile the
# host's CPUs run the float64 scipy exhaustive reference on a slice of the set (ref_winners.py; $2, default
# 0:177:12), one JSON line per object.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
log float64 reference on the CPUs, in the background
JAX_PLATFORMS=cpu timeout ${T_REF:-540} python3 jaxeval/bench/device_runs/ref_winners.py "${2:-0:177:12}" $O/ref_winners.jsonl > $O/ref_winners.log 2>&1 &
log d1 exhaustive unbounded 177
JAXEVAL_PALLAS_BOUNDED=0 timeout ${T_D1:-500} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 \
  --stages 0:0:100:1 --winners-from "$1" --out $O/d1_unbounded177.json
log d1 done
wait
tail -3 $O/ref_winners.log
log done
