#!/usr/bin/env bash
# Session 9's second device call: the exhaustive engine with the fused Pallas search at the paper's
# size (512 starts x 10k points) on the bowl and the mug (two repeats: compile, then steady), then
# the exhaustive D1 pipeline with the Pallas search on the first 24 objects of the protocol set.
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
log align pallas 512 starts
JAXEVAL_AUTO_EXHAUSTIVE_NN=pallas timeout ${T_A:-180} python3 -m jaxeval.bench align --object 024_bowl,025_mug --probe noisy --no-reference --repeat 2 --out $O/align_pallas512.json
log d1 exhaustive pallas
JAXEVAL_AUTO_EXHAUSTIVE_NN=pallas timeout ${T_D1:-240} python3 -m jaxeval.bench d1 --objects 24 --repeat 1 --ref-objects 0 --stages 0:0:100:1 --out $O/d1_pallas24.json
log done
