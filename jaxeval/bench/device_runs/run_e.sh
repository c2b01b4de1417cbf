#!/usr/bin/env bash
# Session 7's device call: the grasp bench at GPU-sized batches (each grasp repeated 16x, MuJoCo C
# workers on CPU), then the exhaustive alignment engine on the bowl at 64 starts with the grid search
# and with the fused brute force, one repeat each (the 512-start call did not finish in session 6), and
# last the grasp bench on a 4-piece CoACD decomposition including the mug (MJX vs MuJoCo C agreement).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
log grasp
python3 jaxeval/bench/device_runs/export_ycb.py /tmp/ycb
timeout ${T_G:-180} python3 -m jaxeval.bench grasp --models /tmp/ycb --repeat 16 --out $O/grasp.json 2>&1 | grep -v "import warp\|import mujoco_warp"
log align grid 64 starts
timeout ${T_A1:-100} python3 -m jaxeval.bench align --object 024_bowl --probe noisy --starts 64 --no-reference --repeat 1 --out $O/align_grid64.json
log align pallas 64 starts
JAXEVAL_AUTO_EXHAUSTIVE_NN=pallas timeout ${T_A3:-90} python3 -m jaxeval.bench align --object 024_bowl --probe noisy --starts 64 --no-reference --repeat 1 --out $O/align_pallas64.json
log grasp coacd 4 pieces
timeout ${T_C:-150} python3 -m jaxeval.bench grasp --models /tmp/ycb --objects 025_mug,006_mustard_bottle,004_sugar_box --decomposition coacd --pieces 4 --out $O/grasp_coacd4.json 2>&1 | grep -v "import warp\|import mujoco_warp"
log done
