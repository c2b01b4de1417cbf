#!/usr/bin/env bash
# device call A: env check, D3 bench, Pallas kernel sweep, Chamfer (a), D1 (c) default schedule, align (b)
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv
nproc
python3 -c "import jax, numpy, scipy, mujoco, fcl, trimesh, pandas, hydra, optax; from mujoco import mjx; print('jax', jax.__version__, jax.devices(), 'np', numpy.__version__, 'mujoco', mujoco.__version__)" || exit 4
log stability
timeout ${T_ST:-120} python3 -m jaxeval.bench stability --mujoco-c --out $O/stability.json
log kernels
timeout ${T_K:-80} python3 -m jaxeval.bench kernels --out $O/kernels.json --best-out $O/best_blocks.txt
if [ -s $O/best_blocks.txt ]; then export JAXEVAL_PALLAS_BLOCKS=$(cat $O/best_blocks.txt) JAXEVAL_AUTO_NN=pallas; fi
echo "blocks=${JAXEVAL_PALLAS_BLOCKS:-none} auto_nn=${JAXEVAL_AUTO_NN:-brute}"
log chamfer
timeout ${T_C:-60} python3 -m jaxeval.bench chamfer --pairs 64 --out $O/chamfer.json
log d1
timeout ${T_D1:-120} python3 -m jaxeval.bench d1 --objects 177 --repeat 1 --ref-objects 2 --out $O/d1_default.json
log align
timeout ${ALIGN_S:-50} python3 -m jaxeval.bench align --object 024_bowl --probe noisy --exhaustive --repeat 2 --out $O/align.json
log done
