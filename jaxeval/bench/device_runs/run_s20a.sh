#!/usr/bin/env bash
# Prepared in session 19 for the next device session (~6 min): the walk engine's untried arms on every fourth of the
# 177 objects (host draws, batch 32, warm pass), back to back with the default and the bounded kernel: certified
# re-use (JAXEVAL_WALK_CERTIFY=1), the chunk scan unrolled (JAXEVAL_WALK_UNROLL=1), both; then the default over all
# 177 with its winners against session 18's brute64 rows. Each arm's whole log comes back (d1_q4_NAME.log).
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
arm q4_walk 0:177:4 JAXEVAL_AUTO_EXHAUSTIVE_NN=walk
arm q4_walk_cert 0:177:4 JAXEVAL_WALK_CERTIFY=1
arm q4_walk_unroll 0:177:4 JAXEVAL_WALK_UNROLL=1
arm q4_walk_cert_unroll 0:177:4 JAXEVAL_WALK_CERTIFY=1 JAXEVAL_WALK_UNROLL=1
arm q4_pallas 0:177:4 JAXEVAL_AUTO_EXHAUSTIVE_NN=pallas
T_ARM=150 arm all_walk 0:177 JAXEVAL_AUTO_EXHAUSTIVE_NN=walk
log done
