#!/usr/bin/env bash
# Session 18's later calls after run_w.sh: wait for its kept jobs (brute64 on the GPU, scipy on the CPUs) and
# bring their rows back (each object's row is written as it finishes).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
[ -f /tmp/keep_b64/log ] || echo "fresh machine: no kept brute64 job"
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader
keep_wait b64 ${T_END:-560} ref.jsonl
keep_wait ref 1 ref.jsonl
log done
