#!/usr/bin/env bash
# Session 24 prepared (~8 min; carry .whl, .gpu_d1; two starts found no machine, so none of it has run yet): the walk
# with its sums in one kernel (JAXEVAL_WALK_SUMS=1, nn_walk.walk_sums) against the default staged step (XLA's sums:
# 19% of session 24's H200 profile in one reduction) and the fit from the gathered neighbours with the SVD (the
# default before session 24), on every fourth object; then the sums kernel and the default over all 177 (winners
# against brute64); a profile of the sums kernel's step with its busiest fusions; last, Nsight Compute on the walk
# kernel (ncu's "full" sections as text). If the sums kernel wins, turn WALK_SUMS on for GPUs in align.walk_fit.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
arm q4_neighbours 0:177:4 JAXEVAL_WALK_MOMENTS=0 JAXEVAL_WALK_SOLVER=svd
arm q4_default 0:177:4
arm q4_sums 0:177:4 JAXEVAL_WALK_SUMS=1
T_ARM=170 arm all_sums 0:177 JAXEVAL_WALK_SUMS=1
T_ARM=170 arm all_default 0:177
export JAXEVAL_WALK_SUMS=1
profile_fusions 0:177:4
q4_logs
rm -f $O/d1_q4_neighbours.json $O/d1_q4_default.json $O/d1_all_default.log $O/d1_all_sums.log
# (at most 8 files come back: d1_q4_sums.json, d1_all_sums.json, d1_all_default.json, profile_d1.json/.log,
# fusions.txt, q4_logs.txt, ncu_details.txt)
log ncu
timeout 110 ncu --target-processes all -k "regex:delaunay_walk" --launch-skip 40 --launch-count 3 --set full \
  -f -o /tmp/walk python3 -m jaxeval.bench d1 --objects 177 --items 0:32 --repeat 1 --ref-objects 0 --samples host \
  --stages 0:0:100:1 --batch 32 --out /tmp/ncu_d1.json > /tmp/ncu_run.log 2>&1
echo "rc $?"; grep -E "^==PROF==|==ERROR==|==WARNING==" /tmp/ncu_run.log | head -6
ncu -i /tmp/walk.ncu-rep --page details --print-details all > $O/ncu_details.txt 2>&1
wc -c $O/ncu_details.txt
grep -E "^  [a-z_]+.*\(|Duration|Memory Throughput|Compute \(SM\) Throughput|Achieved Occupancy|L1/TEX Hit|L2 Hit|Warp Cycles Per Issued|Registers Per|Theoretical Occupancy|Block Limit|Stall" $O/ncu_details.txt | head -60
log done
