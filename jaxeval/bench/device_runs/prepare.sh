#!/usr/bin/env bash
# Prepare what a GPU machine without package registries needs (run here, from the repo root):
#   .whl/                    cp312 wheels of the dependencies its image lacks (it has jax, numpy, scipy, torch,
#                            pandas, statsmodels, patsy, networkx: with those four wheels too, 57 MB, the carried
#                            tree passed the device tool's 64 MiB in session 16; the calls ran on the image's own)
#   .gpu_d1/ycb_models.npz   the 21 shared YCB meshes (3 MB instead of 33 MB of PLY)
# Then carry [".whl", ".gpu_d1"] and run  bash jaxeval/bench/device_runs/run_a.sh  (and run_b.sh).
set -euo pipefail
cd "$(dirname "$0")/../../.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || printf '/.whl/\n/.gpu_d1/\n' >> .git/info/exclude
mkdir -p .whl .gpu_d1
P="--no-deps --only-binary=:all: --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64
   --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform any -d .whl"
for n in mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 glfw pyopengl trimesh python-fcl "manifold3d<4" pykdtree \
         rtree hydra-core omegaconf==2.3.0 optax chex toolz absl-py etils tqdm pyyaml psutil coacd; do
  python3 -m pip download -q $P "$n"
done
python3 -m pip wheel -q --no-deps -w .whl antlr4-python3-runtime==4.9.3  # hydra's parser: an sdist, built here
PY=${PYTHON:-.venv/bin/python}
"$PY" - <<'PYEOF'
import pathlib
import numpy as np
import trimesh
d = {}
for p in sorted(pathlib.Path("../shared/data/ycb_models").glob("*/nontextured.ply")):
    m = trimesh.load(p, process=False)
    d[p.parent.name + "/v"] = np.asarray(m.vertices, np.float32)
    d[p.parent.name + "/f"] = np.asarray(m.faces, np.int32)
np.savez_compressed(".gpu_d1/ycb_models.npz", **d)
print(len(d) // 2, "meshes")
PYEOF
du -sh .whl .gpu_d1
