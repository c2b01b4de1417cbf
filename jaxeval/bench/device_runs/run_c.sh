#!/usr/bin/env bash
# device call C (issue 13): the exhaustive alignment engine on a GPU (uniform-grid search inside the
# compacted ICP loop), pruned schedule beside it, and the exhaustive D1 pipeline on the 177 objects.
# Prepare as for run_a.sh (prepare.sh: .whl + .gpu_d1/ycb_models.npz), carry both, then run this.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total --format=csv
log tests
timeout ${T_T:-240} python3 -m pytest -q -p no:cacheprovider tests/test_grid_nn.py tests/test_align_exact.py -k "not paper_size" -x
log align
timeout ${T_A:-200} python3 -m jaxeval.bench align --object 024_bowl,025_mug --probe noisy --no-reference --repeat 2 --out $O/align_exact.json
log d1 exhaustive
timeout ${T_D1:-240} python3 -m jaxeval.bench d1 --objects 177 --repeat 1 --ref-objects 0 --stages 0:0:100:1 --out $O/d1_exhaustive.json
log done
