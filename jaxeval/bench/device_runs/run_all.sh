#!/usr/bin/env bash
# One device call for issue 19 when only one fits the budget: env check, D3 (MJX vs MuJoCo C, all host
# cores), the fused Pallas kernel sweep + correctness, Chamfer 10k x 10k, the exhaustive alignment
# engine (bowl, mug) and the exhaustive D1 pipeline on the 177 objects, the grasp shake benchmark.
# Prepare with prepare.sh (.whl + .gpu_d1), carry both; per-step limits keep it under 540 s.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,driver_version --format=csv
nproc
python3 -c "import jax, numpy, scipy, mujoco, fcl, trimesh, pandas; from mujoco import mjx; print('jax', jax.__version__, jax.devices(), 'np', numpy.__version__, 'mujoco', mujoco.__version__)" || exit 4
log stability
timeout ${T_ST:-110} python3 -m jaxeval.bench stability --mujoco-c --out $O/stability.json
log kernels
timeout ${T_K:-60} python3 -m jaxeval.bench kernels --out $O/kernels.json --best-out $O/best_blocks.txt
echo "blocks=$(cat $O/best_blocks.txt 2>/dev/null)"
log chamfer
timeout ${T_C:-45} python3 -m jaxeval.bench chamfer --pairs 64 --out $O/chamfer.json
log align exhaustive
timeout ${T_A:-90} python3 -m jaxeval.bench align --object 024_bowl,025_mug --probe noisy --no-reference --repeat 2 --out $O/align_exact.json
log d1 exhaustive
timeout ${T_D1:-130} python3 -m jaxeval.bench d1 --objects 177 --repeat 1 --ref-objects 0 --stages 0:0:100:1 --out $O/d1_exhaustive.json
if [ -f jaxeval/bench/grasp.py ]; then
  log grasp
  python3 jaxeval/bench/device_runs/export_ycb.py /tmp/ycb
  timeout ${T_G:-60} python3 -m jaxeval.bench grasp --models /tmp/ycb --out $O/grasp.json
fi
log done
