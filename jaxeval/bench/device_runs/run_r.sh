#!/usr/bin/env bash
# Session 15's fourth device call: the winner check's samples on the GPU (sample_drift.py: one at a time
# as ref_winners.py draws them, and the whole set in batches of 32 as bench d1 does), brought back to
# compare with the CPU's draws of the same seeds.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
log drift
timeout ${T_S:-200} python3 jaxeval/bench/device_runs/sample_drift.py $O/drift_gpu.npz "${1:-0,48,132,156,12,24,36,60,72,84,108,144,168}"
log done
