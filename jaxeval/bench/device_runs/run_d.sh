#!/usr/bin/env bash
# Second device call of session 6 (the first, run_all.sh, timed out in align/d1 and hit a GPU OOM in
# the grasp bench's MuJoCo C workers): grasp bench with CPU-only workers, then the exhaustive
# alignment engine on the bowl at 64 and 512 starts with the grid search and with the fused brute
# force, one repeat each, so the per-object cost and its neighbour-search share are known.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
log grasp
python3 jaxeval/bench/device_runs/export_ycb.py /tmp/ycb
timeout ${T_G:-90} python3 -m jaxeval.bench grasp --models /tmp/ycb --out $O/grasp.json 2>&1 | grep -v "import warp\|import mujoco_warp"
log align grid 64 starts
timeout ${T_A1:-100} python3 -m jaxeval.bench align --object 024_bowl --probe noisy --starts 64 --no-reference --repeat 1 --out $O/align_grid64.json
log align grid 512 starts
timeout ${T_A2:-170} python3 -m jaxeval.bench align --object 024_bowl,025_mug --probe noisy --no-reference --repeat 1 --out $O/align_grid512.json
log align pallas 512 starts
JAXEVAL_AUTO_EXHAUSTIVE_NN=pallas timeout ${T_A3:-120} python3 -m jaxeval.bench align --object 024_bowl --probe noisy --no-reference --repeat 1 --out $O/align_pallas512.json
log done
