#!/usr/bin/env bash
# Session 18's third call (run inline then; the same commands): brute64 on the GPU's own draws and scale
# (ref_winners.py without JAXEVAL_REF_SAMPLES on the GPU) of the 36 positions whose GPU-draw winners were
# checked in sessions 15-16 with scipy rows (those rows kept this box's scale), then the kept scipy job.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
P=$(python3 -c "
done = set(range(0, 177, 12)) - {96, 120} | set(range(6, 177, 12)) | set(range(3, 177, 24))
print(','.join(str(k) for k in sorted(done)))")
keep_start b64d 0 "JAXEVAL_REF_ENGINE=brute64 python3 jaxeval/bench/device_runs/ref_winners.py $P /tmp/keep_b64d/ref.jsonl"
keep_wait b64d 300 ref.jsonl | cut -c1-200
keep_wait ref ${T_END:-560} ref.jsonl | cut -c1-200
log done
