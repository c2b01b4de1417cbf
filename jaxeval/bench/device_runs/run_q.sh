#!/usr/bin/env bash
# Session 15's third device call: the fused grid block search (geometry/grid_pallas.py) against the
# bounded tile kernel on real clouds (grid_check.py: per launch of 64 x 10k queries, near / mid /
# start sets, three cell sizes). Meanwhile, niced on the host's CPUs: the float64 reference on three
# more of the 177 objects (positions 144, 156, 168) for the winner check.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
ref_start "${1:-144:177:12}" ${T_REF:-330}
log grid check
timeout ${T_G:-300} python3 jaxeval/bench/device_runs/grid_check.py $O/grid_check.json | cut -c1-400
log grid done
while kill -0 $REF 2>/dev/null && [ $SECONDS -lt ${T_END:-340} ]; do sleep 5; done
ref_stop
log done
