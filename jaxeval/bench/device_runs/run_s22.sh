#!/usr/bin/env bash
# Session 22 (~6 min): the D1 pass on every fourth of the 177 objects (host draws, batch 32, warm pass) with session
# 21's engine (JAXEVAL_UNIFORM_TRIPS=0 JAXEVAL_WALK_PREORDER=0), with uniform trip counts only, and with both (the
# default now); a profile of the default's warm pass with an XLA dump, whose busiest fusions come back as HLO
# (fusion_text.py); then the default over all 177 with its winners against session 18's brute64 rows.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
arm q4_s21 0:177:4 JAXEVAL_UNIFORM_TRIPS=0 JAXEVAL_WALK_PREORDER=0
arm q4_uniform 0:177:4 JAXEVAL_WALK_PREORDER=0
arm q4_new 0:177:4
profile_fusions 0:177:4
T_ARM=170 arm all_new 0:177
q4_logs
rm -f $O/d1_q4_s21.json $O/d1_q4_uniform.json  # at most 8 files come back
log done
