#!/usr/bin/env bash
# Session 25 (~9.5 min; carry .whl, .gpu_d1), on every fourth object (45) unless named "all":
#   q4_unsorted   the graph in input order (JAXEVAL_WALK_SORT=0: session 24's default layout)
#   q4_default    the graph's slots along a Morton curve of the target (nn_walk.SORT, the default now)
#   q4_lists      sorted lists with per-entry bounds that end a scan early (JAXEVAL_WALK_LISTS=1, nn_walk.Lists)
#   q4_lists_sums the same with the sums in the walk kernel (JAXEVAL_WALK_SUMS=1, staged in session 24)
# then the default and the fastest lists arm over all 177 (winners against brute64), a profile of that arm with
# its busiest fusions, and Nsight Compute on its walk kernel. Every arm's answers are exact (tests); only time moves.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
arm q4_unsorted 0:177:4 JAXEVAL_WALK_SORT=0
arm q4_default 0:177:4
arm q4_lists 0:177:4 JAXEVAL_WALK_LISTS=1
arm q4_lists_sums 0:177:4 JAXEVAL_WALK_LISTS=1 JAXEVAL_WALK_SUMS=1
BEST=$(python3 -c "
import json, sys
t = {}
for name in ('q4_lists', 'q4_lists_sums'):
    try:
        t[name] = list(json.load(open('$O/d1_' + name + '.json'))['times'].values())[0][0]
    except Exception:
        pass
print(min(t, key=t.get) if t else 'q4_lists')")
echo "fastest lists arm: $BEST"
BEST_ENV="JAXEVAL_WALK_LISTS=1"; [ "$BEST" = q4_lists_sums ] && BEST_ENV="JAXEVAL_WALK_LISTS=1 JAXEVAL_WALK_SUMS=1"
T_ARM=150 arm all_default 0:177
T_ARM=150 arm all_lists 0:177 $BEST_ENV
( export $BEST_ENV; profile_fusions 0:177:4 )
q4_logs
rm -f $O/d1_q4_unsorted.json $O/d1_q4_default.json $O/d1_all_default.log $O/d1_all_lists.log $O/profile_d1.json
# (at most 8 files come back: d1_q4_lists.json, d1_q4_lists_sums.json, d1_all_default.json, d1_all_lists.json,
# profile_d1.log, fusions.txt, q4_logs.txt, ncu_details.txt)
log ncu
env $BEST_ENV timeout 90 ncu --target-processes all -k "regex:delaunay_walk" --launch-skip 40 --launch-count 2 --set full \
  -f -o /tmp/walk python3 -m jaxeval.bench d1 --objects 177 --items 0:32 --repeat 1 --ref-objects 0 --samples host \
  --stages 0:0:100:1 --batch 32 --out /tmp/ncu_d1.json > /tmp/ncu_run.log 2>&1
echo "rc $?"; grep -E "^==PROF==|==ERROR==|==WARNING==" /tmp/ncu_run.log | head -6
ncu -i /tmp/walk.ncu-rep --page details --print-details all > $O/ncu_details.txt 2>&1
wc -c $O/ncu_details.txt
grep -E "^  [a-z_]+.*\(|Duration|Memory Throughput|Compute \(SM\) Throughput|Achieved Occupancy|L1/TEX Hit|L2 Hit|Warp Cycles Per Issued|Registers Per|Theoretical Occupancy|Block Limit|Stall" $O/ncu_details.txt | head -60
log done
