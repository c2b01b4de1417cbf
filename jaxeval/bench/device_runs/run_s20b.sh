#!/usr/bin/env bash
# Session 20, for the call after run_s20a.sh on the same warm machine (~5 min): the default walk engine over all
# 177 objects, then the arm named by ARM (environment assignments, e.g. ARM="JAXEVAL_WALK_REFILL=4"; skipped when
# empty) over all 177, each with its winners against session 18's brute64 rows.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
T_ARM=170 arm all_walk 0:177 JAXEVAL_AUTO_EXHAUSTIVE_NN=walk
[ -n "$ARM" ] && T_ARM=170 arm all_best 0:177 $ARM
log done
