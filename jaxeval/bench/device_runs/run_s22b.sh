#!/usr/bin/env bash
# Session 22, second call (~6 min): after run_s22.sh (uniform trip counts and the pre-sorted source: 0.146 s per object
# over the 177), the walk engine's fit and moves without dots (JAXEVAL_FUSED_FIT, now on) against the same engine
# with the dots (JAXEVAL_FUSED_FIT=0, run_s22.sh's default) on every fourth object, in this call; then
# the new default over all 177 with its winners against session 18's brute64 rows; last, a profile of the new
# default with its busiest fusions' HLO.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
arm q4_dots 0:177:4 JAXEVAL_FUSED_FIT=0
arm q4_fused 0:177:4
T_ARM=170 arm all_fused 0:177
profile_fusions 0:177:4
q4_logs
rm -f $O/d1_q4_dots.json
log done
