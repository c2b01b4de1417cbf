#!/usr/bin/env bash
# Session 19, call 4 (a fresh machine, ~300 s of budget): the walk engine's chunk loads as [block_q, k] tiles
# ("2d") with and without certified re-use (JAXEVAL_WALK_CERTIFY=1), the one-entry-at-a-time loop of calls 1-3,
# and the bounded Pallas engine, each on every fourth of the 177 objects (host draws, warm pass: --repeat 1),
# back to back on a quiet host; winners against session 18's brute64 rows.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
B64=jaxeval/bench/device_runs/results/2026-12-25-h100-s18/call2_b64_ref.jsonl
arm() {  # NAME ENV... : one pass pair
  local name=$1; shift
  log $name; env "$@" timeout 75 python3 -m jaxeval.bench d1 --objects 177 --items 0:177:4 --repeat 1 --ref-objects 0 \
    --samples host --stages 0:0:100:1 --batch 32 --out $O/d1_q4_$name.json | grep "jaxeval (\|first_run_s"
  [ -f $O/d1_q4_$name.json ] && python3 jaxeval/bench/device_runs/compare_winners.py $O/d1_q4_$name.json $B64 | tail -1
}
arm walk_2d_cert JAXEVAL_AUTO_EXHAUSTIVE_NN=walk JAXEVAL_WALK=16,32,1,2d JAXEVAL_WALK_CERTIFY=1
arm walk_2d JAXEVAL_AUTO_EXHAUSTIVE_NN=walk JAXEVAL_WALK=16,32,1,2d
arm walk_loop JAXEVAL_AUTO_EXHAUSTIVE_NN=walk JAXEVAL_WALK=16,32,1,loop
arm pallas JAXEVAL_AUTO_EXHAUSTIVE_NN=pallas
log done
