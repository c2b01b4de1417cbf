#!/usr/bin/env bash
# Session 19, call 2: waits for the slow tier started by run_s19a.sh (brings its log and JUnit XML); beside it
# on the GPU $WALK_ARMS (JAXEVAL_WALK settings "K,BLOCK_Q,WARPS", space separated) of the walk engine on every
# fourth object.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
for arm in ${WALK_ARMS:-}; do
  log d1 walk $arm; JAXEVAL_WALK=$arm timeout 150 python3 -m jaxeval.bench d1 --objects 177 --items 0:177:4 --repeat 1 \
    --ref-objects 0 --samples host --stages 0:0:100:1 --batch 32 --nn-method walk --out $O/d1_q4_walk_${arm//,/_}.json \
    | grep "jaxeval (\|first_run"
done
slow_wait ${T_END:-560}
log done
