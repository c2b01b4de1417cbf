#!/usr/bin/env bash
# Session 16's third device call, right after run_t.sh: waits for the kept reference job (its rows come back).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
[ -f /tmp/keep_ref/log ] || echo "fresh machine: no kept reference job"
log waiting for the reference
keep_wait ref ${T_END:-560} ref.jsonl
log done
