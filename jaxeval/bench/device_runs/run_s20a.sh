#!/usr/bin/env bash
# (Session 23 removed these kernel options after session 22 timed them: none was faster. Rerun now, every arm times the default.)
# Prepared in session 19 for the next device session, extended in session 20 (no device time then; ~7 min): the walk
# engine's untried arms on every fourth of the 177 objects (host draws, batch 32, warm pass), back to back with the
# default and the bounded kernel: certified re-use (JAXEVAL_WALK_CERTIFY=1; since session 20 its uncertified points
# compacted to the front of the launch), the chunk scan unrolled (JAXEVAL_WALK_UNROLL=1), the chunks' coordinates
# packed beside their indices (JAXEVAL_WALK_COORDS=2: one 16-byte load per entry), both, lanes that walk 4 or 8
# queries one after another (JAXEVAL_WALK_REFILL), refill with packed coordinates. Every variant cross-lowers to
# Triton in the CPU tests (test_nn_walk.py). After the default: a profile of its warm pass (profile_d1.py: the walk
# kernel's share of device time). Each arm's whole log comes back (d1_q4_NAME.log); run_s20b.sh then runs the default
# and the best arm over all 177. The CPU model (walk_lanes.py, PERFORMANCE.md "Sessions 20-21", vmap of four objects)
# puts certified re-use at 1.31-1.47x fewer program rounds of the walk kernel than the default and refill 4 / 8 at
# 1.26x / 1.37x. Ten arms of ~50 s: near the call's 600 s; each arm's rows come back as it finishes.
# Run in session 22 (one H100, results/2026-12-25-h100-s22/call1): no arm beat the default (unroll 1.01x, coords 1.02x,
# refill 4 / 8 0.45x, certified re-use 0.48x, the bounded kernel 0.45x); PERFORMANCE.md "Session 22".
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh
nvidia-smi --query-gpu=name --format=csv,noheader | head -1
arm q4_walk 0:177:4 JAXEVAL_AUTO_EXHAUSTIVE_NN=walk
log profile  # where the default's warm pass spends device time (profile_d1.py: the walk kernel's share)
timeout 120 python3 jaxeval/bench/device_runs/profile_d1.py $O/profile_d1.json 0:177:4 > $O/profile_d1.log 2>&1
head -32 $O/profile_d1.log
arm q4_walk_cert 0:177:4 JAXEVAL_WALK_CERTIFY=1
arm q4_walk_unroll 0:177:4 JAXEVAL_WALK_UNROLL=1
arm q4_walk_coords4 0:177:4 JAXEVAL_WALK_COORDS=2
arm q4_walk_coords4_unroll 0:177:4 JAXEVAL_WALK_COORDS=2 JAXEVAL_WALK_UNROLL=1
arm q4_walk_refill4 0:177:4 JAXEVAL_WALK_REFILL=4
arm q4_walk_refill8 0:177:4 JAXEVAL_WALK_REFILL=8
arm q4_walk_refill4_coords4 0:177:4 JAXEVAL_WALK_REFILL=4 JAXEVAL_WALK_COORDS=2
arm q4_pallas 0:177:4 JAXEVAL_AUTO_EXHAUSTIVE_NN=pallas
log done
