#!/usr/bin/env bash
# Session 23 (~6 min): the walk engine's step from kept sums (JAXEVAL_WALK_MOMENTS, now on) and Horn's rotation solve
# (JAXEVAL_WALK_SOLVER=horn, now on) against session 22's default (the fit from the gathered neighbours with cuSOLVER's
# 3 x 3 SVDs), Horn's solve alone, and the new default with 128 starts per launch or 64 objects per batch, on every
# fourth object; then the new default over all 177 with its winners against session 18's brute64 rows; last, a
# profile of the new default with its busiest fusions' HLO.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
arm q4_s22 0:177:4 JAXEVAL_WALK_MOMENTS=0 JAXEVAL_WALK_SOLVER=svd
arm q4_horn 0:177:4 JAXEVAL_WALK_MOMENTS=0
arm q4_new 0:177:4
ARGS="--block 128" arm q4_block128 0:177:4
ARGS="--batch 64" arm q4_batch64 0:177:4
T_ARM=170 arm all_new 0:177
profile_fusions 0:177:4
q4_logs
rm -f $O/d1_q4_s22.json $O/d1_q4_horn.json $O/d1_q4_block128.json $O/d1_q4_batch64.json  # at most 8 files come back
log done
