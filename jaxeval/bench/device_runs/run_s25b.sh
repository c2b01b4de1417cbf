#!/usr/bin/env bash
# Session 25's second call (~4 min; carry .whl, .gpu_d1), after run_s25.sh on the same warm machine:
# `bash run_s25b.sh VAR=VALUE...` (the fastest lists arm's variables, run_s25.sh's last line): a profile of that
# arm's warm pass on every fourth object with its busiest fusions, then Nsight Compute ("full" sections as
# text) on its walk kernel and on the default chunk walk's.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
( export "$@"; profile_fusions 0:177:4 )
rm -f $O/profile_d1.json
ncu_walk() {  # NAME VAR=VALUE... : ncu on two launches of the walk kernel in a 32-object pass
  local name=$1; shift
  log ncu $name
  env "$@" timeout 90 ncu --target-processes all -k "regex:delaunay_walk" --launch-skip 40 --launch-count 2 --set full \
    -f -o /tmp/walk_$name python3 -m jaxeval.bench d1 --objects 177 --items 0:32 --repeat 1 --ref-objects 0 \
    --samples host --stages 0:0:100:1 --batch 32 --out /tmp/ncu_d1.json > /tmp/ncu_$name.log 2>&1
  echo "rc $?"; grep -E "^==PROF==|==ERROR==|==WARNING==" /tmp/ncu_$name.log | head -4
  ncu -i /tmp/walk_$name.ncu-rep --page details --print-details all > $O/ncu_$name.txt 2>&1
  wc -c $O/ncu_$name.txt
  grep -E "^  [a-z_]+.*\(|Duration|Memory Throughput|Compute \(SM\) Throughput|Achieved Occupancy|L1/TEX Hit|L2 Hit|Warp Cycles Per Issued|Registers Per|Theoretical Occupancy|Stall" $O/ncu_$name.txt | head -30
}
ncu_walk lists "$@"
ncu_walk chunks JAXEVAL_WALK_LISTS=0
log done
