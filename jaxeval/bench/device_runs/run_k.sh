#!/usr/bin/env bash
# Session 13's device call (one 600 s window): (1) the bounded kernel against the unbounded one, with the
# block sweep and the second-minimum variant (bounded_check.py); (2) exhaustive alignment at the paper's
# size, bowl and mug: bounded, unbounded and bounded + certified re-use in one run; (3) the exhaustive D1
# pipeline over the 177 protocol objects, bounded, then bounded + certified re-use with --winners-from the
# first. Meanwhile, niced on the host's CPUs: the float64 scipy reference on a slice (ref_winners.py).
cd "$(dirname "$0")/../../.."
. jaxeval/bench/device_runs/env.sh  # the carried wheels on the path, $O, log
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
ref_start "${1:-0:177:12}" ${T_REF:-560}
log kernel check and sweep
timeout ${T_K:-100} python3 jaxeval/bench/device_runs/bounded_check.py $O/bounded_check.json
log align bowl mug
timeout ${T_A:-150} python3 -m jaxeval.bench align --object 024_bowl,025_mug --probe noisy --no-reference --repeat 1 \
  --out $O/align_abc.json
log d1 exhaustive bounded 177
timeout ${T_D1:-120} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 --stages 0:0:100:1 \
  --out $O/d1_bounded177.json
log d1 exhaustive bounded + certified 177
JAXEVAL_PALLAS_CERTIFY=1 timeout ${T_D1C:-120} python3 -m jaxeval.bench d1 --objects 177 --repeat 0 --ref-objects 0 \
  --stages 0:0:100:1 --winners-from $O/d1_bounded177.json --out $O/d1_certified177.json
log d1 done
ref_stop
log done
