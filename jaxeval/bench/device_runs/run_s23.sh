#!/usr/bin/env bash
# Session 23 prepared (~7 min; no machine came in session 23, so none of it has run yet): the walk engine's staged
# step, from kept sums (JAXEVAL_WALK_MOMENTS=1) with Horn's rotation solve (JAXEVAL_WALK_SOLVER=horn: one Pallas
# kernel; horn_xla: XLA's elementwise ops), against the default (session 22's: the fit from the gathered neighbours
# with cuSOLVER's 3 x 3 SVDs), Horn's solve alone, and the staged step with 128 starts per launch or 64 objects per
# batch, on every fourth object; then the staged step over all 177 with its winners against session 18's brute64
# rows; last, a profile of the staged step with its busiest fusions' HLO; first, the rotation solves alone (bench
# rotation). Session 24 ran it on an H200 (results/2026-12-25-h200-s24) and made the staged step the GPU default
# (align.walk_fit), so rerun now its default arm times the staged step.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
STAGED="JAXEVAL_WALK_MOMENTS=1 JAXEVAL_WALK_SOLVER=horn"
log rotation; python3 -m jaxeval.bench rotation --out $O/bench_rotation.json | head -6  # the two solves alone
arm q4_default 0:177:4
arm q4_horn 0:177:4 JAXEVAL_WALK_SOLVER=horn
arm q4_staged 0:177:4 $STAGED
arm q4_staged_xla 0:177:4 JAXEVAL_WALK_MOMENTS=1 JAXEVAL_WALK_SOLVER=horn_xla
ARGS="--block 128" arm q4_block128 0:177:4 $STAGED
ARGS="--batch 64" arm q4_batch64 0:177:4 $STAGED
T_ARM=170 arm all_staged 0:177 $STAGED
export $STAGED
profile_fusions 0:177:4
q4_logs
rm -f $O/d1_q4_default.json $O/d1_q4_horn.json $O/d1_q4_staged_xla.json $O/d1_q4_block128.json $O/d1_q4_batch64.json
# (at most 8 files come back)
log tools; command -v ncu nsys; ls /usr/local/cuda*/bin 2>/dev/null | grep -xE "ncu|nsys"  # a kernel profiler next time?
log done
