#!/usr/bin/env bash
# Session 12's first device call: the tile-culling Pallas kernel (geometry/nn_bounded.py) on the GPU.
# (1) its neighbours against the unbounded fused kernel on real clouds, and a block-size sweep;
# (2) exhaustive alignment at the paper's size, bowl and mug, bounded vs unbounded kernel in one run, with
#     candidates per query; (3) the exhaustive D1 pipeline over all 177 protocol objects, bounded, one pass
#     (compile included), every winner written to the JSON.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
log kernel check and sweep
timeout ${T_K:-120} python3 jaxeval/bench/device_runs/bounded_check.py $O/bounded_check.json
log align bowl mug
timeout ${T_A:-200} python3 -m jaxeval.bench align --object 024_bowl,025_mug --probe noisy --no-reference --repeat 2 --out $O/align_bounded.json
log d1 exhaustive bounded 177
timeout ${T_D1:-240} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 --stages 0:0:100:1 --out $O/d1_bounded177.json
log done
