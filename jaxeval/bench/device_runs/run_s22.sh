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
log profile
XLA_FLAGS="--xla_dump_to=/tmp/dump --xla_dump_hlo_as_text" timeout 150 python3 jaxeval/bench/device_runs/profile_d1.py \
  $O/profile_d1.json 0:177:4 > $O/profile_d1.log 2>&1
head -30 $O/profile_d1.log
names=$(grep -oE "[0-9] x  [a-z_0-9]+fusion[a-z_0-9]*" $O/profile_d1.log | awk '{print $3}' | head -10)
python3 jaxeval/bench/device_runs/fusion_text.py /tmp/dump $names > $O/fusions.txt 2>&1; wc -c $O/fusions.txt
T_ARM=170 arm all_new 0:177
mkdir -p /tmp/logs; mv $O/d1_q4_*.log /tmp/logs/ 2>/dev/null; cat /tmp/logs/*.log | grep -v "winners:" > $O/q4_logs.txt
rm -f $O/d1_q4_s21.json $O/d1_q4_uniform.json  # at most 8 files come back
log done
