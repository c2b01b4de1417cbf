#!/usr/bin/env bash
# Session 11's second device call: (1) whether XLA on this jaxlib knows --xla_cpu_use_fusion_emitters
# (jaxeval/xla_flags.py adds it only for verified versions; jaxlib 0.11.2 aborts on it); (2) the exhaustive D1 pipeline with the
# fused Pallas search over all 177 objects of the protocol set, one pass (compile included).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
log xla flag
python3 -c "import jaxlib; print('jaxlib', jaxlib.__version__)"
XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python3 -c "import jax, jax.numpy as jnp; print('cpu ok', float(jnp.ones(3, device=jax.devices('cpu')[0]).sum()), jax.devices())" 2>&1 | tail -2
log d1 exhaustive pallas 177
JAXEVAL_AUTO_EXHAUSTIVE_NN=pallas timeout ${T_D1:-500} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 --stages 0:0:100:1 --out $O/d1_pallas177.json
log done
