#!/usr/bin/env bash
# Session 20, for the call after run_s20a.sh on the same warm machine (~5 min): the default walk engine over all
# 177 objects, then the arm named by ARM (environment assignments, e.g. ARM="JAXEVAL_WALK_REFILL=4"; skipped when
# empty) over all 177, each with its winners against session 18's brute64 rows.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
B64=jaxeval/bench/device_runs/results/2026-12-25-h100-s18/call2_b64_ref.jsonl
arm() {  # NAME ITEMS ENV... : one pass pair, its log kept, its winners compared
  local name=$1 items=$2; shift 2
  log $name; env "$@" timeout ${T_ARM:-100} python3 -m jaxeval.bench d1 --objects 177 --items $items --repeat 1 --ref-objects 0 \
    --samples host --stages 0:0:100:1 --batch 32 --out $O/d1_$name.json > $O/d1_$name.log 2>&1
  grep "jaxeval (\|first_run_s" $O/d1_$name.log || tail -5 $O/d1_$name.log
  [ -f $O/d1_$name.json ] && python3 jaxeval/bench/device_runs/compare_winners.py $O/d1_$name.json $B64 | tail -1
}
T_ARM=170 arm all_walk 0:177 JAXEVAL_AUTO_EXHAUSTIVE_NN=walk
[ -n "$ARM" ] && T_ARM=170 arm all_best 0:177 $ARM
log done
