#!/usr/bin/env bash
# Session 25 (~9 min; carry .whl, .gpu_d1): the walk's graph renumbered along a Morton curve of the target
# (nn_walk.SORT, the default now; JAXEVAL_WALK_SORT=0: input order, sessions 19-24) against input order, with the
# default staged step and with the sums in the walk kernel (JAXEVAL_WALK_SUMS=1, staged in session 24, never timed),
# on every fourth object; both sorted over all 177 (winners against brute64); a profile of the sorted sums step;
# Nsight Compute on the walk kernel. Outputs are bitwise the same sorted or not (tests), so only time moves.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
arm q4_unsorted 0:177:4 JAXEVAL_WALK_SORT=0
arm q4_default 0:177:4
arm q4_sums_unsorted 0:177:4 JAXEVAL_WALK_SUMS=1 JAXEVAL_WALK_SORT=0
arm q4_sums 0:177:4 JAXEVAL_WALK_SUMS=1
T_ARM=150 arm all_default 0:177
T_ARM=150 arm all_sums 0:177 JAXEVAL_WALK_SUMS=1
JAXEVAL_WALK_SUMS=1 profile_fusions 0:177:4
q4_logs
rm -f $O/d1_q4_unsorted.json $O/d1_q4_sums_unsorted.json $O/d1_all_default.log $O/d1_all_sums.log
# (at most 8 files come back: d1_q4_default.json, d1_q4_sums.json, d1_all_default.json, d1_all_sums.json,
# profile_d1.log, fusions.txt, q4_logs.txt, ncu_details.txt)
rm -f $O/profile_d1.json
log ncu
timeout 100 ncu --target-processes all -k "regex:delaunay_walk" --launch-skip 40 --launch-count 2 --set full \
  -f -o /tmp/walk python3 -m jaxeval.bench d1 --objects 177 --items 0:32 --repeat 1 --ref-objects 0 --samples host \
  --stages 0:0:100:1 --batch 32 --out /tmp/ncu_d1.json > /tmp/ncu_run.log 2>&1
echo "rc $?"; grep -E "^==PROF==|==ERROR==|==WARNING==" /tmp/ncu_run.log | head -6
ncu -i /tmp/walk.ncu-rep --page details --print-details all > $O/ncu_details.txt 2>&1
wc -c $O/ncu_details.txt
grep -E "^  [a-z_]+.*\(|Duration|Memory Throughput|Compute \(SM\) Throughput|Achieved Occupancy|L1/TEX Hit|L2 Hit|Warp Cycles Per Issued|Registers Per|Theoretical Occupancy|Block Limit|Stall" $O/ncu_details.txt | head -60
log done
